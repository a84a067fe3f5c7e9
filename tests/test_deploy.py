"""The deploy command (msfnet_caffe.cli.deploy): the fork demo's template variables, the committed DispNetC template,
an end-to-end run on a small synthetic pair through `msfnet-caffe deploy`, list mode, the errors, and weights
with the layer names and blob shapes of the released DispNetCorr1D model."""
from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import torch

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.files.caffemodel import CaffeLayer, CaffeWeightsError, write_caffemodel
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.data.formats import read_pfm
from msfnet_caffe.cli.deploy import TEMPLATE_PATH, dispnetc_template, fill_template, template_values
from msfnet_caffe.errors import LocatedError
from msfnet_caffe.models import dispnetc
from msfnet_caffe.net import Net
from msfnet_caffe.net_io import copy_from, save
from msfnet_caffe.proto import parse

HEIGHT, WIDTH = 70, 100


def test_template_values_as_the_demo_script():
    assert template_values(960, 540) == {
        "$ADAPTED_WIDTH": "960", "$ADAPTED_HEIGHT": "576", "$TARGET_WIDTH": "960", "$TARGET_HEIGHT": "540",
        "$SCALE_WIDTH": "1.00000000", "$SCALE_HEIGHT": "0.93750000"}
    values = template_values(WIDTH, HEIGHT)
    assert (values["$ADAPTED_WIDTH"], values["$ADAPTED_HEIGHT"], values["$SCALE_WIDTH"]) == ("128", "128",
                                                                                             "0.78125000")
    assert template_values(1242, 375)["$ADAPTED_WIDTH"] == "1280"


def test_fill_template_and_a_variable_left_over():
    text = "a: $TARGET_WIDTH\n# $COMMENTED is fine\nb: $TARGET_WIDTHS\nc: $OTHER\n"
    values = template_values(64, 64)
    with pytest.raises(LocatedError, match=r"^t.prototxt:4:4: template variable \$OTHER is not one"):
        fill_template(text, values, "t.prototxt")
    assert fill_template("a: $TARGET_WIDTH\n", values) == "a: 64\n"


def test_committed_template_is_generated():
    assert TEMPLATE_PATH.read_text() == dispnetc_template()


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(5)
    left = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    paths = tmp_path / "left.png", tmp_path / "right.png"
    for path, image in zip(paths, (left, right)):
        cv2.imwrite(str(path), image)
    return [str(p) for p in paths]


@pytest.fixture(scope="module")
def weights(tmp_path_factory, pair):
    tmp_path = tmp_path_factory.mktemp("weights")
    filled = fill_template(TEMPLATE_PATH.read_text(), template_values(WIDTH, HEIGHT))
    (tmp_path / "lists" / "tmp").mkdir(parents=True)
    for name in ("img1.txt", "img2.txt"):
        (tmp_path / "lists" / "tmp" / name).write_text(pair[0] + "\n")
    cwd = os.getcwd()
    os.chdir(tmp_path / "lists")
    try:
        net = Net(parse(filled, "deploy.prototxt"), "TEST", seed=3)
    finally:
        os.chdir(cwd)
    path = tmp_path / "dispnetc_random.caffemodel"
    save(net, path)
    return str(path)


