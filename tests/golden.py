"""Access to the golden data recorded with real BVLC Caffe (tests/data/caffe-reference; its README gives the
format): each case's meta.json, arrays.npz, parsed net.prototxt and weights; the single-layer golden check and
:func:`golden_tests`, the two golden tests of a layer type's test module."""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pytest

from msfnet_caffe.files.caffemodel import read_caffemodel
from msfnet_caffe.proto import Message, parse_file

CASES = Path(__file__).parent / "data" / "caffe-reference" / "cases"


@dataclass(frozen=True)
class GoldenCase:
    name: str
    path: Path

    @cached_property
    def meta(self) -> dict:
        return json.loads((self.path / "meta.json").read_text())

    @cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        with np.load(self.path / "arrays.npz") as z:
            return {key: z[key] for key in z.files}

    @cached_property
    def net(self) -> Message:
        return parse_file(self.path / "net.prototxt")

    @property
    def kind(self) -> str:
        return self.meta["kind"]

    def weights(self) -> dict[str, list[np.ndarray]]:
        """Layer name -> blobs from the case's weights.caffemodel ({} when it has none)."""
        path = self.path / "weights.caffemodel"
        if not path.exists():
            return {}
        return {layer.name: list(layer.blobs) for layer in read_caffemodel(path).layers if layer.blobs}

    def layer_types(self) -> set[str]:
        """Types of the layers other than Input and Caffe's inserted Split layers."""
        return {layer["type"] for layer in self.meta["layers"]} - {"Input"}

    def tolerance(self, what: str) -> dict[str, float]:
        """``what`` in forward / backward / param_diff: rtol and atol for torch.testing.assert_close."""
        return dict(self.meta["tolerances"][what])


def all_cases() -> list[GoldenCase]:
    return [GoldenCase(path.name, path) for path in sorted(CASES.iterdir()) if path.is_dir()]


def layer_cases_of(*types: str) -> list[GoldenCase]:
    """The single-layer cases (one layer besides Input) whose layer is of one of the given types."""
    return [case for case in all_cases() if case.kind == "layer" and len(case.meta["layers"]) - sum(
        layer["type"] == "Input" for layer in case.meta["layers"]) == 1 and case.layer_types() <= set(types)]


def single_layer(case: GoldenCase) -> Message:
    """The one non-Input layer message of a single-layer case."""
    layers = [m for m in case.net.get_all("layer") if m.get("type") != "Input"]
    assert len(layers) == 1, f"{case.name} is not a single-layer case"
    return layers[0]


def check_single_layer_case(case: GoldenCase) -> None:
    """Builds the case's layer alone, loads Caffe's weights, and matches Caffe's tops, bottom diffs and parameter
    diffs within the case's tolerances. In-place layers work too: Caffe's ``blob/x`` then holds the top and
    ``diff/x`` the bottom's gradient."""
    import torch

    from msfnet_caffe.layers.registry import build_layer

    message = single_layer(case)
    layer = build_layer(message)
    spec = layer.spec
    shapes = case.meta["blob_shapes"]
    tops = layer.setup([tuple(shapes[b]) for b in spec.bottoms])
    assert [list(t) for t in tops] == [shapes[t] for t in spec.tops], "top shapes differ from Caffe's"
    weights = case.weights().get(spec.name, [])
    assert len(weights) == len(layer.blobs), f"Caffe has {len(weights)} blobs, the layer {len(layer.blobs)}"
    with torch.no_grad():
        for blob, value in zip(layer.blobs, weights):
            assert tuple(blob.shape) == value.shape, f"blob shape {tuple(blob.shape)} != Caffe's {value.shape}"
            blob.copy_(torch.from_numpy(value))
    z = case.arrays
    bottoms = [torch.tensor(z[f"input/{b}"], requires_grad=True) for b in spec.bottoms]
    outputs = layer(*bottoms)
    forward = case.tolerance("forward")
    for name, out in zip(spec.tops, outputs):
        torch.testing.assert_close(out.detach(), torch.from_numpy(z[f"blob/{name}"]), **forward,
                                   msg=lambda m, name=name: f"{case.name}: top '{name}': {m}")
    objective = sum((out * torch.from_numpy(z[f"top_diff/{name}"])).sum() for name, out in zip(spec.tops, outputs))
    grads = torch.autograd.grad(objective, bottoms + list(layer.blobs), allow_unused=True)
    backward, param_tol = case.tolerance("backward"), case.tolerance("param_diff")
    for name, grad in zip(spec.bottoms, grads):
        expected = torch.from_numpy(z[f"diff/{name}"])
        got = torch.zeros_like(expected) if grad is None else grad
        torch.testing.assert_close(got, expected, **backward,
                                   msg=lambda m, name=name: f"{case.name}: diff of bottom '{name}': {m}")
    for i, grad in enumerate(grads[len(bottoms):]):
        expected = torch.from_numpy(z[f"param_diff/{spec.name}/{i}"])
        got = torch.zeros_like(expected) if grad is None else grad
        torch.testing.assert_close(got, expected, **param_tol,
                                   msg=lambda m, i=i: f"{case.name}: diff of param {i}: {m}")


def golden_tests(type_name, *names):
    """A layer type's golden cases and its two golden tests, for a test module to bind at module level::

        CASES, test_golden_cases_exist, test_golden = golden_tests("TanH", "tanh")

    ``test_golden_cases_exist`` checks that the cases ``names`` were recorded; ``test_golden`` matches each case
    against real Caffe (:func:`check_single_layer_case`)."""
    cases = layer_cases_of(type_name)

    def test_golden_cases_exist():
        assert {c.name for c in cases} >= set(names)

    @pytest.mark.parametrize("case", cases, ids=lambda c: c.name)
    def test_golden(case):
        check_single_layer_case(case)

    return cases, test_golden_cases_exist, test_golden
