"""The msfnet-caffe command line: ``net`` on golden and handwritten nets, weights, and broken files."""
from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import pytest
from golden import CASES

from msfnet_caffe.cli.command_line import main

REPO = Path(__file__).resolve().parent.parent

TINY = """
name: "tiny"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "drop" type: "Dropout" bottom: "conv" top: "drop" include { phase: TRAIN } }
layer { name: "up" type: "Deconvolution" bottom: "conv" top: "up"
        convolution_param { num_output: 3 kernel_size: 4 stride: 2 pad: 1 group: 1 } }
"""
# conv: 2·(2·4·8·8 = 512)·3·3·3 = 27648 FLOPs, 4·3·3·3 + 4 = 112 parameters; relu: 512;
# up: 2·(512 inputs)·3·4·4 = 49152 FLOPs, 4·3·4·4 + 3 = 195 parameters, top 2 3 16 16 (1536).


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.prototxt"
    path.write_text(TINY)
    return path


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_tiny_net_lines_and_totals(capsys, tiny):
    code, out, err = run(capsys, "net", "--model", str(tiny))
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert lines[0] == "Net 'tiny' (TEST): 4 layers"
    assert lines[1:] == [
        "data (Input): -> data",
        "    Top shape: 2 3 8 8 (384)",
        "    Parameters: 0  FLOPs: 0",
        "conv (Convolution): data -> conv",
        "    Top shape: 2 4 8 8 (512)",
        "    Parameters: 112  FLOPs: 27648",
        "relu (ReLU): conv -> conv",
        "    Top shape: 2 4 8 8 (512)",
        "    Parameters: 0  FLOPs: 512",
        "up (Deconvolution): conv -> up",
        "    Top shape: 2 3 16 16 (1536)",
        "    Parameters: 195  FLOPs: 49152",
        "Total parameters: 307",
        f"Total FLOPs: {27648 + 512 + 49152}",
        # forward: data (1536 B) + conv's top (2048) + up's top (6144) and its im2col columns (64 pixels · 2 ·
        # 3·4·4 values · 4 B = 24576), the ReLU in place: 34304 B; forward + backward the same (the columns
        # are the peak there too); parameters 307 · 4 B.
        "Memory (estimated from the shapes): parameters 1.2 KiB, forward 33.5 KiB, forward + backward 33.5 KiB",
    ]


def test_phase_selects_include_rules(capsys, tiny):
    code, out, _ = run(capsys, "net", "--model", str(tiny), "--phase", "TRAIN")
    assert code == 0
    assert "Net 'tiny' (TRAIN): 5 layers" in out
    assert "drop (Dropout): conv -> drop" in out
    assert f"Total FLOPs: {27648 + 512 + 512 + 49152}" in out
    code, out, _ = run(capsys, "net", "--model", str(tiny), "--phase", "test")
    assert code == 0 and "drop" not in out


def test_golden_net_with_weights_and_shared_parameters(capsys):
    case = CASES / "dispnet_mini"
    code, out, err = run(capsys, "net", "--model", str(case / "net.prototxt"),
                         "--weights", str(case / "weights.caffemodel"))
    assert code == 0 and err == ""
    assert "copied 7 layer(s)" in out and "ignored 1 file layer(s)" in out
    assert "fuse (Concat): conv2_l, conv2_r -> fuse\n    Top shape: 1 32 8 16 (4096)\n" in out
    # conv1_r and conv2_r share conv1_l's and conv2_l's blobs: counted once in the total.
    per_layer = sum(int(line.split()[1]) for line in out.splitlines() if line.startswith("    Parameters:"))
    assert per_layer == 20457 and "Total parameters: 19065" in out


def test_golden_conv_totals(capsys):
    case = CASES / "conv_k3s1p1"  # 2x4x9x11 -> 6 outputs, kernel 3
    code, out, _ = run(capsys, "net", "--model", str(case / "net.prototxt"),
                       "--weights", str(case / "weights.caffemodel"))
    assert code == 0
    assert "    Top shape: 2 6 9 11 (1188)" in out
    assert f"Total parameters: {6 * 4 * 9 + 6}" in out and f"Total FLOPs: {2 * 1188 * 4 * 9}" in out