def test_end_to_end_through_the_deploy_command(tmp_path, pair, weights, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, *pair, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "$ADAPTED_WIDTH = 128" in printed and "dispnetc-pred-0000000.pfm" in printed
    assert sorted(os.listdir(out)) == ["deploy.prototxt", "dispnetc-pred-0000000.pfm"]
    disparity = read_pfm(out / "dispnetc-pred-0000000.pfm")
    assert disparity.shape == (HEIGHT, WIDTH) and np.isfinite(disparity).all()

    # The same filled net, run by hand from a folder holding tmp/img1.txt, tmp/img2.txt (as the demo runs it).
    run = tmp_path / "by_hand"
    (run / "tmp").mkdir(parents=True)
    for name, image in zip(("img1.txt", "img2.txt"), pair):
        (run / "tmp" / name).write_text(image + "\n")
    monkeypatch.chdir(run)
    net = Net(str(out / "deploy.prototxt"), "TEST", keep_blobs=True)  # its blobs are read below
    copy_from(net, weights)
    with torch.no_grad():
        net()
    assert np.array_equal(disparity, -net.blobs["disp_final"][0, 0].numpy())  # PFMWriter negates
    assert (run / "dispnetc-pred-0000000.pfm").exists()
    # Its body is the generated DispNetC: fed the same (preprocessed) images, that net gives the same disp.
    plain = Net(dispnetc(height=128, width=128).to_message(), "TEST")
    copy_from(plain, weights)
    with torch.no_grad():
        feeds = {side: (net.blobs[side] + 0.5) * 255 for side in ("image_left", "image_right")}
        torch.testing.assert_close(plain(**feeds)["disp"], net.blobs["disp"], rtol=1e-4, atol=1e-4)


def test_lists_number_the_passes(tmp_path, pair, weights):
    lefts, rights = tmp_path / "lefts.txt", tmp_path / "rights.txt"
    lefts.write_text(f"{pair[0]}\n\n{pair[1]}\n")
    rights.write_text(f"{pair[1]}\n{pair[0]}\n")
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, str(lefts), str(rights),
                 "--out", str(out)]) == 0
    first, second = (read_pfm(out / f"dispnetc-pred-000000{i}.pfm") for i in range(2))
    assert first.shape == second.shape == (HEIGHT, WIDTH) and not np.array_equal(first, second)


def test_errors(tmp_path, pair, weights, capsys):
    out = str(tmp_path / "out")
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, pair[0],
                 str(tmp_path / "gone.png"), "--out", out]) == 1
    assert "gone.png: no such image file" in capsys.readouterr().err
    bad = tmp_path / "bad.tpl.prototxt"
    bad.write_text(TEMPLATE_PATH.read_text().replace("crop_height: $TARGET_HEIGHT", "crop_height: $CROP", 1))
    line = next(i for i, text in enumerate(bad.read_text().split("\n"), 1) if "$CROP" in text)
    assert main(["deploy", "--template", str(bad), "--weights", weights, *pair, "--out", out]) == 1
    assert f"{bad}:{line}:18: template variable $CROP" in capsys.readouterr().err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, pair[0], str(small),
                 "--out", out]) == 1
    assert "do not all have the same size" in capsys.readouterr().err
    assert main(["deploy", "--template", str(TEMPLATE_PATH), *pair, "--out", out]) == 1
    assert "--weights W.caffemodel is required" in capsys.readouterr().err


