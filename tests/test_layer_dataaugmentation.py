"""DataAugmentation (DispNet/FlowNet fork), its deploy path: the crop with the fork's clamp, the mean from the
prototxt, the recomputed running mean and its blobs, the fork's custom copy of the mean blobs from a
.caffemodel (round trip, other sizes, wrong shapes), and the refused training path."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from layer_helpers import LAYER_AT, build, layer_text, make, where

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.files.caffemodel import CaffeLayer, CaffeWeightsError, write_caffemodel
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net
from msfnet_caffe.net_io import copy_from, save
from msfnet_caffe.proto import parse


def aug(body, shape, phase=None):
    text = layer_text("DataAugmentation", body=f"  augmentation_param {{\n{body}  }}\n")
    layer = build(text)
    if phase is not None:
        from dataclasses import replace
        layer.spec = replace(layer.spec, phase=phase)
    return layer, layer.setup([shape])


def reference_pixel(x, out_h, out_w, yy, xx):
    """The fork's SpatialAugmentation for the identity transform at top pixel (yy, xx), in float32, every
    channel; its reads at exact (integer) indices."""
    _, _, h, w = x.shape
    f = np.float32
    xpos = f(xx) + (f(-0.5) * f(out_w) + f(0.5) * f(w))
    ypos = f(yy) + (f(-0.5) * f(out_h) + f(0.5) * f(h))
    xpos = min(max(xpos, f(0)), f(w) - f(1.05))
    ypos = min(max(ypos, f(0)), f(h) - f(1.05))
    tlx, tly = int(np.floor(xpos)), int(np.floor(ypos))
    xd, yd = f(xpos - f(tlx)), f(ypos - f(tly))
    tl, tr = x[:, :, tly, tlx], x[:, :, tly, tlx + 1]
    bl, br = x[:, :, tly + 1, tlx], x[:, :, tly + 1, tlx + 1]
    return ((f(1) - xd) * (f(1) - yd) * tl + xd * yd * br) + (f(1) - xd) * yd * bl + xd * (f(1) - yd) * tr


def reference_crop(x, out_h, out_w):
    """The fork's SpatialAugmentation for the identity transform, element by element in float32."""
    n, c = x.shape[:2]
    top = np.zeros((n, c, out_h, out_w), np.float32)
    for yy in range(out_h):
        for xx in range(out_w):
            top[:, :, yy, xx] = reference_pixel(x, out_h, out_w, yy, xx)
    return top


def test_no_crop_copies_and_has_the_counter_blob():
    layer, tops = aug("", (2, 3, 4, 5))
    assert tops == [(2, 3, 4, 5)] and [tuple(b.shape) for b in layer.blobs] == [(1, 1, 1, 1)]
    x = torch.randn(2, 3, 4, 5)
    (y,) = layer(x)
    assert torch.equal(y, x) and layer.blobs[0].item() == 1
    layer(x)
    assert layer.blobs[0].item() == 2


@pytest.mark.parametrize("crop", [(4, 5), (3, 3), (2, 4), (1, 1)])
def test_crop_as_the_fork_samples(crop):
    x = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(0))
    layer, tops = aug(f"    crop_width: {crop[1]}\n    crop_height: {crop[0]}\n", (2, 3, 4, 5))
    assert tops == [(2, 3, *crop)]
    (y,) = layer(x)
    np.testing.assert_allclose(y.numpy(), reference_crop(x.numpy(), *crop), rtol=0, atol=1e-6)


def test_a_blob_of_more_than_2_24_elements_is_read_at_exact_indices():
    # The fork computes the source index in float32, so beyond 2^24 elements odd indices round to a neighbour
    # (1,048,063 of 18.9 M outputs at 1 x 3 x 1536 x 4096); the layer reads at the exact index, a documented
    # difference.
    shape, crop = (1, 2, 2049, 4096), (2048, 4095)
    assert math.prod(shape) > 2 ** 24
    x = torch.rand(shape, generator=torch.Generator().manual_seed(1))
    (y,) = aug(f"    crop_width: {crop[1]}\n    crop_height: {crop[0]}\n", shape)[0](x)
    for yy, xx in [(2047, 4094), (2047, 4093), (2046, 1), (1000, 3001)]:  # in channel 1: flat indices > 2^24
        expected = reference_pixel(x.numpy(), *crop, yy, xx)
        np.testing.assert_allclose(y[:, :, yy, xx].numpy(), expected, rtol=0, atol=1e-6)


