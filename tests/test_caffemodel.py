"""Tests of the .caffemodel / .solverstate reader and writer against files
written by real BVLC Caffe (tests/data/caffe-reference) and hand-built
protobuf bytes."""
from __future__ import annotations

import json
import os
import re
import stat
import struct
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import msfnet_caffe.files.atomic
from msfnet_caffe.files import caffemodel as cm
from msfnet_caffe.files.caffemodel import (
    CaffeLayer,
    CaffeModelFormatError,
    CaffeWeightsError,
    SolverState,
    decode_caffemodel,
    decode_solverstate,
    encode_caffemodel,
    encode_solverstate,
    read_caffemodel,
    read_solverstate,
    read_solverstate_iter,
    tensor_to_blob,
    write_caffemodel,
    write_solverstate,
)
from msfnet_caffe.net_io import copy_from
from msfnet_caffe.proto.caffe import Phase
from msfnet_caffe.files.protobuf_wire import Reader

REF = Path(__file__).parent / "data" / "caffe-reference"
CASES = REF / "cases"


# --------------------------------------------------------------------------
# Hand encoders, independent of the module under test
# --------------------------------------------------------------------------

def varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def tag(number: int, wire_type: int) -> bytes:
    return varint(number << 3 | wire_type)


def ld(number: int, payload: bytes) -> bytes:
    """A length-delimited field."""
    return tag(number, 2) + varint(len(payload)) + payload


def vi(number: int, value: int) -> bytes:
    """A varint field."""
    return tag(number, 0) + varint(value)


def f32s(values) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def f64s(values) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def net_with_params(**shapes) -> SimpleNamespace:
    """What :func:`copy_from` reads of a net (layer names, each layer's parameters) for layers this package's
    Net does not build (InnerProduct)."""
    layers = [SimpleNamespace(blobs=[torch.nn.Parameter(torch.zeros(shape)) for shape in blob_shapes])
              for blob_shapes in shapes.values()]
    return SimpleNamespace(layer_names=list(shapes), layers=layers)


def wire_reader(data: bytes, source: str) -> Reader:
    return Reader(data, source, CaffeModelFormatError)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --------------------------------------------------------------------------
# The real files
# --------------------------------------------------------------------------

def _model_files():
    out = []
    for case in sorted(CASES.iterdir()):
        for p in sorted(case.glob("*.caffemodel")):
            if p.name in ("weights.caffemodel", "init.caffemodel") or re.fullmatch(
                    r"snap_iter_\d+\.caffemodel", p.name):
                out.append(p)
    return out


MODEL_FILES = _model_files()
SOLVERSTATES = sorted(CASES.glob("*/*.solverstate"))


def _ids(paths):
    return [f"{p.parent.name}/{p.name}" for p in paths]


def test_reference_data_present():
    index = json.loads((REF / "index.json").read_text())
    assert {c["name"] for c in index["cases"]} == {p.name for p in CASES.iterdir()}
    assert len(MODEL_FILES) == 24
    assert len(SOLVERSTATES) == 1


def _expected_params(path: Path) -> dict[str, list[np.ndarray]]:
    """What arrays.npz documents for the blobs of this model file.

    weights.caffemodel (layer cases): ``param/<layer>/<i>``.
    init.caffemodel (solver cases): ``init_param/<layer>/<i>``.
    snap_iter_S.caffemodel: the parameters after S updates, i.e.
    ``iter_param/<S-1>/<layer>/<i>`` (iter_param/k is after update k).
    """
    z = np.load(path.parent / "arrays.npz")
    meta = json.loads((path.parent / "meta.json").read_text())
    if path.name == "weights.caffemodel":
        assert meta["kind"] == "layer" and meta["weights_file"] == path.name
        prefix = "param/"
    elif path.name == "init.caffemodel":
        assert meta["kind"] == "solver" and meta["init_weights_file"] == path.name
        prefix = "init_param/"
    else:
        snap = meta["snapshot"]
        s = int(re.fullmatch(r"snap_iter_(\d+)\.caffemodel", path.name).group(1))
        assert snap["caffemodel"] == path.name and snap["after_iterations"] == s
        prefix = f"iter_param/{s - 1}/"
    out: dict[str, dict[int, np.ndarray]] = {}
    for key in z.files:
        if key.startswith(prefix):
            layer, i = key[len(prefix):].rsplit("/", 1)
            out.setdefault(layer, {})[int(i)] = z[key]
    assert out, f"no {prefix} arrays for {path}"
    return {layer: [blobs[i] for i in range(len(blobs))] for layer, blobs in out.items()}