# The released DispNetCorr1D model (the fork's models/DispNetCorr1D/model/deploy.tpl.prototxt): its layers with
# blobs, as (name, type, bottom channels, top channels, kernel).
RELEASED = [
    ("conv1", "Convolution", 3, 64, 7), ("conv2", "Convolution", 64, 128, 5),
    ("conv_redir", "Convolution", 128, 64, 1), ("conv3", "Convolution", 81 + 64, 256, 5),
    ("conv3_1", "Convolution", 256, 256, 3), ("conv4", "Convolution", 256, 512, 3),
    ("conv4_1", "Convolution", 512, 512, 3), ("conv5", "Convolution", 512, 512, 3),
    ("conv5_1", "Convolution", 512, 512, 3), ("conv6", "Convolution", 512, 1024, 3),
    ("conv6_1", "Convolution", 1024, 1024, 3),
    ("deconv5", "Deconvolution", 1024, 512, 4), ("Convolution1", "Convolution", 1024, 1, 3),
    ("upsample_flow6to5", "Deconvolution", 1, 1, 4), ("Convolution2", "Convolution", 512 + 512 + 1, 512, 3),
    ("deconv4", "Deconvolution", 512, 256, 4), ("Convolution3", "Convolution", 512, 1, 3),
    ("upsample_flow5to4", "Deconvolution", 1, 1, 4), ("Convolution4", "Convolution", 512 + 256 + 1, 256, 3),
    ("deconv3", "Deconvolution", 256, 128, 4), ("Convolution5", "Convolution", 256, 1, 3),
    ("upsample_flow4to3", "Deconvolution", 1, 1, 4), ("Convolution6", "Convolution", 256 + 128 + 1, 128, 3),
    ("deconv2", "Deconvolution", 128, 64, 4), ("Convolution7", "Convolution", 128, 1, 3),
    ("upsample_flow3to2", "Deconvolution", 1, 1, 4), ("Convolution8", "Convolution", 128 + 64 + 1, 64, 3),
    ("deconv1", "Deconvolution", 64, 32, 4), ("Convolution9", "Convolution", 64, 1, 3),
    ("upsample_flow2to1", "Deconvolution", 1, 1, 4), ("Convolution10", "Convolution", 64 + 32 + 1, 32, 3),
    ("Convolution11", "Convolution", 32, 1, 3),
]


def released_names_net() -> Net:
    """A net with the released model's layer names and parameter shapes (each fed by its own Input layer: the
    check is the load by name, not the wiring), and its two DataAugmentation layers as the template declares them."""
    layers = []
    for name in ("img0s_aug", "img1s_aug"):
        layers.append(f'layer {{ name: "in_{name}" type: "Input" top: "in_{name}" '
                      f'input_param {{ shape {{ dim: 1 dim: 3 dim: 16 dim: 24 }} }} }}\n'
                      f'layer {{ name: "{name}" type: "DataAugmentation" bottom: "in_{name}" top: "{name}" '
                      f'augmentation_param {{ augment_during_test: true recompute_mean: 1000 mean_per_pixel: false '
                      f'crop_width: 24 crop_height: 16 }} }}\n')
    for name, kind, channels, outputs, kernel in RELEASED:
        geometry = f"pad: {(kernel - 1) // 2} kernel_size: {kernel}" if kind == "Convolution" else \
            "pad: 1 kernel_size: 4 stride: 2"
        layers.append(f'layer {{ name: "in_{name}" type: "Input" top: "in_{name}" '
                      f'input_param {{ shape {{ dim: 1 dim: {channels} dim: 2 dim: 2 }} }} }}\n'
                      f'layer {{ name: "{name}" type: "{kind}" bottom: "in_{name}" top: "{name}" '
                      f'convolution_param {{ num_output: {outputs} {geometry} }} }}\n')
    return Net(parse("".join(layers), "released_names.prototxt"), "TEST")


def released_blobs():
    blobs = []
    for index, (name, kind, channels, outputs, kernel) in enumerate(RELEASED):
        shape = (outputs, channels, kernel, kernel) if kind == "Convolution" else (channels, outputs, kernel, kernel)
        weight = np.zeros(shape, np.float32)
        weight.reshape(-1)[0] = index + 1  # a mark to recognise the layer by
        blobs.append(CaffeLayer(name, kind, blobs=[weight, np.full((outputs,), index, np.float32)]))
    for side, name in enumerate(("img0s_aug", "img1s_aug")):
        mean = np.full((1, 3, 384, 768), 0.4, np.float32)  # the training crop's per-pixel mean
        blobs.insert(side, CaffeLayer(name, "DataAugmentation", blobs=[
            np.full((1, 1, 1, 1), 1.2e6, np.float32), mean,
            np.array([0.41, 0.43, 0.4 + side / 10], np.float32).reshape(1, 3, 1, 1)]))
    return blobs


@pytest.fixture(scope="module")
def released_weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("released") / "DispNetCorr1D_CVPR2016_layout.caffemodel"
    write_caffemodel(path, released_blobs())
    return path