def test_full_size_crop_blends_the_last_column_and_row():
    x = torch.arange(20, dtype=torch.float32).view(1, 1, 4, 5)
    (y,) = aug("    crop_width: 5\n    crop_height: 4\n", (1, 1, 4, 5))[0](x)
    assert torch.equal(y[:, :, :3, :4], x[:, :, :3, :4])
    assert y[0, 0, 0, 4].item() == pytest.approx(0.05 * 3 + 0.95 * 4, abs=1e-5)
    assert y[0, 0, 3, 0].item() == pytest.approx(0.05 * 10 + 0.95 * 15, abs=1e-5)


def test_mean_from_the_prototxt():
    x = torch.rand(2, 3, 4, 5)
    layer, _ = aug("    mean_per_pixel: false\n    mean: 0.1\n    mean: 0.2\n    mean: 0.3\n", (2, 3, 4, 5))
    (y,) = layer(x)
    assert torch.allclose(y, x - torch.tensor([0.1, 0.2, 0.3]).view(1, 3, 1, 1))
    (y,) = aug("    mean: 0.1\n    mean: 0.2\n    mean: 0.3\n", (2, 3, 4, 5))[0](x)  # per pixel: not used
    assert torch.equal(y, x)


@pytest.mark.parametrize("per_pixel", [True, False])
def test_recomputed_running_mean(per_pixel):
    body = f"    recompute_mean: 2\n    mean_per_pixel: {'true' if per_pixel else 'false'}\n"
    layer, _ = aug(body, (2, 3, 4, 5))
    assert [tuple(b.shape) for b in layer.blobs] == [(1, 1, 1, 1), (1, 3, 4, 5), (1, 3, 1, 1)]
    batches = [torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(i)) for i in range(3)]
    means = []
    for i, x in enumerate(batches):
        (y,) = layer(x)
        seen = torch.cat(batches[:min(i + 1, 2)])
        pixel = seen.mean(0, keepdim=True)
        means.append(pixel)
        expected = pixel if per_pixel else pixel.mean(dim=(2, 3), keepdim=True)
        assert torch.allclose(layer.blobs[1], pixel, atol=1e-6)
        assert torch.allclose(layer.blobs[2], pixel.mean(dim=(2, 3), keepdim=True), atol=1e-6)
        assert torch.allclose(y, x - expected, atol=1e-6)
    assert torch.allclose(means[2], means[1]) and layer.blobs[0].item() == 3  # frozen after 2 iterations


def test_random_augmentation_is_refused_where_the_fork_draws_it():
    from msfnet_caffe.proto.caffe import Phase
    body = "    crop_width: 4\n    crop_height: 4\n    rotate {\n      spread: 0.1\n    }\n"
    text = layer_text("DataAugmentation", body=f"  augmentation_param {{\n{body}  }}\n")
    with pytest.raises(LayerError, match=r"random augmentation \(rotate\) is not supported.*in TRAIN") as info:
        aug(body, (1, 3, 4, 4), phase=Phase.TRAIN)
    assert str(info.value).startswith(where(text, "rotate"))
    aug(body, (1, 3, 4, 4), phase=Phase.TEST)  # TEST without augment_during_test: not drawn, accepted
    with pytest.raises(LayerError, match=r"\(rotate\).*augment_during_test"):
        aug("    augment_during_test: true\n" + body, (1, 3, 4, 4), phase=Phase.TEST)


def test_shape_errors():
    with pytest.raises(LayerError, match="larger than the bottom"):
        aug("    crop_width: 6\n    crop_height: 4\n", (1, 3, 4, 5))
    text = layer_text("DataAugmentation", tops=("out", "coeffs"))
    with pytest.raises(LayerError, match="second top") as info:
        make(text, (1, 3, 4, 5))
    assert str(info.value).startswith("net.prototxt:")
    with pytest.raises(LayerError, match="at most 2 bottom"):
        make(layer_text("DataAugmentation", bottoms=("a", "b", "c")), (1,), (1,), (1,))
    assert LAYER_AT


NET = """\
layer { name: "img" type: "Input" top: "img" input_param { shape { dim: 1 dim: 3 dim: 4 dim: 6 } } }
layer {
  name: "img0s_aug"
  type: "DataAugmentation"
  bottom: "img"
  top: "img_nomean"
  augmentation_param { augment_during_test: true recompute_mean: 1000 mean_per_pixel: PER_PIXEL
                       crop_width: 6 crop_height: 4 }
}
"""


