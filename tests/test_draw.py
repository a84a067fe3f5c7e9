"""Net drawing (msfnet_caffe.cli.draw and ``msfnet-caffe draw``): layers as nodes, blobs as edges."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from msfnet_caffe import models
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.cli.draw import DrawError, draw, net_to_dot
from msfnet_caffe.net import Net

REPO = Path(__file__).resolve().parent.parent

NET = """
name: "pair"
layer { name: "left" type: "Input" top: "left" input_param { shape { dim: 1 dim: 3 dim: 8 dim: 16 } } }
layer { name: "right" type: "Input" top: "right" input_param { shape { dim: 1 dim: 3 dim: 8 dim: 16 } } }
layer { name: "conv_l" type: "Convolution" bottom: "left" top: "conv_l"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 stride: 2 } }
layer { name: "relu_l" type: "ReLU" bottom: "conv_l" top: "conv_l" }
layer { name: "conv_r" type: "Convolution" bottom: "right" top: "conv_r"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 stride: 2 } }
layer { name: "corr" type: "Correlation1D" bottom: "conv_l" bottom: "conv_r" top: "corr"
        correlation_param { kernel_size: 1 max_displacement: 2 pad: 2 } }
layer { name: "sum" type: "Eltwise" bottom: "conv_l" bottom: "conv_r" top: "sum"
        eltwise_param { operation: SUM coeff: 1 coeff: -1 } }
layer { name: "joined" type: "Concat" bottom: "corr" bottom: "sum" top: "joined" }
"""


@pytest.fixture
def net():
    return Net(NET, "TEST")


def nodes_and_edges(dot: str):
    nodes = dict(re.findall(r'^\s+(layer_\d+) \[label="([^"]*)"', dot, re.M))
    edges = re.findall(r'^\s+(layer_\d+) -> ("?[\w]+"?) \[label="([^"]*)"\]', dot, re.M)
    return nodes, edges


def test_layers_are_nodes_and_blobs_are_edges(net):
    dot = net_to_dot(net)
    assert dot.startswith('digraph "pair" {') and "rankdir=LR;" in dot
    nodes, edges = nodes_and_edges(dot)
    names = {label.split("\\n")[0]: node for node, label in nodes.items()}
    # The in-place ReLU is folded into conv_l's node, not a node of its own.
    assert set(names) == {"left", "right", "conv_l", "conv_r", "corr", "sum", "joined"}
    assert nodes[names["conv_l"]].split("\\n") == ["conv_l", "(Convolution)", "4 out, kernel 3x3, stride 2, pad 1",
                                                   "+ ReLU"]
    assert "max displacement 2, kernel 1, pad 2" in nodes[names["corr"]]
    assert "SUM 1, -1" in nodes[names["sum"]]
    by_pair = {(source, target): label for source, target, label in edges}
    assert by_pair[(names["conv_l"], names["corr"])] == "conv_l\\n1 4 4 8 (128)"
    assert by_pair[(names["conv_r"], names["sum"])] == "conv_r\\n1 4 4 8 (128)"
    assert by_pair[(names["left"], names["conv_l"])] == "left\\n1 3 8 16 (384)"
    # The net output ends at an oval node.
    assert by_pair[(names["joined"], '"output_joined"')] == "1 9 4 8 (288)"
    assert len(edges) == 9


def test_options(net):
    dot = net_to_dot(net, rankdir="TB", shapes=False)
    assert "rankdir=TB;" in dot and '[label="conv_l"]' in dot and "(128)" not in dot
    with pytest.raises(DrawError, match="rankdir must be one of LR, TB, BT, RL"):
        net_to_dot(net, rankdir="UP")


def test_draw_writes_dot_and_refuses_unknown_formats(net, tmp_path):
    path = draw(net, tmp_path / "pair.dot")
    assert path.read_text() == net_to_dot(net)
    with pytest.raises(DrawError, match="unknown picture format '.jpg'"):
        draw(net, tmp_path / "pair.jpg")
    assert not (tmp_path / "pair.jpg").exists()


def test_draw_renders_with_graphviz_or_says_it_is_missing(net, tmp_path, monkeypatch):
    if shutil.which("dot") is not None:
        path = draw(net, tmp_path / "pair.png")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / "pair.svg").exists() is False
        assert b"<svg" in draw(net, tmp_path / "pair.svg").read_bytes()
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    with pytest.raises(DrawError, match="needs Graphviz's 'dot' program"):
        draw(net, tmp_path / "missing.png")
    assert not (tmp_path / "missing.png").exists()


def test_draw_command_on_msfnet(tmp_path, capsys):
    out = tmp_path / "msfnet.dot"
    model = tmp_path / "msfnet_train.prototxt"  # with Input layers instead of StereoData: no data needed
    model.write_text(models.render("msfnet_train.prototxt", data=None))
    assert main(["draw", "--model", str(model), "--phase", "train", str(out)]) == 0
    assert "Drawing net 'msfnet' (TRAIN" in capsys.readouterr().out
    nodes, edges = nodes_and_edges(out.read_text())
    labels = [label.split("\\n")[0] for label in nodes.values()]
    assert {"conv_convat1_5_3a", "corr", "corr_r", "sgrm3_warp", "loss_disp"} <= set(labels)
    assert not any(label.startswith("relu_") for label in labels)


def test_draw_command_errors(tmp_path, capsys):
    assert main(["draw", "--model", str(tmp_path / "none.prototxt"), str(tmp_path / "x.dot")]) == 1
    assert "none.prototxt: no such model file" in capsys.readouterr().err
    model = tmp_path / "pair.prototxt"
    model.write_text(NET)
    assert main(["draw", "--model", str(model), str(tmp_path / "x.bmp")]) == 1
    assert "unknown picture format '.bmp'" in capsys.readouterr().err