def test_weights_with_the_released_names_and_shapes(tmp_path, released_weights):
    path = tmp_path / "wrong.caffemodel"
    net = released_names_net()
    summary = copy_from(net, released_weights)
    assert summary.copied == ["img0s_aug", "img1s_aug"] + [r[0] for r in RELEASED] and not summary.missing
    for index, (name, *_rest) in enumerate(RELEASED):
        weight, bias = net.params[name]
        assert weight.reshape(-1)[0].item() == index + 1 and torch.all(bias == index)
    for side, name in enumerate(("img0s_aug", "img1s_aug")):
        counter, pixel, channel = net.layer(name).blobs
        assert counter.item() == 1.2e6 and tuple(pixel.shape) == (1, 3, 16, 24)
        torch.testing.assert_close(channel.reshape(-1), torch.tensor([0.41, 0.43, 0.4 + side / 10]))
    x = torch.full((1, 3, 16, 24), 0.5)
    out = net(**{f"in_{r[0]}": torch.zeros(net.fed_blobs[f"in_{r[0]}"]) for r in RELEASED},
              in_img0s_aug=x, in_img1s_aug=x)
    torch.testing.assert_close(out["img0s_aug"][0, :, 0, 0], torch.tensor([0.09, 0.07, 0.1]))

    wrong = released_blobs()
    wrong[2 + 3] = CaffeLayer("conv3", "Convolution", blobs=[np.zeros((256, 144, 5, 5), np.float32),
                                                              np.zeros(256, np.float32)])
    write_caffemodel(path, wrong)
    with pytest.raises(CaffeWeightsError, match=r"blob 0 of layer 'conv3': shape mismatch: the net's shape is "
                                                r"256 145 5 5 \(928000\), the weights file's shape is 256 144 5 5"):
        copy_from(released_names_net(), path)


def test_input_fed_net_for_test_and_infer(tmp_path, weights):
    rng = np.random.default_rng(8)
    left = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    pair = [str(tmp_path / "l.png"), str(tmp_path / "r.png")]
    cv2.imwrite(pair[0], left)
    cv2.imwrite(pair[1], np.roll(left, -2, axis=1))
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, *pair,
                 "--out", str(tmp_path / "deployed")]) == 0
    net_file = tmp_path / "input_fed.prototxt"
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--input-net", str(net_file), "--size", "128x64"]) == 0
    net = Net(str(net_file), "TEST")
    assert net.fed_blobs == {"img0": (1, 3, 64, 128), "img1": (1, 3, 64, 128)} and net.outputs == ["pfm_disp"]
    assert main(["infer", "--model", str(net_file), "--weights", weights, *pair,
                 "--out", str(tmp_path / "inferred")]) == 0
    np.testing.assert_allclose(read_pfm(tmp_path / "inferred" / "l.pfm"),
                               read_pfm(tmp_path / "deployed" / "dispnetc-pred-0000000.pfm"), rtol=0, atol=1e-5)
    with pytest.raises(SystemExit):
        main(["deploy", "--template", str(TEMPLATE_PATH), "--input-net", str(net_file), "--size", "128"])