@pytest.mark.parametrize("path", MODEL_FILES, ids=_ids(MODEL_FILES))
def test_real_caffemodel_matches_npz_bit_for_bit(path):
    model = read_caffemodel(path)
    expected = _expected_params(path)
    got = model.params()
    assert list(got) == list(expected)  # same layers with blobs, same order
    for layer, blobs in expected.items():
        assert len(got[layer]) == len(blobs), layer
        for i, (a, b) in enumerate(zip(got[layer], blobs)):
            assert a.dtype == np.float32, (layer, i)
            assert same_bits(a, b), (layer, i)
            assert a.flags.c_contiguous and a.flags.writeable
    # The structure is the net as Caffe built it (meta.layers, with the
    # inserted Split layers), in the phase it was built for.
    meta = json.loads((path.parent / "meta.json").read_text())
    assert [{"name": layer.name, "type": layer.type, "bottoms": layer.bottoms, "tops": layer.tops}
            for layer in model.layers] == meta["layers"]
    assert model.name == meta["net_param"]["name"]
    want_phase = Phase.TEST if meta["kind"] == "layer" else Phase.TRAIN
    assert {layer.phase for layer in model.layers} == {want_phase}
    assert all(not layer.legacy for layer in model.layers)
    assert all(d is None for layer in model.layers for d in layer.diffs)  # net.save: no diffs
    # meta.params gives the Caffe shapes of the blobs (tests/test_net_io.py loads them into the nets).
    assert {name: [list(blob.shape) for blob in blobs] for name, blobs in got.items()} == \
        {name: [list(shape) for shape in shapes] for name, shapes in meta["params"].items()}


@pytest.mark.parametrize("path", MODEL_FILES, ids=_ids(MODEL_FILES))
def test_real_caffemodel_rewrites_to_identical_bytes(path, tmp_path):
    data = path.read_bytes()
    model = read_caffemodel(data)
    assert encode_caffemodel(model) == data
    out = tmp_path / "copy.caffemodel"
    write_caffemodel(out, model)
    assert out.read_bytes() == data


@pytest.mark.parametrize("path", MODEL_FILES, ids=_ids(MODEL_FILES))
def test_real_layers_written_plainly_read_back(path, tmp_path):
    """Only name, type and blobs of the real layers: a minimal file of the
    kind Caffe's copy_from loads; it must carry the same arrays."""
    model = read_caffemodel(path)
    plain = [CaffeLayer(name=layer.name, type=layer.type, blobs=layer.blobs)
             for layer in model.layers if layer.blobs]
    out = tmp_path / "plain.caffemodel"
    write_caffemodel(out, plain, name=model.name)
    again = read_caffemodel(out)
    assert again.name == model.name
    assert list(again.params()) == list(model.params())
    for name, blobs in model.params().items():
        assert all(same_bits(a, b) for a, b in zip(again.params()[name], blobs))
    _check_written_structure(out.read_bytes(), model.name)


def _check_written_structure(data: bytes, net_name):
    """Decode the written bytes field by field: NetParameter = name (1) +
    layer (100) only; LayerParameter = name (1), type (2), blobs (7);
    BlobProto = packed data (5) + shape (7) holding packed dim (1)."""
    r = wire_reader(data, "written")
    top = list(r.fields(0, len(data), "net"))
    assert [f.number for f in top] == [1] + [100] * (len(top) - 1)
    assert r.string(top[0], "name") == net_name
    for lf in top[1:]:
        assert lf.wire_type == 2
        fields = list(r.fields(lf.start, lf.end, "layer"))
        numbers = [f.number for f in fields]
        assert numbers[:2] == [1, 2] and set(numbers[2:]) == {7}
        for bf in fields[2:]:
            blob = list(r.fields(bf.start, bf.end, "blob"))
            assert [(f.number, f.wire_type) for f in blob] == [(5, 2), (7, 2)]
            shape = list(r.fields(blob[1].start, blob[1].end, "shape"))
            assert [(f.number, f.wire_type) for f in shape] == [(1, 2)]
            dims = r.packed_varints(shape[0], "dims")
            assert (blob[0].end - blob[0].start) == 4 * int(np.prod(dims))


@pytest.mark.parametrize("path", SOLVERSTATES, ids=_ids(SOLVERSTATES))
def test_real_solverstate_iter_alone(path):
    assert read_solverstate_iter(path) == read_solverstate(path).iter == 3


