"""CRL's test script (msfnet_caffe.crl): MATLAB's nearest imresize against OpenCV's bit-exact nearest (which
matches MATLAB's), MATLAB's round, and the whole script — two bands, -predict_flow2_s2, the blend, the resize back
and the width scale — against a line-by-line transcription of test_kitti.m, on a CRL-shaped deploy net written
here (CRL's four feeds and output, a Remap of the right image by coord_canon) at a fifth of CRL's size, with a
.caffemodel of its layer names and shapes; `test` and `infer` take such a file as they take any deploy net."""
from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from msfnet_caffe.files.caffemodel import write_caffemodel
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.crl import CRLScript, imresize_nearest, is_crl_deploy, matlab_round, nearest_indices
from msfnet_caffe.data.formats import write_image
from msfnet_caffe.inference import DisparityPredictor, predictor_for
from msfnet_caffe.proto import parse

REPO = Path(__file__).resolve().parent.parent
HEIGHT, WIDTH = 64, 358  # a fifth of deploy_kitti.prototxt's 320 x 1792

# CRL's feeds and output around a few layers: the output reads all four feeds, the right image through Remap.
CRL_SHAPED = f"""name: "crl_shaped"
layer {{ name: "Image1" type: "Input" top: "img0" input_param {{ shape: {{ dim: 1 dim: 3 dim: {HEIGHT} dim: {WIDTH} }} }} }}
layer {{ name: "Image2" type: "Input" top: "img1" input_param {{ shape: {{ dim: 1 dim: 3 dim: {HEIGHT} dim: {WIDTH} }} }} }}
layer {{ name: "zero" type: "Input" top: "zero" input_param {{ shape: {{ dim: 1 dim: 1 dim: {HEIGHT} dim: {WIDTH} }} }} }}
layer {{ name: "coord_canon" type: "Input" top: "coord_canon"
        input_param {{ shape: {{ dim: 1 dim: 2 dim: {HEIGHT} dim: {WIDTH} }} }} }}
layer {{ name: "warp" type: "Remap" bottom: "img1" bottom: "coord_canon" top: "img1_warped" }}
layer {{ name: "conv" type: "Convolution" bottom: "img0" top: "features"
        convolution_param {{ num_output: 1 kernel_size: 3 pad: 1 weight_filler {{ type: "gaussian" std: 0.01 }} }} }}
layer {{ name: "split" type: "Slice" bottom: "img1_warped" top: "right_b" top: "right_gr"
        slice_param {{ axis: 1 slice_point: 1 }} }}
layer {{ name: "unused" type: "Silence" bottom: "right_gr" }}
layer {{ name: "predict_flow2_s2" type: "Eltwise" bottom: "features" bottom: "right_b" bottom: "zero"
        top: "predict_flow2_s2" eltwise_param {{ operation: SUM coeff: -1 coeff: -0.02 coeff: 1 }} }}
"""


def mround(x):
    return matlab_round(x)


def contributions(out_length, in_length):
    """MATLAB imresize's contributions() for the box kernel ('nearest', width 1, no antialiasing) as the matrix
    that maps an axis of ``in_length`` to ``out_length``: u, the P taps from floor(u - 1/2), the kernel on
    u - tap, weights normalised, indices folded into the axis by its symmetric border."""
    scale = out_length / in_length
    matrix = np.zeros((out_length, in_length))
    mirror = list(range(1, in_length + 1)) + list(range(in_length, 0, -1))
    for x in range(1, out_length + 1):
        u = x / scale + 0.5 * (1 - 1 / scale)
        left = math.floor(u - 0.5)
        taps = [left + p for p in range(3)]
        weights = [1.0 if -0.5 <= u - tap < 0.5 else 0.0 for tap in taps]
        total = sum(weights)
        for tap, weight in zip(taps, weights):
            if weight:
                matrix[x - 1, mirror[(tap - 1) % len(mirror)] - 1] += weight / total
    return matrix