def fork_layout_template() -> str:
    """A deploy template wired as the fork's DispNetCorr1D deploy.tpl.prototxt is (its layer names, types, blobs
    and variables; unnamed Silence layers, two-bottom conv1 / conv2, one-bottom Eltwise scaling), written from
    those facts for this test."""
    out = []

    def conv(name, bottoms, tops, n, k, stride=1, pad=None, kind="Convolution"):
        pad = (k - 1) // 2 if pad is None else pad
        wires = "".join(f' bottom: "{b}"' for b in bottoms) + "".join(f' top: "{t}"' for t in tops)
        out.append(f'layer {{ name: "{name}" type: "{kind}"{wires} convolution_param {{ num_output: {n} pad: {pad} '
                   f'kernel_size: {k} stride: {stride} engine: CUDNN }} }}\n')
        for top in tops:  # the leaky ReLUs follow the conv* and deconv* layers, not the predictions
            if name.startswith(("conv", "deconv")):
                out.append(f'layer {{ name: "relu_{top}" type: "ReLU" bottom: "{top}" top: "{top}" '
                           f'relu_param {{ negative_slope: 0.1 }} }}\n')

    for i in range(2):
        out.append(f'layer {{ name: "Image{i + 1}" type: "ImageData" top: "img{i}" top: "label{i}" '
                   f'image_data_param {{ source: "tmp/img{i + 1}.txt" batch_size: 1 }} }}\n'
                   f'layer {{ type: "Silence" bottom: "label{i}" }}\n'
                   f'layer {{ name: "Eltwise{i + 1}" type: "Eltwise" bottom: "img{i}" top: "img{i}s" '
                   f'eltwise_param {{ operation: SUM coeff: 0.00392156862745098 }} }}\n'
                   f'layer {{ name: "img{i}s_aug" type: "DataAugmentation" bottom: "img{i}s" top: "img{i}_nomean" '
                   f'augmentation_param {{ augment_during_test: true recompute_mean: 1000 mean_per_pixel: false '
                   f'crop_width: $TARGET_WIDTH crop_height: $TARGET_HEIGHT }} }}\n'
                   f'layer {{ name: "Resample{i + 1}" type: "Resample" bottom: "img{i}_nomean" top: "img{i}_r" '
                   f'resample_param {{ width: $ADAPTED_WIDTH height: $ADAPTED_HEIGHT type: LINEAR }} }}\n')
    conv("conv1", ["img0_r", "img1_r"], ["conv1a", "conv1b"], 64, 7, 2)
    conv("conv2", ["conv1a", "conv1b"], ["conv2a", "conv2b"], 128, 5, 2)
    conv("conv_redir", ["conv2a"], ["conv_redir"], 64, 1)
    out.append('layer { name: "corr" type: "Correlation1D" bottom: "conv2a" bottom: "conv2b" top: "corr" '
               'correlation_param { pad: 40 kernel_size: 1 max_displacement: 40 stride_1: 1 stride_2: 1 } }\n'
               'layer { name: "Concat1" type: "Concat" bottom: "corr" bottom: "conv_redir" top: "blob16" }\n')
    previous = "blob16"
    for name, n, stride in (("conv3", 256, 2), ("conv3_1", 256, 1), ("conv4", 512, 2), ("conv4_1", 512, 1),
                            ("conv5", 512, 2), ("conv5_1", 512, 1), ("conv6", 1024, 2), ("conv6_1", 1024, 1)):
        conv(name, [previous], [name], n, 5 if name == "conv3" else 3, stride)
        previous = name
    conv("Convolution1", [previous], ["predict_flow6"], 1, 3)
    skips = {5: ("conv5_1", 512), 4: ("conv4_1", 256), 3: ("conv3_1", 128), 2: ("conv2a", 64), 1: ("conv1a", 32)}
    prediction, features = "predict_flow6", previous
    for level in range(5, 0, -1):
        skip, n = skips[level]
        up = f"upsampled_flow{level + 1}_to_{level}"
        conv(f"deconv{level}", [features], [f"deconv{level}"], n, 4, 2, 1, "Deconvolution")
        conv(f"upsample_flow{level + 1}to{level}", [prediction], [up], 1, 4, 2, 1, "Deconvolution")
        out.append(f'layer {{ name: "Concat{7 - level}" type: "Concat" bottom: "{skip}" bottom: "deconv{level}" '
                   f'bottom: "{up}" top: "blob_{level}" }}\n')
        conv(f"Convolution{2 * (6 - level)}", [f"blob_{level}"], [f"concat{level}"], n, 3)
        conv(f"Convolution{2 * (6 - level) + 1}", [f"concat{level}"], [f"predict_flow{level}"], 1, 3)
        prediction, features = f"predict_flow{level}", f"concat{level}"
    out.append('layer { name: "Resample4" type: "Resample" bottom: "predict_flow1" top: "predict_disp_resize" '
               'resample_param { width: $TARGET_WIDTH height: $TARGET_HEIGHT type: LINEAR } }\n'
               'layer { name: "Eltwise4" type: "Eltwise" bottom: "predict_disp_resize" top: "predict_disp_final" '
               'eltwise_param { operation: SUM coeff: $SCALE_WIDTH } }\n'
               'layer { name: "PFMWriter1" type: "PFMWriter" bottom: "predict_disp_final" '
               'writer_param { folder: "." prefix: "dispnet-corr1d-pred-" suffix: "" scale: 1.0 } }\n'
               'layer { name: "FloatWriter1" type: "FloatWriter" bottom: "predict_disp_final" '
               'writer_param { folder: "." prefix: "dispnet-corr1d-pred-" suffix: "" scale: 1.0 } }\n')
    return "".join(out)