def aug_net(per_pixel=False, recompute=1000):
    text = NET.replace("PER_PIXEL", "true" if per_pixel else "false").replace("1000", str(recompute))
    return Net(parse(text, "net.prototxt"), "TEST")


def test_caffemodel_round_trip_of_the_mean_blobs(tmp_path):
    net = aug_net(recompute=2)  # 3 passes: the mean is frozen, as in trained weights
    for _ in range(3):
        net(img=torch.rand(1, 3, 4, 6))
    blobs = [b.detach().clone() for b in net.layer("img0s_aug").blobs]
    assert blobs[0].item() == 3
    save(net, tmp_path / "aug.caffemodel")
    fresh = aug_net(recompute=2)
    summary = copy_from(fresh, tmp_path / "aug.caffemodel")
    assert summary.copied == ["img0s_aug"]
    copied = fresh.layer("img0s_aug").blobs
    assert copied[0].item() == 3 and torch.equal(copied[2], blobs[2])  # counter and per-channel mean
    assert torch.equal(copied[1], torch.zeros_like(copied[1]))  # per-pixel mean: not copied without mean_per_pixel
    x = torch.rand(1, 3, 4, 6)
    (expected,) = net.layer("img0s_aug")(x)
    assert torch.allclose(fresh(img=x)["img_nomean"], expected)
    per_pixel = aug_net(per_pixel=True, recompute=2)
    copy_from(per_pixel, tmp_path / "aug.caffemodel")
    assert torch.equal(per_pixel.layer("img0s_aug").blobs[1], blobs[1])


def test_mean_of_another_size_is_averaged(tmp_path):
    mean = np.random.default_rng(0).random((1, 3, 8, 10), dtype=np.float32)
    path = tmp_path / "w.caffemodel"
    write_caffemodel(path, [CaffeLayer("img0s_aug", "DataAugmentation", blobs=[
        np.full((1, 1, 1, 1), 5e5, np.float32), mean, np.zeros((1, 3, 1, 1), np.float32)])])
    net = aug_net(per_pixel=True)
    copy_from(net, path)
    blobs = net.layer("img0s_aug").blobs
    per_channel = torch.from_numpy(mean.mean(axis=(2, 3))).view(1, 3, 1, 1)
    assert blobs[0].item() == 5e5
    assert torch.allclose(blobs[2], per_channel) and torch.allclose(blobs[1], per_channel.expand(1, 3, 4, 6))


@pytest.mark.parametrize("blobs, pattern", [
    ([(1, 1, 1, 1), (1, 1, 4, 6), (1, 1, 1, 1)], r"blob 1 should be a per-pixel mean of 3 channels.*1 1 4 6"),
    ([(1, 1, 1, 1), (1, 3, 4, 6)], r"blob 2 should be a per-channel mean of 3 values.*absent"),
    ([(1, 1, 1, 1), (1, 3, 4, 6), (1, 2, 1, 1)], r"blob 2 should be a per-channel mean.*1 2 1 1"),
])
def test_mean_blob_of_the_wrong_shape(tmp_path, blobs, pattern):
    path = tmp_path / "bad.caffemodel"
    write_caffemodel(path, [CaffeLayer("img0s_aug", "DataAugmentation",
                                       blobs=[np.zeros(s, np.float32) for s in blobs])])
    net = aug_net()
    with pytest.raises(CaffeWeightsError, match=r"bad.caffemodel: cannot copy the mean blobs of DataAugmentation "
                                                r"layer 'img0s_aug': " + pattern):
        copy_from(net, path)
    assert net.layer("img0s_aug").blobs[0].item() == 0  # nothing copied


def test_without_recompute_mean_nothing_is_copied(tmp_path):
    text = NET.replace("recompute_mean: 1000 ", "").replace("PER_PIXEL", "false")
    net = Net(parse(text, "net.prototxt"), "TEST")
    path = tmp_path / "w.caffemodel"
    write_caffemodel(path, [CaffeLayer("img0s_aug", "DataAugmentation", blobs=[np.full((1, 1, 1, 1), 7, np.float32)])])
    copy_from(net, path)
    assert net.layer("img0s_aug").blobs[0].item() == 0