def test_solverstate_iter_alone_follows_protobuf_and_refuses_damage(tmp_path):
    def written(data: bytes):
        path = tmp_path / "state.solverstate"
        path.write_bytes(data)
        return path

    history = ld(3, ld(5, f32s(range(1000))))
    assert read_solverstate_iter(written(vi(1, 12345) + ld(2, b"net.caffemodel") + history + vi(4, 2))) == 12345
    assert read_solverstate_iter(written(ld(2, b"net.caffemodel") + history)) == 0  # absent: the default
    assert read_solverstate_iter(written(b"")) == 0
    assert read_solverstate_iter(written(vi(1, 7) + history + vi(1, 9))) == 9  # repeated: the last
    whole = vi(1, 5) + history + vi(4, 1)
    with pytest.raises(CaffeModelFormatError, match="state.solverstate"):
        read_solverstate_iter(written(whole[:len(whole) // 2]))  # truncated inside the history blob
    with pytest.raises(CaffeModelFormatError, match="iter"):
        read_solverstate_iter(written(ld(1, b"xx")))  # iter with the wrong wire type


@pytest.mark.parametrize("path", SOLVERSTATES, ids=_ids(SOLVERSTATES))
def test_real_solverstate(path, tmp_path):
    meta = json.loads((path.parent / "meta.json").read_text())
    snap = meta["snapshot"]
    z = np.load(path.parent / "arrays.npz")
    state = read_solverstate(path)
    assert snap["solverstate"] == path.name
    assert state.iter == snap["state_iter"] == snap["after_iterations"] == 3
    assert state.current_step == snap["state_current_step"] == 1
    assert state.learned_net == snap["state_learned_net"] == snap["caffemodel"]
    assert len(state.history) == snap["n_history"] == 8
    for h, arr in enumerate(state.history):
        assert same_bits(arr, z[f"snap_history/{h}"]), h
    # Adam: history h < P is m of parameter h, h >= P is v of parameter h-P,
    # parameters in param order (layer order, then blob index).
    shapes = [tuple(s) for layer in meta["params"].values() for s in layer]
    P = len(shapes)
    assert [a.shape for a in state.history] == shapes + shapes and 2 * P == 8
    assert all((state.history[h] >= 0).all() for h in range(P, 2 * P))  # v >= 0
    assert state.unknown_fields == []
    # Byte-identical rewrite, and a written copy reads back the same.
    data = path.read_bytes()
    assert encode_solverstate(state) == data
    out = tmp_path / "copy.solverstate"
    write_solverstate(out, state)
    assert out.read_bytes() == data


# --------------------------------------------------------------------------
# Exact bytes of a hand-built message
# --------------------------------------------------------------------------

def test_exact_bytes_of_tiny_net(tmp_path):
    # BlobShape { dim: 2 }: dim is field 1, packed -> tag (1<<3)|2 = 0x0A,
    # length 1, varint 2.
    shape = b"\x0a\x01\x02"
    # BlobProto: data (field 5, packed float) tag (5<<3)|2 = 0x2A, 8 bytes of
    # little-endian 1.0f = 00 00 80 3F and 2.0f = 00 00 00 40; then shape
    # (field 7) tag (7<<3)|2 = 0x3A, length 3. Field-number order: 5 before 7.
    blob = b"\x2a\x08" + b"\x00\x00\x80\x3f" + b"\x00\x00\x00\x40" + b"\x3a\x03" + shape
    assert len(blob) == 15
    # LayerParameter: name (1) "a" = 0A 01 61; blobs (7) = 3A 0F <blob>.
    layer = b"\x0a\x01a" + b"\x3a\x0f" + blob
    assert len(layer) == 20
    # NetParameter: name (1) "n" = 0A 01 6E; layer (100): tag (100<<3)|2 =
    # 802 = 0b110_0100010 -> varint A2 06; length 20 = 0x14.
    expected = b"\x0a\x01n" + b"\xa2\x06\x14" + layer

    layers = [CaffeLayer(name="a", blobs=[np.array([1.0, 2.0], dtype=np.float32)])]
    assert encode_caffemodel(layers, name="n") == expected
    assert encode_caffemodel({"a": [np.array([1.0, 2.0])]}, name="n") == expected  # float64 in
    assert encode_caffemodel([("a", [torch.tensor([1.0, 2.0])])], name="n") == expected
    out = tmp_path / "tiny.caffemodel"
    write_caffemodel(out, layers, name="n")
    assert out.read_bytes() == expected
    model = read_caffemodel(out)
    assert model.name == "n" and model.layer_names == ["a"]
    assert same_bits(model.layer("a").blobs[0], np.array([1.0, 2.0], np.float32))
    assert model.layers[0].type == "" and model.layers[0].phase is None

    # Without a net name the field is left out.
    assert encode_caffemodel(layers) == b"\xa2\x06\x14" + layer
    # With a type: field 2 between name and blobs.
    typed = b"\x0a\x01a" + b"\x12\x04Conv" + b"\x3a\x0f" + blob
    assert encode_caffemodel([CaffeLayer("a", "Conv", blobs=layers[0].blobs)]) == \
        b"\xa2\x06" + bytes([len(typed)]) + typed


def test_exact_bytes_of_solverstate():
    state = SolverState(iter=3, learned_net="m", history=[np.array([0.5], np.float32)],
                        current_step=1)
    blob = b"\x2a\x04" + struct.pack("<f", 0.5) + b"\x3a\x03\x0a\x01\x01"
    expected = b"\x08\x03" + b"\x12\x01m" + b"\x1a" + bytes([len(blob)]) + blob + b"\x20\x01"
    assert encode_solverstate(state) == expected
    back = decode_solverstate(expected)
    assert (back.iter, back.learned_net, back.current_step) == (3, "m", 1)
    assert same_bits(back.history[0], np.array([0.5], np.float32))
    assert back.current_step_present and back.size == len(expected)
    # current_step absent: its proto default 0, and said so.
    assert decode_solverstate(b"\x08\x07").current_step == 0
    assert not decode_solverstate(b"\x08\x07").current_step_present
    assert decode_solverstate(b"\x08\x07").iter == 7


def test_multibyte_varints_and_negative_ints():
    # A dim of 300 = varint AC 02; a negative int32 phase is 10 bytes.
    layers = [CaffeLayer("x", blobs=[np.zeros((300,), np.float32)], phase=-1)]
    data = encode_caffemodel(layers)
    r = wire_reader(data, "t")
    (lf,) = r.fields(0, len(data), "net")
    fields = list(r.fields(lf.start, lf.end, "layer"))
    phase = next(f for f in fields if f.number == 10)
    assert phase.end - phase.start == 10
    assert b"\x0a\x02\xac\x02" in data
    back = decode_caffemodel(data)
    assert back.layers[0].phase == -1 and back.layers[0].blobs[0].shape == (300,)


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------

def _odd_floats(rng, shape):
    a = rng.standard_normal(shape).astype(np.float32)
    flat = a.reshape(-1)
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 1e-45, -1e-42, 3.4e38],
                       dtype=np.float32)
    flat[:min(flat.size, special.size)] = special[:flat.size]
    if flat.size > 7:
        flat[7:8].view(np.uint32)[:] = 0x7FC12345  # NaN with a payload
    return a


def test_write_read_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    shapes = [(6, 4, 3, 3), (6,), (), (1, 1, 1, 7), (2, 0, 3), (3, 5), (2, 3, 4, 5, 6)]
    blobs = [_odd_floats(rng, s) for s in shapes]
    layers = [CaffeLayer("conv one", "Convolution", ["data"], ["c1"], blobs[:2]),
              CaffeLayer("weird/näme ✓", "Scale", blobs=blobs[2:5], phase=0),
              CaffeLayer("empty", "ReLU", ["c1"], ["c1"]),
              CaffeLayer("big", blobs=blobs[5:])]
    path = tmp_path / "w.caffemodel"
    write_caffemodel(path, layers, name="net")
    model = read_caffemodel(path)
    assert model.source == str(path)
    assert model.layer_names == [layer.name for layer in layers]
    for a, b in zip(model.layers, layers):
        assert (a.type, a.bottoms, a.tops, a.phase) == (b.type, b.bottoms, b.tops, b.phase)
        assert len(a.blobs) == len(b.blobs)
        assert all(same_bits(x, y) for x, y in zip(a.blobs, b.blobs))
    # Writing what was read gives the same bytes again.
    assert encode_caffemodel(model) == path.read_bytes()


def test_round_trip_double_and_diffs():
    rng = np.random.default_rng(1)
    w = rng.standard_normal((3, 2, 2)).astype(np.float64)
    dw = rng.standard_normal((3, 2, 2)).astype(np.float64)
    layer = CaffeLayer("l", blobs=[w], diffs=[dw])
    back = decode_caffemodel(encode_caffemodel([layer], double=True, write_diff=True))
    assert same_bits(back.layers[0].blobs[0], w)
    assert same_bits(back.layers[0].diffs[0], dw)
    # float32: diff written only on request; float64 rounded to float32.
    plain = decode_caffemodel(encode_caffemodel([layer])).layers[0]
    assert plain.diffs == [None] and same_bits(plain.blobs[0], w.astype(np.float32))
    f32 = decode_caffemodel(encode_caffemodel([layer], write_diff=True)).layers[0]
    assert same_bits(f32.diffs[0], dw.astype(np.float32))


def test_solverstate_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    hist = [_odd_floats(rng, (4, 3, 3, 3)), torch.randn(4), np.zeros((1,), np.float32)]
    state = SolverState(iter=123456, learned_net="snap_iter_123456.caffemodel",
                        history=hist, current_step=2)
    path = tmp_path / "s.solverstate"
    write_solverstate(path, state)
    back = read_solverstate(path)
    assert (back.iter, back.learned_net, back.current_step) == \
        (123456, "snap_iter_123456.caffemodel", 2)
    assert same_bits(back.history[0], hist[0])
    assert same_bits(back.history[1], hist[1].numpy())
    assert same_bits(back.history[2], hist[2])
    assert encode_solverstate(back) == path.read_bytes()


def test_torch_helpers(tmp_path):
    g = torch.Generator().manual_seed(7)
    weight = torch.randn(5, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(5, generator=g)
    layer = CaffeLayer("conv1", "Convolution", ["data"], ["conv1"],
                       blobs=[tensor_to_blob(weight), tensor_to_blob(bias)])
    assert layer.blobs[0].dtype == np.float32 and layer.blobs[0].shape == (5, 3, 3, 3)
    assert layer.blobs[0].flags.c_contiguous and layer.blobs[0].flags.writeable
    assert same_bits(tensor_to_blob(weight, np.float64), weight.detach().numpy())
    path = tmp_path / "t.caffemodel"
    write_caffemodel(path, [layer])
    back = read_caffemodel(path).layer("conv1")
    assert back.type == "Convolution" and back.bottoms == ["data"] and back.tops == ["conv1"]
    assert same_bits(back.blobs[0], weight.detach().float().numpy())
    assert same_bits(back.blobs[1], bias.numpy())
    # Tensors are written as they are too (float64 rounded to float32).
    write_caffemodel(path, [("conv1", [weight, bias])])
    assert same_bits(read_caffemodel(path).layer("conv1").blobs[0], weight.detach().float().numpy())
    half = tensor_to_blob(torch.tensor([1.5, -2.0], dtype=torch.bfloat16))
    assert same_bits(half, np.array([1.5, -2.0], np.float32))


# --------------------------------------------------------------------------
# Legacy formats, packed/unpacked, unknown fields (hand-built bytes)
# --------------------------------------------------------------------------

def test_legacy_v1_layers_and_legacy_dims():
    # blobs 0: legacy num/channels/height/width 1, 1, 2, 3 with UNPACKED data
    # (one 32-bit field 5 per value); blob 1: legacy 1, 1, 1, 2, packed data.
    w = [0.5, -1.0, 2.0, 3.25, -0.0, 7.0]
    blob0 = vi(1, 1) + vi(2, 1) + vi(3, 2) + vi(4, 3) + b"".join(
        tag(5, 5) + f32s([v]) for v in w)
    blob1 = vi(1, 1) + vi(2, 1) + vi(3, 1) + vi(4, 2) + ld(5, f32s([0.1, 0.2]))
    # V1LayerParameter: bottom 2, top 3, name 4, type 5 (INNER_PRODUCT = 14),
    # blobs 6; plus an unknown V1 field (blobs_lr 7, 32-bit).
    v1 = (ld(2, b"data") + ld(3, b"ip") + ld(4, b"ip") + vi(5, 14) + ld(6, blob0)
          + ld(6, blob1) + tag(7, 5) + f32s([1.0]))
    relu = ld(2, b"ip") + ld(3, b"ip") + ld(4, b"relu") + vi(5, 18)
    # The old NetParameter also has input (3) and input_dim (4).
    net = ld(1, b"old") + ld(3, b"data") + vi(4, 1) + ld(2, v1) + ld(2, relu)
    model = decode_caffemodel(net)
    assert model.name == "old" and model.layer_names == ["ip", "relu"]
    ip = model.layer("ip")
    assert ip.legacy and ip.type == "InnerProduct" and model.layer("relu").type == "ReLU"
    assert ip.bottoms == ["data"] and ip.tops == ["ip"]
    assert ip.blob_legacy_dims == [True, True]
    assert same_bits(ip.blobs[0], np.array(w, np.float32).reshape(1, 1, 2, 3))
    assert same_bits(ip.blobs[1], np.array([0.1, 0.2], np.float32).reshape(1, 1, 1, 2))
    assert [n for n, _ in model.unknown_fields] == [3, 4]

    # net_io's loader accepts legacy dims where Caffe's ShapeEquals does.
    net = net_with_params(ip=[(2, 3), (2,)])
    assert copy_from(net, model).copied == ["ip"]
    assert [tuple(p.shape) for p in net.layers[0].blobs] == [(2, 3), (2,)]
    assert same_bits(net.layers[0].blobs[0].detach().numpy(), np.array(w, np.float32).reshape(2, 3))
    with pytest.raises(CaffeWeightsError, match=re.escape(
            "cannot copy blob 0 of layer 'ip': shape mismatch: the net's shape is 3 2 (6), the weights file's "
            "shape is 1 1 2 3 (6) (legacy num/channels/height/width)")):
        copy_from(net_with_params(ip=[(3, 2), (2,)]), model)

    # Written back: modern 'layer' entries, shape from the legacy dims.
    again = decode_caffemodel(encode_caffemodel(model))
    assert [(layer.name, layer.type, layer.legacy) for layer in again.layers] == \
        [("ip", "InnerProduct", False), ("relu", "ReLU", False)]
    assert again.layer("ip").blob_legacy_dims == [False, False]
    assert same_bits(again.layer("ip").blobs[0], ip.blobs[0])
    # A modern blob of shape (1, 1, 2, 3) is NOT accepted for (2, 3): Caffe
    # only pads legacy dims.
    with pytest.raises(CaffeWeightsError, match=re.escape(
            "the net's shape is 2 3 (6), the weights file's shape is 1 1 2 3 (6); to learn")):
        copy_from(net_with_params(ip=[(2, 3), (2,)]), again)


def test_legacy_dims_win_over_shape_and_default_to_zero():
    # Blob::FromProto: any of num/channels/height/width present -> (n, c, h, w),
    # missing ones 0, and 'shape' ignored.
    blob = vi(3, 2) + vi(4, 2) + vi(1, 1) + vi(2, 1) + ld(5, f32s([1, 2, 3, 4])) \
        + ld(7, ld(1, varint(4)))
    layer = decode_caffemodel(ld(100, ld(1, b"s") + ld(7, blob))).layers[0]
    assert layer.blobs[0].shape == (1, 1, 2, 2)
    only_width = vi(4, 3) + ld(5, f32s([1, 2, 3]))
    with pytest.raises(CaffeModelFormatError, match=r"shape \[0, 0, 0, 3\]"):
        decode_caffemodel(ld(100, ld(1, b"s") + ld(7, only_width)))


def test_v0_layer_wrapped_in_v1():
    blob = ld(7, ld(1, varint(2))) + ld(5, f32s([4.0, 5.0]))
    v0 = ld(1, b"conv1") + ld(2, b"conv") + vi(3, 96) + ld(50, blob)
    v1 = ld(1, v0) + ld(2, b"data") + ld(3, b"conv1")
    model = decode_caffemodel(ld(2, v1))
    (layer,) = model.layers
    assert (layer.name, layer.type, layer.bottoms, layer.tops, layer.legacy) == \
        ("conv1", "Convolution", ["data"], ["conv1"], True)
    assert same_bits(layer.blobs[0], np.array([4.0, 5.0], np.float32))


def test_both_layer_and_layers_is_an_error():
    net = ld(100, ld(1, b"a")) + ld(2, ld(4, b"b"))
    with pytest.raises(CaffeModelFormatError, match="both 'layer'.*'layers'"):
        decode_caffemodel(net)


def test_packed_unpacked_and_split_repeated_fields():
    # dims unpacked (one varint field each), data in two packed runs plus one
    # unpacked value: all concatenate.
    blob = (ld(7, vi(1, 2) + vi(1, 3)) + ld(5, f32s([1, 2]))
            + tag(5, 5) + f32s([3]) + ld(5, f32s([4, 5, 6])))
    layer = decode_caffemodel(ld(100, ld(1, b"p") + ld(7, blob))).layers[0]
    assert same_bits(layer.blobs[0], np.arange(1, 7, dtype=np.float32).reshape(2, 3))
    # double_data (packed and unpacked) wins over data; double_diff read.
    dblob = (ld(7, ld(1, varint(3))) + ld(5, f32s([9, 9, 9])) + ld(8, f64s([0.1, 0.2]))
             + tag(8, 1) + f64s([0.3]) + ld(9, f64s([1, 2, 3])))
    layer = decode_caffemodel(ld(100, ld(1, b"d") + ld(7, dblob))).layers[0]
    assert same_bits(layer.blobs[0], np.array([0.1, 0.2, 0.3]))
    assert same_bits(layer.diffs[0], np.array([1.0, 2.0, 3.0]))
    # diff (float) read; no shape at all = a 0-d blob of one value.
    sblob = ld(5, f32s([2.5])) + ld(6, f32s([-1]))
    layer = decode_caffemodel(ld(100, ld(1, b"s") + ld(7, sblob))).layers[0]
    assert layer.blobs[0].shape == () and float(layer.blobs[0]) == 2.5
    assert same_bits(layer.diffs[0], np.array(-1, np.float32))
    # Big-endian machines aside, arrays come back in native order.
    assert layer.blobs[0].dtype == np.dtype(np.float32)


def test_unknown_fields_skipped_and_kept():
    def make_net(shape_extra: bytes) -> bytes:
        blob = ld(5, f32s([1.5])) + ld(7, ld(1, varint(1)) + shape_extra)
        group = tag(53, 3) + vi(1, 5) + tag(2, 3) + vi(1, 1) + tag(2, 4) + tag(53, 4)
        layer = (ld(1, b"conv") + ld(2, b"Convolution") + ld(3, b"x") + ld(4, b"y")
                 + tag(5, 5) + f32s([1.0])                # loss_weight (32-bit)
                 + ld(6, ld(1, b"shared_w"))              # param { name }
                 + ld(7, blob)
                 + vi(10, 1)                              # phase TEST
                 + vi(50, 1 << 40)                        # varint
                 + tag(51, 1) + struct.pack("<q", -5)     # 64-bit
                 + group                                  # start/end group, nested
                 + ld(106, vi(1, 8) + vi(4, 3))           # convolution_param
                 + ld(1000, b"\xff\xfe"))                 # arbitrary bytes
        return ld(1, b"n") + vi(5, 1) + ld(100, layer) + ld(100, ld(1, b"next"))

    net = make_net(vi(9, 4))  # with an unknown field inside BlobShape
    model = decode_caffemodel(net)
    assert model.layer_names == ["conv", "next"]
    conv = model.layers[0]
    assert (conv.type, conv.bottoms, conv.tops, conv.phase) == ("Convolution", ["x"], ["y"], 1)
    assert same_bits(conv.blobs[0], np.array([1.5], np.float32))
    assert [n for n, _ in conv.unknown_fields] == [5, 6, 50, 51, 53, 106, 1000]
    assert [n for n, _ in model.unknown_fields] == [5]  # force_backward
    # Everything but the unknown BlobShape field comes back byte for byte.
    assert encode_caffemodel(model) == make_net(b"")
    # Unknown fields in a solverstate are kept too.
    state = decode_solverstate(vi(1, 2) + vi(9, 3) + ld(2, b"m") + vi(4, 0))
    assert state.iter == 2 and [n for n, _ in state.unknown_fields] == [9]
    assert encode_solverstate(state) == vi(1, 2) + ld(2, b"m") + vi(4, 0) + vi(9, 3)


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------

def _top_level_boundaries(data: bytes) -> set[int]:
    r = wire_reader(data, "x")
    return {f.end for f in r.fields(0, len(data), "top")}


TRUNCATION_FILES = [CASES / "conv_k1" / "weights.caffemodel",
                    CASES / "scale_bias" / "weights.caffemodel",
                    CASES / "solver_adam_snapshot_resume" / "snap_iter_3.solverstate"]


@pytest.mark.parametrize("src", TRUNCATION_FILES, ids=_ids(TRUNCATION_FILES))
def test_truncated_files_raise_with_offset(src, tmp_path):
    data = src.read_bytes()
    reader = read_solverstate if src.suffix == ".solverstate" else read_caffemodel
    boundaries = _top_level_boundaries(data)
    path = tmp_path / src.name
    raised = 0
    for cut in range(1, len(data)):
        path.write_bytes(data[:cut])
        if cut in boundaries:
            # Protobuf has no overall length: a cut between two top-level
            # fields is a valid, shorter message. It must be a prefix.
            reader(path)
            continue
        with pytest.raises(CaffeModelFormatError) as info:
            reader(path)
        err = info.value
        msg = str(err)
        assert str(path) in msg and f"byte offset {err.offset}" in msg, msg
        assert 0 <= err.offset <= cut and err.what in msg
        assert "truncated" in msg or "runs past the end" in msg, msg
        raised += 1
    assert raised >= len(data) - 1 - len(boundaries)


def test_prefix_cut_at_layer_boundary_drops_whole_layers():
    data = (CASES / "dispnet_mini" / "weights.caffemodel").read_bytes()
    full = read_caffemodel(data)
    ends = sorted(_top_level_boundaries(data))
    part = read_caffemodel(data[:ends[5]])
    assert part.layer_names == full.layer_names[:5]


@pytest.mark.parametrize("bad, pattern", [
    (ld(100, ld(1, b"a") + b"\x3a\x05\x2a"), r"at byte offset \d+ while reading layer #0 'a'"),
    (b"\x0f\x00", r"byte offset 0 .*invalid wire type 7"),
    (b"\x0e\x00", r"byte offset 0 .*invalid wire type 6"),
    (b"\x02\x00", r"field number 0"),
    (b"\xa2\x06" + b"\xff" * 11, r"varint longer than 10 bytes"),
    (ld(100, ld(1, b"a") + ld(7, ld(5, b"\x00\x00\x80"))), r"3 bytes, not a multiple of 4"),
    (ld(100, ld(1, b"a") + ld(7, ld(8, b"\x00" * 12))), r"12 bytes, not a multiple of 8"),
    (vi(1, 3), r"NetParameter name: field 1 has wire type varint, expected length-delimited"),
    (ld(100, vi(1, 1)), r"layer #0 name: field 1 has wire type varint"),
    (ld(100, ld(1, b"a") + vi(7, 1)), r"layer #0 'a' blob 0"),
    (ld(100, ld(1, b"a") + tag(60, 3) + vi(1, 1)), r"unterminated group 60"),
    (ld(100, ld(1, b"a") + tag(60, 3) + tag(61, 4)), r"end-group 61 does not close group 60"),
    (ld(100, ld(1, b"a") + tag(60, 4)), r"unexpected end-group"),
    (ld(100, ld(1, b"a") + ld(7, ld(7, ld(1, varint(-2))) + ld(5, b""))), r"negative dimension"),
])
def test_corrupt_bytes_raise(bad, pattern):
    with pytest.raises(CaffeModelFormatError, match=pattern):
        decode_caffemodel(bad)


def test_solverstate_read_as_caffemodel_is_a_clear_error():
    path = CASES / "solver_adam_snapshot_resume" / "snap_iter_3.solverstate"
    with pytest.raises(CaffeModelFormatError, match="byte offset 0 .*NetParameter name"):
        read_caffemodel(path)


def test_data_shape_mismatch_names_layer_and_blob():
    good = ld(7, ld(7, ld(1, varint(2))) + ld(5, f32s([1, 2])))
    bad = ld(7, ld(7, ld(1, varint(3))) + ld(5, f32s([1, 2])))
    net = ld(100, ld(1, b"first") + good) + ld(100, ld(1, b"conv2") + good + bad)
    with pytest.raises(CaffeModelFormatError) as info:
        decode_caffemodel(net)
    msg = str(info.value)
    assert "layer #1 'conv2' blob 1" in msg and "[3] holds 3 values but data has 2" in msg
    assert f"byte offset {info.value.offset}" in msg
    assert net[info.value.offset] == 0x3A  # the offending blob's tag
    # The name may follow the blobs on the wire; the message still has it.
    late = ld(100, bad + ld(1, b"late"))
    with pytest.raises(CaffeModelFormatError, match="'late' blob 0"):
        decode_caffemodel(late)
    # No data at all, diff of the wrong length, double_data too short.
    with pytest.raises(CaffeModelFormatError, match="data has 0"):
        decode_caffemodel(ld(100, ld(1, b"e") + ld(7, ld(7, ld(1, varint(2))))))
    with pytest.raises(CaffeModelFormatError, match="diff has 1"):
        decode_caffemodel(ld(100, ld(1, b"e") + ld(7, ld(7, ld(1, varint(2)))
                                                 + ld(5, f32s([1, 2])) + ld(6, f32s([1])))))
    with pytest.raises(CaffeModelFormatError, match="double_data has 1"):
        decode_caffemodel(ld(100, ld(1, b"e") + ld(7, ld(7, ld(1, varint(2)))
                                                 + ld(8, f64s([1])))))
    with pytest.raises(CaffeModelFormatError, match="history blob 0"):
        decode_solverstate(vi(1, 1) + ld(3, ld(7, ld(1, varint(2))) + ld(5, f32s([1]))))


def test_error_is_a_value_error():
    assert issubclass(CaffeModelFormatError, ValueError)
    assert issubclass(CaffeWeightsError, ValueError)


# --------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------

def _record_temp_files(monkeypatch):
    made = []
    real = tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        fd, name = real(*args, **kwargs)
        made.append(name)
        return fd, name

    monkeypatch.setattr(msfnet_caffe.files.atomic.tempfile, "mkstemp", mkstemp)
    return made


@pytest.mark.parametrize("invalid", [np.array(["w"]), np.array([object()]),
                                     np.array([1 + 2j]), "not a blob"])
def test_failed_write_keeps_old_file_and_leaves_no_temp(invalid, tmp_path, monkeypatch):
    path = tmp_path / "model.caffemodel"
    good = [CaffeLayer("a", blobs=[np.ones(3, np.float32)])]
    write_caffemodel(path, good)
    before = path.read_bytes()
    made = _record_temp_files(monkeypatch)
    # The invalid blob is in the second layer: the first was already written
    # to the temporary file when the error happens.
    bad = good + [CaffeLayer("b", blobs=[np.zeros((1000,), np.float32), invalid])]
    with pytest.raises(TypeError, match="layer #1 'b' blob 1"):
        write_caffemodel(path, bad)
    assert len(made) == 1 and os.path.dirname(made[0]) == str(tmp_path)
    assert not os.path.exists(made[0])
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["model.caffemodel"]
    # A new file that fails is not created at all.
    with pytest.raises(TypeError):
        write_caffemodel(tmp_path / "new.caffemodel", bad)
    with pytest.raises(TypeError, match="history blob 1"):
        write_solverstate(tmp_path / "new.solverstate",
                          SolverState(history=[np.ones(2), invalid]))
    assert sorted(os.listdir(tmp_path)) == ["model.caffemodel"]


def test_failed_replace_leaves_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "s.solverstate"
    write_solverstate(path, SolverState(iter=1))
    before = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(cm.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk on fire"):
        write_solverstate(path, SolverState(iter=2))
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["s.solverstate"]


def test_written_file_modes(tmp_path):
    path = tmp_path / "m.caffemodel"
    write_caffemodel(path, [CaffeLayer("a")])
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask
    os.chmod(path, 0o640)
    write_caffemodel(path, [CaffeLayer("b")])
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640
    assert read_caffemodel(path).layer_names == ["b"]


def test_writer_rejects_bad_layer_objects():
    with pytest.raises(TypeError, match="name must be a str"):
        encode_caffemodel([CaffeLayer(name=3)])  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="layers must be"):
        encode_caffemodel([42])
    with pytest.raises(TypeError, match="'w': give its blobs as a list"):
        encode_caffemodel({"w": np.ones((2, 3), np.float32)})
    with pytest.raises(ValueError, match="diff shape"):
        encode_caffemodel([CaffeLayer("a", blobs=[np.ones(2)], diffs=[np.ones(3)])],
                          write_diff=True)