def test_released_layout_runs_through_deploy(tmp_path, pair, released_weights):
    template = tmp_path / "deploy.tpl.prototxt"
    template.write_text(fork_layout_template())
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(template), "--weights", str(released_weights), *pair,
                 "--out", str(out)]) == 0
    disparity = read_pfm(out / "dispnet-corr1d-pred-0000000.pfm")
    assert disparity.shape == (HEIGHT, WIDTH) and np.isfinite(disparity).all()
    # The FloatWriter beside it (the fork's template has both) writes the same values, not negated.
    float3 = (out / "dispnet-corr1d-pred-0000000.float3").read_bytes()
    header = f"float\n3\n{WIDTH}\n{HEIGHT}\n1\n".encode()
    assert float3.startswith(header)
    assert np.array_equal(np.frombuffer(float3[len(header):], "<f4").reshape(HEIGHT, WIDTH), -disparity)


# --- iResNet's templates, as its test_rob.py fills them (and deploy_iresnet.tpl.prototxt's $IMG_NUM, which no
# released script fills)

def iresnet_layout_template(writer: str) -> str:
    """A template wired as iResNet's deploy templates are (ImageData lists, one-bottom Eltwise scaling,
    DataAugmentation to the target size, Resample to the adapted size, the disparity resampled back and scaled by
    $SCALE_WIDTH, a PFMWriter), with a small net in between; ``writer`` is the PFMWriter's writer_param."""
    out = []
    for i in range(2):
        out.append(f'layer {{ name: "Image{i + 1}" type: "ImageData" top: "img{i}" top: "label{i}" '
                   f'image_data_param {{ source: "tmp/img{i + 1}.txt" batch_size: 1 }} }}\n'
                   f'layer {{ type: "Silence" bottom: "label{i}" }}\n'
                   f'layer {{ name: "Eltwise{i + 1}" type: "Eltwise" bottom: "img{i}" top: "img{i}s" '
                   f'eltwise_param {{ operation: SUM coeff: 0.00392156862745098 }} }}\n'
                   f'layer {{ name: "img{i}s_aug" type: "DataAugmentation" bottom: "img{i}s" top: "img{i}_nomean" '
                   f'augmentation_param {{ augment_during_test: true recompute_mean: 1000 mean_per_pixel: false '
                   f'crop_width: $TARGET_WIDTH crop_height: $TARGET_HEIGHT }} }}\n'
                   f'layer {{ name: "Resample{i + 1}" type: "Resample" bottom: "img{i}_nomean" top: "img{i}_aug" '
                   f'resample_param {{ width: $ADAPTED_WIDTH height: $ADAPTED_HEIGHT type: LINEAR antialias: true }} }}\n')
    out.append('layer { name: "pair" type: "Concat" bottom: "img0_aug" bottom: "img1_aug" top: "pair" }\n'
               'layer { name: "predict" type: "Convolution" bottom: "pair" top: "predict_disp_itr2" '
               'convolution_param { num_output: 1 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }\n'
               'layer { name: "Resample_out" type: "Resample" bottom: "predict_disp_itr2" top: "disp_resize" '
               'resample_param { width: $TARGET_WIDTH height: $TARGET_HEIGHT type: LINEAR } }\n'
               'layer { name: "Eltwise_out" type: "Eltwise" bottom: "disp_resize" top: "predict_disp_final_itr2" '
               'eltwise_param { operation: SUM coeff: $SCALE_WIDTH } }\n'
               f'layer {{ name: "PFMWriter_itr2" type: "PFMWriter" bottom: "predict_disp_final_itr2" '
               f'writer_param {{ {writer} scale: 1.0 }} }}\n')
    return "".join(out)


