"""Net.reshape (Caffe's Net::Reshape: one net for inputs of any size) and the release of blobs in a forward
without gradients."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net, NetError

PROTOTXT = Path(__file__).resolve().parent.parent / "prototxt"


def deploy_text(name: str, height: int, width: int) -> str:
    """A deploy file of prototxt/ with its Input layers declaring height x width."""
    text = (PROTOTXT / name).read_text()
    assert text.count("dim: 384\n      dim: 768") == 2, name
    return text.replace("dim: 384\n      dim: 768", f"dim: {height}\n      dim: {width}")


def images(height: int, width: int, seed: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {name: torch.rand(1, 3, height, width, generator=generator) * 255
            for name in ("image_left", "image_right")}


@pytest.mark.parametrize("deploy", ["msfnet_deploy.prototxt", "dispnetc_deploy.prototxt"])
def test_a_reshaped_net_computes_what_a_net_built_for_the_size_computes(deploy):
    net = Net(deploy_text(deploy, 64, 128), "TEST", seed=0)
    for height, width in ((128, 192), (64, 64), (64, 128)):
        shape = (1, 3, height, width)
        net.reshape(image_left=shape, image_right=shape)
        fresh = Net(deploy_text(deploy, height, width), "TEST", seed=0)  # the same seed: the same weights
        assert net.blob_shapes == fresh.blob_shapes and net.fed_blobs == fresh.fed_blobs
        feeds = images(height, width, seed=height + width)
        with torch.no_grad():
            reshaped, built = net(**feeds), fresh(**feeds)
        assert reshaped.keys() == built.keys()
        for name in built:
            torch.testing.assert_close(reshaped[name], built[name], rtol=0, atol=0)


NET = """
name: "small"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 3 dim: 8 dim: 8 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "pool" type: "Pooling" bottom: "conv" top: "pool" pooling_param { pool: MAX kernel_size: 2 stride: 2 } }
layer { name: "up" type: "Deconvolution" bottom: "pool" top: "up"
        convolution_param { num_output: 2 kernel_size: 4 stride: 2 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "crop" type: "Crop" bottom: "up" bottom: "data" top: "cropped" crop_param { axis: 2 } }
"""


def test_reshape_runs_every_shape_rule_and_keeps_the_parameters():
    net = Net(NET, "TEST", seed=1)
    weights = [blob.detach().clone() for layer in net.layers for blob in layer.blobs]
    net.reshape(data=(2, 3, 12, 16))
    assert net.fed_blobs == {"data": (2, 3, 12, 16)}
    assert net.blob_shapes["pool"] == (2, 4, 6, 8) and net.blob_shapes["cropped"] == (2, 2, 12, 16)
    assert all(torch.equal(a, b) for a, b in zip(weights, (blob for layer in net.layers for blob in layer.blobs)))
    outputs = net(data=torch.randn(2, 3, 12, 16))
    assert outputs["cropped"].shape == (2, 2, 12, 16)


def test_a_shape_a_layer_refuses_names_the_layer_and_leaves_the_net_as_it_was():
    net = Net(NET, "TEST", seed=1)
    before = dict(net.blob_shapes)
    with pytest.raises(LayerError, match=r"layer 'conv' \(Convolution\).*5 channels, set up for 3"):
        net.reshape(data=(1, 5, 8, 8))
    with pytest.raises(LayerError, match=r"layer 'conv' \(Convolution\).*num_axes may not change"):
        net.reshape(data=(3, 8, 8))
    assert net.blob_shapes == before and net.fed_blobs == {"data": (1, 3, 8, 8)}
    net(data=torch.randn(1, 3, 8, 8))  # still runs at its size


def test_reshape_names_only_fed_blobs_and_forward_says_how_to_change_a_size():
    net = Net(NET, "TEST", seed=1)
    with pytest.raises(NetError, match=r"reshape takes the fed blobs \['data'\], not \['conv'\]"):
        net.reshape(conv=(1, 4, 8, 8))
    with pytest.raises(NetError, match=r"negative shape"):
        net.reshape(data=(1, 3, -8, 8))
    with pytest.raises(NetError, match=r"declared \[1, 3, 8, 8\], fed \[1, 3, 16, 16\] \(net.reshape\(data=...\)"):
        net(data=torch.randn(1, 3, 16, 16))


def test_crop_and_data_augmentation_check_a_new_size_as_a_new_net_would():
    crop = Net("""
        layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 2 dim: 8 dim: 8 } } }
        layer { name: "reference" type: "Input" top: "reference" input_param { shape { dim: 1 dim: 2 dim: 6 dim: 6 } } }
        layer { name: "crop" type: "Crop" bottom: "data" bottom: "reference" top: "cropped"
                crop_param { axis: 2 offset: 1 } }
        """, "TEST")
    crop.reshape(reference=(1, 2, 7, 7))
    with pytest.raises(LayerError, match=r"layer 'crop' \(Crop\).*out-of-bounds with size 8 and offset 1"):
        crop.reshape(reference=(1, 2, 8, 7))
    with pytest.raises(LayerError, match=r"layer 'crop' \(Crop\).*number of axes may not change"):
        crop.reshape(data=(1, 2, 8, 8, 8), reference=(1, 2, 6, 6, 6))
    augment = Net("""
        layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 3 dim: 10 dim: 12 } } }
        layer { name: "aug" type: "DataAugmentation" bottom: "data" top: "aug"
                augmentation_param { crop_width: 8 crop_height: 6 } }
        """, "TEST")
    augment.reshape(data=(1, 3, 6, 8))
    assert augment.blob_shapes["aug"] == (1, 3, 6, 8)
    with pytest.raises(LayerError, match=r"layer 'aug' \(DataAugmentation\).*crop 6 x 8 .* larger than the bottom "
                                         r"1 3 5 8"):
        augment.reshape(data=(1, 3, 5, 8))


def test_a_forward_without_gradients_lets_go_of_blobs_after_their_last_reader():
    data = torch.randn(1, 3, 8, 8)
    kept = Net(NET, "TEST", seed=1, keep_blobs=True)
    released = Net(NET, "TEST", seed=1)
    with torch.no_grad():
        expected, outputs = kept(data=data), released(data=data)
    torch.testing.assert_close(outputs["cropped"], expected["cropped"], rtol=0, atol=0)
    assert set(kept.blobs) == {"data", "conv", "pool", "up", "cropped"}  # Caffe keeps every blob
    assert set(released.blobs) == {"data", "cropped"}  # the fed blob and the output
    with pytest.raises(KeyError, match=r"blob 'pool' was let go of after its last reader.*keep_blobs=True"):
        released.blobs["pool"]
    with pytest.raises(KeyError, match=r"^'nothing'$"):
        released.blobs["nothing"]
    released(data=data.requires_grad_())  # with autograd every blob stays, as the backward needs them
    assert set(released.blobs) == set(kept.blobs)


def test_a_weighted_top_that_a_later_layer_reads_is_kept_for_the_loss():
    net = Net("""
        layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 } } }
        layer { name: "label" type: "Input" top: "label" input_param { shape { dim: 2 dim: 3 } } }
        layer { name: "scaled" type: "Power" bottom: "data" top: "scaled" power_param { scale: 2 } }
        layer { name: "loss" type: "EuclideanLoss" bottom: "scaled" bottom: "label" top: "loss" }
        layer { name: "silence" type: "Silence" bottom: "loss" }
        """, "TEST")
    with torch.no_grad():
        net(data=torch.ones(2, 3), label=torch.zeros(2, 3))
    assert "scaled" not in net.blobs and float(net.loss()) == pytest.approx(6.0)  # Σ 2² / (2 · 2)