def test_weights_that_do_not_fit(capsys):
    code, _, err = run(capsys, "net", "--model", str(CASES / "conv_k3s1p1" / "net.prototxt"), "--weights",
                       str(CASES / "conv_k5s2p2" / "weights.caffemodel"))
    assert code == 1 and "Traceback" not in err
    assert err.startswith("msfnet-caffe: error: ") and "shape mismatch" in err and len(err.splitlines()) == 1


def test_truncated_weights(capsys, tmp_path):
    bad = tmp_path / "cut.caffemodel"
    bad.write_bytes((CASES / "conv_k3s1p1" / "weights.caffemodel").read_bytes()[:-5])
    code, _, err = run(capsys, "net", "--model", str(CASES / "conv_k3s1p1" / "net.prototxt"), "--weights", str(bad))
    assert code == 1 and "truncated" in err and "Traceback" not in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("text, pattern", [
    ('layer { name: "a" type "Input" }', ":1:24: expected ':' or '{' after field name 'type'"),
    ('layer { name: "a" type: "Nope" top: "a" }', "unknown layer type 'Nope'"),
    ('layer { name: "a" type: "Input" top: "a" input_param { shap { dim: 1 } } }', "has no field 'shap'"),
    ('layer { name: "r" type: "ReLU" bottom: "x" top: "y" }', "unknown bottom blob 'x'"),
])
def test_broken_model_files(capsys, tmp_path, text, pattern):
    path = tmp_path / "bad.prototxt"
    path.write_text(text)
    code, out, err = run(capsys, "net", "--model", str(path))
    assert code == 1 and out == ""
    assert err.startswith(f"msfnet-caffe: error: {path}") and pattern in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def test_missing_files(capsys, tmp_path, tiny):
    code, _, err = run(capsys, "net", "--model", str(tmp_path / "none.prototxt"))
    assert code == 1 and err == f"msfnet-caffe: error: {tmp_path / 'none.prototxt'}: no such model file\n"
    code, _, err = run(capsys, "net", "--model", str(tiny), "--weights", str(tmp_path / "none.caffemodel"))
    assert code == 1 and "no such weights file" in err


def test_project_errors_print_one_line_and_bugs_a_traceback(capsys, monkeypatch, tiny):
    from msfnet_caffe import net as net_module
    from msfnet_caffe.errors import LocatedError, MissingFileError, MsfnetCaffeError

    def failing(error):
        def build(*args, **kwargs):
            raise error
        return build

    # A project error, located or not, is one line and exit code 1, as is an OS error about a named file.
    for error in (LocatedError("a.prototxt:3:4", "bad thing", subject="layer 'x' (T)"), MissingFileError("n", "net"),
                  PermissionError(13, "Permission denied", "w.caffemodel"),
                  # the machine's lack (space, a file-size limit), even where the error names no file
                  OSError(errno.ENOSPC, "No space left on device"), OSError(errno.EFBIG, "File too large")):
        monkeypatch.setattr(net_module, "Net", failing(error))
        code, out, err = run(capsys, "net", "--model", str(tiny))
        assert code == 1 and out == "" and len(err.splitlines()) == 1, err
        assert err.startswith("msfnet-caffe: error: ") and str(error) in err
    assert isinstance(MissingFileError("n", "net"), FileNotFoundError)
    assert issubclass(LocatedError, MsfnetCaffeError)
    # Anything else is a bug: it propagates (python -m shows its traceback).
    for error in (KeyError("oops"), ValueError("an internal check"), OSError("no file named")):
        monkeypatch.setattr(net_module, "Net", failing(error))
        with pytest.raises(type(error)):
            main(["net", "--model", str(tiny)])
    capsys.readouterr()


def test_every_project_error_is_one_family():
    from msfnet_caffe.files.caffemodel import CaffeModelFormatError, CaffeWeightsError
    from msfnet_caffe.data.formats import DataError
    from msfnet_caffe.runtime.device import DeviceError
    from msfnet_caffe.cli.draw import DrawError
    from msfnet_caffe.errors import LocatedError, MsfnetCaffeError, UsageError
    from msfnet_caffe.layers.base import LayerError
    from msfnet_caffe.layers.fillers import FillerError
    from msfnet_caffe.net import NetError
    from msfnet_caffe.netspec import NetSpecError
    from msfnet_caffe.proto import PrototxtSyntaxError, SchemaError
    from msfnet_caffe.solver import DistributedError, SolverError
    from msfnet_caffe.solver.resume_state import ResumeStateError
    from msfnet_caffe.runtime.workers import WorkerError

    for error in (PrototxtSyntaxError, SchemaError, LayerError, FillerError, NetError):
        assert issubclass(error, LocatedError) and issubclass(error, ValueError), error
    for error in (NetSpecError, SolverError, ResumeStateError, DistributedError, DrawError, DataError,
                  CaffeModelFormatError, CaffeWeightsError, UsageError, DeviceError):
        assert issubclass(error, MsfnetCaffeError) and issubclass(error, ValueError), error
    assert issubclass(WorkerError, MsfnetCaffeError) and issubclass(WorkerError, RuntimeError)
    located = PrototxtSyntaxError("expected ':'", "f.prototxt", 2, 5)
    assert str(located) == "f.prototxt:2:5: expected ':'" and str(located.location) == "f.prototxt:2:5"
    assert located.reason == "expected ':'"