def test_iresnet_rob_values_as_its_test_rob_py():
    from msfnet_caffe.cli.deploy import iresnet_rob_values

    small = iresnet_rob_values(640, 480)  # 1.4 x 640 -> 896, 1.5 x 480 -> 768: under the cap
    assert (small["$ADAPTED_WIDTH"], small["$ADAPTED_HEIGHT"], small["$SCALE_WIDTH"]) == ("896", "768", "0.71428571")
    # Middlebury 2014 half size: 2112 x 1536 exceeds 1034496 pixels; s = 0.5647: width floor(18.6) = 18 -> 1152,
    # height ceil(13.55) = 14 -> 896 (1152 x 896 = 1032192 fits, so the ceiling stands).
    capped = iresnet_rob_values(1482, 994)
    assert (capped["$ADAPTED_WIDTH"], capped["$ADAPTED_HEIGHT"]) == ("1152", "896")
    assert iresnet_rob_values(1242, 375)["$ADAPTED_WIDTH"] == "1792"  # KITTI: 1792 x 576
    assert (capped["$TARGET_FOLDER"], capped["$METHOD_NAME"], capped["$METHOD_NAME_MIRROR"]) == (
        ".", "disp0iResNet_ROB", "disp0iResNet_ROB_s")
    assert template_values(64, 64, "iresnet-rob", {"METHOD_NAME": "scene"})["$METHOD_NAME"] == "scene"


def test_iresnet_rob_template_runs_as_test_rob_py_runs_it(tmp_path, pair, capsys):
    template = tmp_path / "deploy_iResNet_ROB.tpl.prototxt"
    template.write_text(iresnet_layout_template('folder: "$TARGET_FOLDER" prefix: "$METHOD_NAME" suffix: ""'))
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(template), "--no-weights", "--script", "iresnet-rob", *pair,
                 "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "$ADAPTED_WIDTH = 192, $ADAPTED_HEIGHT = 128" in printed  # 1.4 x 100 -> 192, 1.5 x 70 -> 128
    # iResNet's PFMWriter: a batch of one is folder/prefix suffix.pfm, no pass number (test_rob.py reads it so).
    disparity = read_pfm(out / "disp0iResNet_ROB.pfm")
    assert disparity.shape == (HEIGHT, WIDTH) and np.isfinite(disparity).all()
    lists = [tmp_path / "l.txt", tmp_path / "r.txt"]
    for path, image in zip(lists, pair):
        path.write_text(f"{image}\n{image}\n")
    assert main(["deploy", "--template", str(template), "--no-weights", "--script", "iresnet-rob",
                 *map(str, lists), "--out", str(out)]) == 1
    assert "--script iresnet-rob runs one pair (2 given)" in capsys.readouterr().err