def transcription(band, img_l, img_r, height_test, width_test):
    """test_kitti.m, line by line (1-based ranges written as MATLAB's, converted at each index), with imresize
    as MATLAB computes it (:func:`contributions`, rows then columns); ``band(left, right)`` is the net's
    predict_flow2_s2."""
    def imresize(a, size):
        if a.ndim == 3:
            return np.stack([imresize(a[..., c], size) for c in range(a.shape[2])], -1).astype(a.dtype)
        return contributions(size[0], a.shape[0]) @ a @ contributions(size[1], a.shape[1]).T

    def rows(first, last):  # MATLAB's first : last, 1-based and inclusive
        return slice(first - 1, last)

    trans_n = 6
    alpha = np.repeat(np.linspace(1, 0, trans_n * 2)[:, None], width_test, 1)
    dealpha = 1 - alpha
    height_inter, width_inter = img_l.shape[:2]
    height_shrink = mround(height_test * width_inter / width_test)
    height_asmb = mround(width_test * height_inter / width_inter)
    disp_est_asmb = np.zeros((height_asmb, width_test))
    height_ovlp = mround(height_test - height_asmb / 2)
    end = height_inter
    img_l_up, img_l_down = img_l[rows(1, height_shrink)], img_l[rows(end - height_shrink + 1, end)]
    img_r_up, img_r_down = img_r[rows(1, height_shrink)], img_r[rows(end - height_shrink + 1, end)]
    disp_est_up = -band(imresize(img_l_up, (height_test, width_test)), imresize(img_r_up, (height_test, width_test)))
    disp_est_down = -band(imresize(img_l_down, (height_test, width_test)),
                          imresize(img_r_down, (height_test, width_test)))
    end = height_test
    disp_est_asmb[rows(1, height_test - height_ovlp - trans_n)] = \
        disp_est_up[rows(1, height_test - height_ovlp - trans_n)]
    disp_est_asmb[rows(height_test - height_ovlp + 1 + trans_n, height_asmb)] = disp_est_down[
        rows(end - (height_asmb - height_test + height_ovlp) + 1 + trans_n, end)]
    disp_est_asmb[rows(height_test - height_ovlp - trans_n + 1, height_test - height_ovlp + trans_n)] = \
        disp_est_up[rows(height_test - height_ovlp - trans_n + 1, height_test - height_ovlp + trans_n)] \
        * alpha.astype(np.float32) + disp_est_down[
            rows(end - (height_asmb - height_test + height_ovlp) - trans_n + 1,
                 end - (height_asmb - height_test + height_ovlp) + trans_n)] * dealpha.astype(np.float32)
    return imresize(disp_est_asmb, (height_inter, width_inter)) * width_inter / width_test


@pytest.fixture
def crl_files(tmp_path):
    model = tmp_path / "deploy_crl_shaped.prototxt"
    model.write_text(CRL_SHAPED)
    weights = tmp_path / "crl_shaped.caffemodel"
    generator = np.random.default_rng(0)
    # A .caffemodel of the deploy file's layer names and blob shapes (conv: weight 1 x 3 x 3 x 3, bias 1).
    write_caffemodel(weights, [("conv", "Convolution", [generator.normal(0, 0.01, (1, 3, 3, 3)).astype(np.float32),
                                                         np.array([0.25], np.float32)])], name="crl_shaped")
    return model, weights


def kitti_like_pair(seed=0):
    g = np.random.default_rng(seed)  # a fifth of KITTI's 375 x 1242
    return (g.uniform(0, 255, (75, 248, 3)).round().astype(np.float32),
            g.uniform(0, 255, (75, 248, 3)).round().astype(np.float32))


@pytest.mark.parametrize("in_length, out_length", [(5, 3), (2, 4), (222, 320), (375, 541), (541, 375),
                                                   (1242, 1792), (1792, 1242), (7, 7), (1, 5)])