def test_unexpected_exception_shows_its_traceback(tmp_path):
    script = ("import sys\nfrom msfnet_caffe.cli import command_line as cli\n"
              "def boom(args, out):\n    raise KeyError('internal bug')\n"
              "cli._cmd_kitti_split = boom\n"
              "sys.exit(cli.main(['kitti-split', '--out-dir', sys.argv[1]]))\n")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 1 and "Traceback" in done.stderr and "KeyError: 'internal bug'" in done.stderr
    assert "msfnet-caffe: error" not in done.stderr


def test_data_tools_are_commands(capsys, tmp_path):
    code, out, err = run(capsys, "kitti-split", "--out-dir", str(tmp_path / "a"))
    assert code == 0 and out.split() == [str(tmp_path / "a" / n) for n in ("kitti2015_train.txt", "kitti2015_val.txt")]
    code, out, err = run(capsys, "crl-filter", "--root", str(tmp_path / "nowhere"), "--split", "TEST", "--out",
                         str(tmp_path / "l.txt"))
    assert code == 1 and len(err.splitlines()) == 1 and err.startswith("msfnet-caffe: error: "), err


def test_usage_errors_exit_2(capsys):
    for argv in ([], ["net"], ["net", "--model", "x", "--phase", "DEPLOY"], ["bogus"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
    capsys.readouterr()


def test_python_dash_m(tiny):
    done = subprocess.run([sys.executable, "-m", "msfnet_caffe", "net", "--model", str(tiny)], cwd=REPO,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "Total parameters: 307" in done.stdout
    done = subprocess.run([sys.executable, "-m", "msfnet_caffe", "net", "--model", str(tiny) + ".missing"],
                          cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 1 and "Traceback" not in done.stderr


def test_correlation1d_flops(capsys, tmp_path):
    """2 · top_count · C for Correlation1D."""
    path = tmp_path / "corr.prototxt"
    path.write_text("""
layer { name: "a" type: "Input" top: "a" top: "b"
        input_param { shape { dim: 1 dim: 8 dim: 6 dim: 10 } shape { dim: 1 dim: 8 dim: 6 dim: 10 } } }
layer { name: "corr" type: "Correlation1D" bottom: "a" bottom: "b" top: "corr"
        correlation_param { kernel_size: 1 max_displacement: 4 pad: 4 } }
""")
    code, out, err = run(capsys, "net", "--model", str(path))
    assert code == 0, err
    assert "corr (Correlation1D): a, b -> corr\n    Top shape: 1 9 6 10 (540)\n    Parameters: 0  FLOPs: 8640\n" in out


def test_neg_relu_counts_like_relu(capsys, tmp_path):
    """Every element-wise layer counts one FLOP per top element: NegReLU as ReLU (it counted 0 when the command
    kept a list of type names)."""
    path = tmp_path / "neg.prototxt"
    path.write_text("""
layer { name: "a" type: "Input" top: "a" input_param { shape { dim: 2 dim: 3 dim: 4 dim: 5 } } }
layer { name: "pos" type: "ReLU" bottom: "a" top: "pos" }
layer { name: "neg" type: "NegReLU" bottom: "a" top: "neg" relu_param { negative_slope: 0.1 } }
""")
    code, out, err = run(capsys, "net", "--model", str(path))
    assert code == 0, err
    assert "pos (ReLU): a -> pos\n    Top shape: 2 3 4 5 (120)\n    Parameters: 0  FLOPs: 120\n" in out
    assert "neg (NegReLU): a -> neg\n    Top shape: 2 3 4 5 (120)\n    Parameters: 0  FLOPs: 120\n" in out
    assert "Total FLOPs: 240" in out