def test_a_variable_no_script_fills_is_set_on_the_command_line(tmp_path, pair, capsys):
    # deploy_iresnet.tpl.prototxt numbers its files with $IMG_NUM, which none of iResNet's released scripts sets.
    template = tmp_path / "deploy_iresnet.tpl.prototxt"
    template.write_text(iresnet_layout_template('folder: "./results_itr2/" prefix: "iresnet-kitti-" '
                                                'suffix: "$IMG_NUM"'))
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(template), "--no-weights", *pair, "--out", str(out)]) == 1
    assert "template variable $IMG_NUM is not one the deploy command fills" in capsys.readouterr().err
    assert main(["deploy", "--template", str(template), "--no-weights", *pair, "--set", "IMG_NUM=_000004",
                 "--out", str(out)]) == 0
    assert read_pfm(out / "results_itr2" / "iresnet-kitti-0000000_000004.pfm").shape == (HEIGHT, WIDTH)


def test_weights_with_the_template_s_layer_names_and_shapes_load_and_run(tmp_path, pair, capsys):
    # A .caffemodel built from the template's declared shapes (the layout of a released iResNet model) loads by
    # name, shape-checked, and gives what the net with those weights gives; a blob of another shape is one line.
    from msfnet_caffe.cli.deploy import template_values as values_of

    text = iresnet_layout_template('folder: "$TARGET_FOLDER" prefix: "$METHOD_NAME" suffix: ""')
    template = tmp_path / "deploy_iResNet_ROB.tpl.prototxt"
    template.write_text(text)
    lists = tmp_path / "lists" / "tmp"
    lists.mkdir(parents=True)
    for index, name in enumerate(("img1.txt", "img2.txt")):
        (lists / name).write_text(pair[index] + "\n")
    filled = parse(fill_template(text, values_of(WIDTH, HEIGHT, "iresnet-rob")), "t.prototxt")
    weights = tmp_path / "iresnet_layout.caffemodel"
    cwd = os.getcwd()
    os.chdir(lists.parent)  # the ImageData layers read their lists when the net is built
    try:
        save(Net(filled, "TEST", seed=11), weights)  # every layer with blobs: its name and declared shapes
        net = Net(filled, "TEST", seed=0)  # other initial weights, replaced by the file's
        copy_from(net, weights)
        net()
        expected = net.blobs["predict_disp_final_itr2"][0, 0].detach().numpy().copy()  # the writer's bottom
    finally:
        os.chdir(cwd)
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(template), "--weights", str(weights), "--script", "iresnet-rob", *pair,
                 "--out", str(out)]) == 0, capsys.readouterr().err
    np.testing.assert_array_equal(-read_pfm(out / "disp0iResNet_ROB.pfm"), expected)  # the writer negates
    wrong = tmp_path / "wrong.caffemodel"
    write_caffemodel(wrong, [("predict", "Convolution", [np.zeros((1, 6, 5, 5), np.float32), np.zeros(1, np.float32)])])
    assert main(["deploy", "--template", str(template), "--weights", str(wrong), "--script", "iresnet-rob", *pair,
                 "--out", str(out)]) == 1
    assert "cannot copy blob 0 of layer 'predict': shape mismatch" in capsys.readouterr().err


def test_a_template_that_cannot_fit_in_the_free_memory_stops_before_the_work(tmp_path, pair, weights, capsys,
                                                                            monkeypatch):
    from msfnet_caffe.runtime import memory

    monkeypatch.setattr(memory, "_mem_available", lambda: 2 ** 20)  # 1 MiB: less than DispNetC's blobs here
    monkeypatch.setattr(memory, "_cgroup_room", lambda: None)
    monkeypatch.delenv(memory.CHECK_ENV, raising=False)
    out = tmp_path / "out"
    assert main(["deploy", "--template", str(TEMPLATE_PATH), "--weights", weights, *pair, "--out", str(out)]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"msfnet-caffe: error: the deploy net's forward at {WIDTH} x {HEIGHT} needs about "), line
    assert line.endswith("is free (MemAvailable): run it on smaller images, or where more memory is free"), line
    assert not out.exists() or not list(out.glob("*.pfm"))
