"""The Net against real Caffe's golden cases (every blob, input gradient and parameter gradient), and its
build-time errors."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from golden import all_cases

import msfnet_caffe.layers  # noqa: F401  (registers the layer types)
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.layers.registry import registered_types
from msfnet_caffe.net import Net, NetError
from msfnet_caffe.proto import SchemaError

LAYER_CASES = [case for case in all_cases() if case.kind == "layer"]


def load_weights(net: Net, case) -> None:
    weights = case.weights()
    with torch.no_grad():
        for name, blobs in net.params.items():
            assert len(blobs) == len(weights[name]), name
            for blob, value in zip(blobs, weights[name]):
                assert tuple(blob.shape) == value.shape, (name, tuple(blob.shape), value.shape)
                blob.copy_(torch.from_numpy(value))


@pytest.mark.parametrize("case", LAYER_CASES, ids=[c.name for c in LAYER_CASES])
def test_golden_case(case):
    missing = case.layer_types() - set(registered_types()) - {"Split"}
    assert not missing, f"layer types not implemented: {missing}"
    net = Net(case.net, "TEST", keep_history=True)
    split_blobs = set(case.meta["internal_split_blobs"])
    expected_shapes = {name: tuple(shape) for name, shape in case.meta["blob_shapes"].items()
                       if name not in split_blobs}
    assert {name: net.blob_shapes[name] for name in expected_shapes} == expected_shapes
    assert set(net.split_blob_names) == split_blobs
    assert sorted(net.outputs) == sorted(case.meta["outputs"])
    load_weights(net, case)
    z = case.arrays
    feeds = {name: torch.tensor(z[f"input/{name}"], requires_grad=True) for name in net.fed_blobs}
    outputs = net(**feeds)
    forward = case.tolerance("forward")
    for name in case.meta["blob_shapes"]:
        value = net.blob_history[name][0] if name in split_blobs else net.blobs[name]
        torch.testing.assert_close(value.detach(), torch.from_numpy(z[f"blob/{name}"]), **forward,
                                   msg=lambda m, name=name: f"{case.name}: blob '{name}': {m}")
    # Caffe's diff of a blob is the gradient of its first value: for an in-place chain (conv -> in-place
    # ReLU) the backward of the in-place layer overwrites the diff with its bottom's gradient.
    first_values = {name: net.blob_history[name][0] for name in case.meta["blob_shapes"]}
    for value in first_values.values():
        if value.requires_grad and not value.is_leaf:
            value.retain_grad()
    objective = sum((outputs[name] * torch.from_numpy(z[f"top_diff/{name}"])).sum() for name in outputs)
    objective.backward()
    for name, value in first_values.items():
        expected = torch.from_numpy(z[f"diff/{name}"])
        got = torch.zeros_like(expected) if value.grad is None else value.grad
        torch.testing.assert_close(got, expected, **case.tolerance("backward"),
                                   msg=lambda m, name=name: f"{case.name}: diff of blob '{name}': {m}")
    for layer, blobs in net.params.items():
        for i, blob in enumerate(blobs):
            expected = torch.from_numpy(z[f"param_diff/{layer}/{i}"])
            got = torch.zeros_like(expected) if blob.grad is None else blob.grad
            torch.testing.assert_close(got, expected, **case.tolerance("param_diff"),
                                       msg=lambda m, layer=layer, i=i: f"{case.name}: param_diff {layer}/{i}: {m}")


NET = """
name: "tiny"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "drop" type: "Dropout" bottom: "conv" top: "drop" include { phase: TRAIN } }
"""


def test_build_shapes_outputs_phase_and_in_place():
    test_net = Net(NET, "TEST")
    assert test_net.layer_names == ["data", "conv", "relu"]
    assert test_net.outputs == ["conv"]
    assert test_net.blob_shapes["conv"] == (2, 4, 8, 8)
    train_net = Net(NET, "TRAIN")
    assert train_net.layer_names[-1] == "drop" and train_net.outputs == ["drop"]
    out = test_net(data=torch.randn(2, 3, 8, 8))
    assert set(out) == {"conv"} and (out["conv"] >= 0).all()
    assert [tuple(p.shape) for p in test_net.params["conv"]] == [(4, 3, 3, 3), (4,)]
    assert [(p.layer, p.index, p.lr_mult) for p in test_net.learnable_params()] == [("conv", 0, 1.0), ("conv", 1, 1.0)]


def test_propagate_down_stops_the_gradient():
    text = NET.replace('name: "relu" type: "ReLU" bottom: "conv" top: "conv"',
                       'name: "relu" type: "ReLU" bottom: "conv" top: "conv" propagate_down: false')
    net = Net(text, "TEST")
    data = torch.randn(2, 3, 8, 8, requires_grad=True)
    assert not net(data=data)["conv"].requires_grad  # nothing upstream of the ReLU gets a gradient
    assert Net(NET, "TEST")(data=data)["conv"].requires_grad
    with pytest.raises(LayerError, match=r"propagate_down must be given once per bottom \(1\), got 2"):
        Net(text.replace("propagate_down: false", "propagate_down: false propagate_down: true"))


def test_logs_caffe_shape_lines(caplog):
    with caplog.at_level("INFO", logger="msfnet_caffe.net"):
        Net(NET, "TEST")
    assert "Top shape: 2 4 8 8 (512)" in caplog.text


def test_weight_sharing_and_multipliers():
    text = NET.replace('top: "conv"\n        convolution_param',
                       'top: "conv"\n        param { name: "w" lr_mult: 2 } param { decay_mult: 0 }\n'
                       '        convolution_param')
    text += """layer { name: "conv2" type: "Convolution" bottom: "data" top: "conv2" param { name: "w" }
                convolution_param { num_output: 4 kernel_size: 3 pad: 1 } }"""
    net = Net(text, "TEST")
    assert net.params["conv"][0] is net.params["conv2"][0]
    assert net.params["conv"][1] is not net.params["conv2"][1]
    infos = [(p.layer, p.index, p.lr_mult, p.decay_mult) for p in net.learnable_params()]
    assert infos == [("conv", 0, 2.0, 1.0), ("conv", 1, 1.0, 0.0), ("conv2", 1, 1.0, 1.0)]


@pytest.mark.parametrize("change, error, pattern", [
    (('bottom: "conv" top: "drop"', 'bottom: "nope" top: "drop"'), LayerError,
     r"<string>:7:38: layer 'drop' \(Dropout\): unknown bottom blob 'nope' \(blobs so far: data, conv\)"),
    (('type: "ReLU"', 'type: "Relu"'), LayerError, r"unknown layer type 'Relu' \(known types: .*ReLU"),
    (('kernel_size: 3', 'kernal_size: 3'), SchemaError, r"ConvolutionParameter has no field 'kernal_size'"),
    (('bottom: "conv" top: "drop"', 'bottom: "conv" top: "data"'), LayerError,
     r"top blob 'data' is produced by more than one layer"),
    (('include { phase: TRAIN }', 'include { phase: TRAIN } exclude { phase: TEST }'), LayerError,
     r"specify either include rules or exclude rules, not both"),
    (('name: "relu" type: "ReLU"', 'name: "relu" type: "ReLU" loss_weight: 1 loss_weight: 2'), LayerError,
     r"loss_weight must be given once per top \(1\), got 2"),
    (('name: "relu" type: "ReLU"', 'name: "conv" type: "ReLU"'), LayerError, r"a layer named 'conv' already exists"),
    (('name: "relu" type: "ReLU"', 'name: "relu" type: "ReLU" convolution_param { num_output: 1 }'), LayerError,
     r"sets convolution_param, which ReLU does not read \(read by .*Convolution"),
])
def test_build_errors_name_location_layer_and_blob(change, error, pattern):
    with pytest.raises(error, match=pattern):
        Net(NET.replace(*change), "TRAIN")


def test_net_level_inputs_and_feeding_errors():
    text = 'name: "n" input: "a" input_dim: 1 input_dim: 2 input_dim: 3 input_dim: 4 ' \
           'layer { name: "r" type: "ReLU" bottom: "a" top: "b" }'
    net = Net(text)
    assert net.fed_blobs == {"a": (1, 2, 3, 4)}
    assert net(a=-torch.ones(1, 2, 3, 4))["b"].abs().sum() == 0
    with pytest.raises(ValueError, match=re.escape("feed exactly the blobs ['a']; missing ['a']")):
        net()
    with pytest.raises(ValueError, match=re.escape("blob 'a' is declared [1, 2, 3, 4], fed [1, 2, 3]")):
        net(a=torch.ones(1, 2, 3))
    with pytest.raises(NetError, match="1 inputs need 4 input_dim values, got 3"):
        Net('input: "a" input_dim: 1 input_dim: 2 input_dim: 3')


def test_a_path_that_names_no_file_is_a_missing_net_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative paths resolve here, whatever directory pytest was started from
    text = 'input: "a" input_dim: 1 input_dim: 2 input_dim: 3 input_dim: 4'
    Path("prototxt").mkdir()
    Path("prototxt/net.prototxt").write_text(text)
    # The mistyped path of issue 11: once a syntax error at its '/', now the error of a missing file.
    for model in ("prototxt/msfnet_deploy.prototx", Path("prototxt/msfnet_deploy.prototx")):
        with pytest.raises(FileNotFoundError, match=r"^prototxt/msfnet_deploy\.prototx: no such net file$"):
            Net(model)
    for model in ("prototxt/net.prototxt", Path("prototxt/net.prototxt"), text):
        assert Net(model).fed_blobs == {"a": (1, 2, 3, 4)}
    Path("prototxt/net.prototxt").write_text(text.rsplit(" input_dim", 1)[0])
    with pytest.raises(NetError, match=r"^prototxt/net\.prototxt:1:12: 1 inputs need 4 input_dim values, got 3"):
        Net("prototxt/net.prototxt")  # a file's errors name the file


def test_history_is_kept_only_when_asked_and_changes_no_gradient():
    (case,) = [c for c in LAYER_CASES if c.name == "dispnet_mini"]  # in-place ReLUs and a split blob
    grads = []
    for keep in (False, True):
        net = Net(case.net, "TEST", keep_history=keep)
        load_weights(net, case)
        feeds = {name: torch.tensor(case.arrays[f"input/{name}"], requires_grad=True) for name in net.fed_blobs}
        outputs = net(**feeds)
        sum(v.sum() for v in outputs.values()).backward()
        assert bool(net.blob_history) == keep and set(net.outputs) <= set(net.blobs)
        grads.append([feeds[name].grad for name in sorted(feeds)] + [p.grad for p in net.parameters()])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("case", LAYER_CASES, ids=[c.name for c in LAYER_CASES])
def test_golden_case_with_in_place_layers(case):
    # The default Net (no history): in-place layers write over their bottoms where the Net allows it; every
    # final blob, the feeds' gradients and the parameter gradients still match real Caffe's.
    net = Net(case.net, "TEST")
    load_weights(net, case)
    z = case.arrays
    feeds = {name: torch.tensor(z[f"input/{name}"], requires_grad=True) for name in net.fed_blobs}
    outputs = net(**feeds)
    split_blobs = set(case.meta["internal_split_blobs"])
    for name in case.meta["blob_shapes"]:
        if name not in split_blobs:
            torch.testing.assert_close(net.blobs[name].detach(), torch.from_numpy(z[f"blob/{name}"]),
                                       **case.tolerance("forward"), msg=lambda m, name=name: f"blob '{name}': {m}")
    objective = sum((outputs[name] * torch.from_numpy(z[f"top_diff/{name}"])).sum() for name in outputs)
    objective.backward()
    for name, value in feeds.items():
        got = torch.zeros_like(value) if value.grad is None else value.grad
        torch.testing.assert_close(got, torch.from_numpy(z[f"diff/{name}"]), **case.tolerance("backward"))
    for layer, blobs in net.params.items():
        for i, blob in enumerate(blobs):
            expected = torch.from_numpy(z[f"param_diff/{layer}/{i}"])
            got = torch.zeros_like(expected) if blob.grad is None else blob.grad
            torch.testing.assert_close(got, expected, **case.tolerance("param_diff"))


IN_PLACE_NET = """
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 dim: 6 dim: 6 } } }
layer { name: "scale" type: "Power" bottom: "data" top: "data" power_param { scale: 0.5 } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "relu2" type: "ReLU" bottom: "conv" top: "conv" relu_param { negative_slope: 0.5 } }
layer { name: "conv2" type: "Convolution" bottom: "conv" top: "conv2"
        convolution_param { num_output: 4 kernel_size: 1 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "cat" type: "Concat" bottom: "conv2" bottom: "conv" top: "cat" }
layer { name: "relu3" type: "ReLU" bottom: "conv2" top: "conv2" }
layer { name: "leaky" type: "ReLU" bottom: "cat" top: "cat" relu_param { negative_slope: -0.5 } }
"""


def _run(net: Net, data: torch.Tensor, grad: bool):
    """The outputs (detached copies), and with ``grad`` the gradients of data and of every parameter."""
    data = data.clone().requires_grad_(grad)
    context = torch.enable_grad() if grad else torch.no_grad()
    with context:
        outputs = net(data=data)
        values = {name: value.detach().clone() for name, value in outputs.items()}
        if not grad:
            return values, []
        net.zero_grad(set_to_none=True)
        sum((value * (1 + torch.arange(value.numel()).reshape(value.shape) % 3)).sum()
            for value in outputs.values()).backward()
        return values, [data.grad] + [p.grad for p in net.parameters()]


def test_in_place_plan_follows_caffe_tops_and_autograd_safety():
    net = Net(IN_PLACE_NET, "TEST", seed=3)
    modes = {net.layer_names[i]: m for i, m in net._in_place_modes.items()}  # the Net's plan, read directly
    # Not planned: scale (its bottom is fed: the caller's tensor), relu3 (its value was read by cat before).
    # relu over the convolution's own top: always; relu2 over relu's top: without autograd only (an in-place
    # ReLU's backward reads its top); leaky over cat's top: without autograd only (slope < 0).
    assert modes == {"relu": (True, True), "relu2": (True, False), "leaky": (True, False)}


@pytest.mark.parametrize("grad", [False, True])
def test_in_place_layers_change_no_value_or_gradient(grad):
    data = torch.randn(2, 3, 6, 6, generator=torch.Generator().manual_seed(0))
    results = []
    for in_place in (True, False):
        net = Net(IN_PLACE_NET, "TEST", seed=3, in_place=in_place)
        results.append(_run(net, data, grad))
    (values, grads), (reference_values, reference_grads) = results
    assert values.keys() == reference_values.keys()
    for name in values:
        torch.testing.assert_close(values[name], reference_values[name], rtol=0, atol=0)
    for a, b in zip(grads, reference_grads):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_in_place_writes_over_the_producers_tensor_but_never_a_feed():
    net = Net(IN_PLACE_NET, "TEST", seed=3, keep_blobs=True)
    data = torch.randn(2, 3, 6, 6)
    original = data.clone()
    seen = {}
    conv = net.layer("conv")

    def remember(key):
        def hook(module, bottoms, tops):  # returns None: a hook's return value would replace the layer's tops
            seen.setdefault(key, tops[0])
        return hook

    handle = conv.register_forward_hook(remember("conv"))
    with torch.no_grad():
        net(data=data)
    handle.remove()
    torch.testing.assert_close(data, original, rtol=0, atol=0)  # Power (in place on a feed) made a new tensor
    assert net.blobs["conv"].data_ptr() == seen["conv"].data_ptr()  # the ReLUs wrote over the convolution's top
    assert not any(layer.overwrite_bottom for layer in net.layers)  # set only around the Net's own calls
    for option in ({"in_place": False}, {"keep_history": True}):
        seen.clear()
        other = Net(IN_PLACE_NET, "TEST", seed=3, keep_blobs=True, **option)
        handle = other.layer("conv").register_forward_hook(remember("c"))
        with torch.no_grad():
            other(data=data)
        handle.remove()
        assert other.blobs["conv"].data_ptr() != seen["c"].data_ptr()