def test_nearest_resize_is_matlab_s(in_length, out_length):
    # OpenCV's INTER_NEAREST_EXACT is MATLAB's nearest except at exact ties, where u - 1/2 = (x - 1/2) in / out
    # is an integer: there MATLAB's doubles decide (its box kernel on u = x / s + (1 - 1 / s) / 2).
    line = np.arange(in_length, dtype=np.float32)[None, :]
    expected = cv2.resize(line, (out_length, 1), interpolation=cv2.INTER_NEAREST_EXACT)[0].astype(np.int64)
    scale = out_length / in_length
    for x in range(1, out_length + 1):
        if (Fraction(2 * x - 1, 2) * Fraction(in_length, out_length)).denominator == 1:
            u = x / scale + 0.5 * (1 - 1 / scale)
            expected[x - 1] = min(max(next(j for j in range(in_length + 2) if -0.5 <= u - j < 0.5), 1),
                                  in_length) - 1
    np.testing.assert_array_equal(nearest_indices(in_length, out_length), expected)
    assert nearest_indices(5, 3).tolist() == [0, 2, 4] and nearest_indices(2, 4).tolist() == [0, 0, 1, 1]
    image = np.arange(6 * 8 * 3, dtype=np.float32).reshape(6, 8, 3)
    np.testing.assert_array_equal(imresize_nearest(image, 4, 11),
                                  cv2.resize(image, (11, 4), interpolation=cv2.INTER_NEAREST_EXACT))


def test_matlab_round_takes_halves_away_from_zero():
    assert [matlab_round(v) for v in (49.5, 50.4, -2.5, 221.786, 0.5)] == [50, 50, -3, 222, 1]


def test_the_script_matches_a_transcription_of_test_kitti_m(crl_files):
    model, weights = crl_files
    script = CRLScript(model, weights)
    script.net.keep_blobs = True  # the feeds' blobs are inspected below
    left, right = kitti_like_pair()
    disparity = script.predict(left, right)
    assert disparity.shape == (75, 248) and disparity.dtype == np.float32

    def band(l, r):
        return -script.disparity_of_band(l, r)

    expected = transcription(band, left, right, HEIGHT, WIDTH)
    np.testing.assert_allclose(disparity, expected.astype(np.float32), rtol=1e-6, atol=1e-6)
    # The feeds: coord_canon the pixel grid (Remap of img1 by it is img1), zero zeros; the weights loaded.
    net = script.net
    assert torch.equal(net.blobs["img1_warped"], net.blobs["img1"])
    assert not net.blobs["zero"].any()
    assert net.layers[net.layer_names.index("conv")].blobs[1].item() == 0.25


def test_crl_files_are_recognised_and_others_are_not(crl_files):
    model, weights = crl_files
    assert is_crl_deploy(parse(CRL_SHAPED))
    assert isinstance(predictor_for(model, weights), CRLScript)
    assert isinstance(predictor_for(REPO / "prototxt" / "msfnet_deploy.prototxt", None, allow_random_weights=True),
                      DisparityPredictor)


def test_a_frame_far_from_kitti_s_aspect_is_one_error(crl_files):
    model, weights = crl_files
    script = CRLScript(model, weights)
    square = np.zeros((200, 200, 3), np.float32)
    with pytest.raises(Exception, match="two overlapping bands"):
        script.predict(square, square)


def test_test_and_infer_run_crl_s_script(crl_files, tmp_path, capsys):
    model, weights = crl_files
    left, right = kitti_like_pair(1)
    write_image(tmp_path / "left.png", left.astype(np.uint8))
    write_image(tmp_path / "right.png", right.astype(np.uint8))
    out = tmp_path / "out"
    assert main(["infer", "--model", str(model), "--weights", str(weights), str(tmp_path / "left.png"),
                 str(tmp_path / "right.png"), "--out", str(out)]) == 0, capsys.readouterr().err
    from msfnet_caffe.data.formats import read_pfm

    expected = CRLScript(model, weights).predict(left, right)
    np.testing.assert_array_equal(read_pfm(out / "left.pfm"), expected)
