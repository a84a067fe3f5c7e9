"""Weights I/O of a :class:`~msfnet_caffe.net.Net`: Caffe's ``Net::CopyTrainedLayersFrom`` and
``Net::ToProto`` + ``WriteProtoToBinaryFile``.

:func:`copy_from` loads a ``.caffemodel`` (a path, bytes or an already read
:class:`~msfnet_caffe.files.caffemodel.CaffeModel`) into a net, matching layers by name exactly as Caffe does:

- a layer of the file that the net lacks is ignored (Caffe: ``Ignoring source layer ...``);
- a file layer goes to the *first* net layer of its name, as Caffe searches. Only layers without a name
  (``""``) can share a name in a net, so every file layer without a name is copied into the net's first layer
  without a name (and a later one is never a target): a net whose nameless layers differ in their number of
  blobs cannot load a file that has several of them, as in Caffe;
- a net layer that the file lacks keeps its initialisation (logged at INFO; Caffe is silent);
- for a matched layer the number of blobs must be equal and every blob's shape must be the net's shape
  (Caffe's ``Blob::ShapeEquals``: a blob stored with the legacy num/channels/height/width is accepted when the
  net's shape, left-padded with 1s to four axes, equals it, e.g. ``(1, 1, 1, N)`` for ``(N,)``); otherwise a
  :class:`~msfnet_caffe.files.caffemodel.CaffeWeightsError` (a ValueError) names the layer, the blob index, the net's
  shape and the file's shape, and nothing of the net is changed (all checks run before any copy);
- a layer with its own copy rule (a ``custom_copy(source, file_layer)`` method returning the function that
  copies, the fork's ``CustomCopyBlobs``: DataAugmentation's mean blobs) checks the file's blobs itself
  instead, before any copy as well;
- the file's layers are copied in file order; a name that repeats is copied each time, so its last occurrence
  wins. A parameter shared by several layers (``param { name: ... }``: one ``nn.Parameter``) is written by each
  of them, so it ends up holding the blob of the sharing layer that comes *last in the file*, as in Caffe.

Values are converted to the parameter's dtype (the file's float32 ``data`` or float64 ``double_data``).

:func:`save` writes every layer of the net, in net order, with its name, type, bottoms, tops, phase and blobs
(float32 ``data`` with a ``shape``), atomically through :func:`~msfnet_caffe.files.caffemodel.write_caffemodel`.
Caffe's ``Net::CopyTrainedLayersFrom`` (and pycaffe's ``caffe.Net(proto, weights, phase)``) reads only
those fields, so it loads the file. Unlike Caffe's own ``ToProto`` the layers' other fields
(``convolution_param`` ...) are not written, and Caffe's automatically inserted Split layers do not exist here.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np
import torch

from msfnet_caffe.files.caffemodel import (
    CaffeLayer,
    CaffeModel,
    CaffeWeightsError,
    read_caffemodel,
    tensor_to_blob,
    write_caffemodel,
)
from msfnet_caffe.layers.base import shape_str
from msfnet_caffe.proto.caffe import Phase

__all__ = ["CopySummary", "copy_from", "save"]

log = logging.getLogger("msfnet_caffe.net_io")


@dataclass
class CopySummary:
    """What :func:`copy_from` did.

    ``copied``: the net layers with blobs whose blobs were copied, in file order (once each, even when the file
    repeats the name); ``ignored``: the file's layer names the net does not have, in file order (once each);
    ``missing``: the net layers with blobs that no file layer was copied into (they keep their initialisation),
    in net order (``""`` for one without a name); ``source``: the file the weights came from.
    """

    copied: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    source: str = "<bytes>"


def _legacy_shape_matches(expected: tuple[int, ...], found: tuple[int, ...]) -> bool:
    """Blob::ShapeEquals for a proto with legacy dims: the net's shape, left padded with 1s to 4 axes, must equal
    the file's (num, channels, height, width)."""
    return len(expected) <= 4 and (1,) * (4 - len(expected)) + expected == found


def _net_layer_words(index: int, target) -> str:
    """A net layer without a name as messages name it: ``#7 (Convolution)``."""
    spec = getattr(target, "spec", None)
    return f"#{index} ({spec.type})" if spec is not None else f"#{index}"


def _layer_words(layer: CaffeLayer, index: int, target) -> str:
    """The file layer as messages name it: ``layer 'conv1'``, or for one without a name the net layer it went
    to and why."""
    if layer.name:
        return f"layer {layer.name!r}"
    return (f"the layer without a name (copied into the net's first layer without a name, "
            f"{_net_layer_words(index, target)}, as Caffe matches layers by name)")


def _check_layer(source: str, layer: CaffeLayer, params: list[torch.nn.Parameter],
                 words: str | None = None) -> list[np.ndarray]:
    """The file layer's blobs checked against the net layer's parameters (Caffe's CHECKs), reshaped where the
    legacy 4-D shape is accepted. ``words`` names the layer in messages (default ``layer 'name'``)."""
    words = words or f"layer {layer.name!r}"
    if len(layer.blobs) != len(params):
        raise CaffeWeightsError(
            f"{source}: incompatible number of blobs for {words}: the net has {len(params)}, the "
            f"weights file has {len(layer.blobs)} (net shapes {[list(p.shape) for p in params]}, file shapes "
            f"{[list(b.shape) for b in layer.blobs]})")
    arrays = []
    for i, (blob, param) in enumerate(zip(layer.blobs, params)):
        expected = tuple(int(d) for d in param.shape)
        legacy = i < len(layer.blob_legacy_dims) and layer.blob_legacy_dims[i]
        if tuple(blob.shape) == expected:
            arrays.append(blob)
        elif legacy and _legacy_shape_matches(expected, tuple(blob.shape)):
            arrays.append(blob.reshape(expected))
        else:
            raise CaffeWeightsError(
                f"{source}: cannot copy blob {i} of {words}: shape mismatch: the net's shape is "
                f"{shape_str(expected)}, the weights file's shape is {shape_str(blob.shape)}"
                f"{' (legacy num/channels/height/width)' if legacy else ''}; to learn this layer's parameters "
                f"from scratch rather than copying them, rename the layer")
    return arrays


def copy_from(net, path_or_model, *, complete: str | None = None) -> CopySummary:
    """Caffe's ``Net::CopyTrainedLayersFrom``: copies the blobs of the file's layers into the net's layers of
    the same name (see the module docstring for the rules). ``path_or_model``: a path, the file's bytes or a
    :class:`CaffeModel`. Raises :class:`CaffeModelFormatError` for an unreadable file (and OSError when it
    cannot be opened), :class:`CaffeWeightsError` for blobs that do not fit the net; the net is left unchanged
    on any error.

    ``complete`` (beyond Caffe, for a resume, whose weights file must be the snapshot of this very net): the
    file must hold every net layer that has blobs, else a CaffeWeightsError names the missing layers and says
    why they are needed (``complete`` is the reason: what the file is for)."""
    model = path_or_model if isinstance(path_or_model, CaffeModel) else read_caffemodel(
        os.fspath(path_or_model) if isinstance(path_or_model, os.PathLike) else path_or_model)
    # Name -> index of the first net layer of that name (Caffe's linear search stops at the first).
    first: dict[str, int] = {}
    for index, name in enumerate(net.layer_names):
        first.setdefault(name, index)
    summary = CopySummary(source=model.source)
    plan: list[tuple[str, list[torch.nn.Parameter], list[np.ndarray]]] = []
    targets: set[int] = set()
    for layer in model.layers:
        index = first.get(layer.name)
        if index is None:
            if layer.name not in summary.ignored:
                log.info("Ignoring source layer %s", layer.name)
                summary.ignored.append(layer.name)
            continue
        target = net.layers[index]
        targets.add(index)
        params = list(target.blobs)
        custom = getattr(target, "custom_copy", None)
        if custom is not None:  # the fork's CustomCopyBlobs: the layer checks and copies its own blobs
            log.info("Copying source layer %s (the layer's own copy)", layer.name)
            plan.append((layer.name, params, custom(model.source, layer)))
            continue
        arrays = _check_layer(model.source, layer, params, _layer_words(layer, index, target))
        log.info("Copying source layer %s", layer.name)
        plan.append((layer.name, params, arrays))
    missing_words = []
    for index, (name, layer) in enumerate(zip(net.layer_names, net.layers)):
        if len(layer.blobs) and index not in targets:
            summary.missing.append(name)
            missing_words.append(name or f"{_net_layer_words(index, layer)} (without a name)")
    if complete is not None and missing_words:
        more = f" and {len(missing_words) - 8} more" if len(missing_words) > 8 else ""
        raise CaffeWeightsError(
            f"{model.source}: has no weights for {len(missing_words)} of the net's layers with parameters "
            f"({', '.join(map(repr, missing_words[:8]))}{more}; the file holds {len(model.layers)} layers); "
            f"{complete}")
    with torch.no_grad():
        for name, params, arrays in plan:
            if callable(arrays):
                arrays()
            else:
                for param, array in zip(params, arrays):
                    param.copy_(torch.from_numpy(np.ascontiguousarray(array)).to(param.dtype))
            if params and name not in summary.copied:
                summary.copied.append(name)
    for words in missing_words:
        log.info("Layer %s is not in %s: it keeps its initialisation", words, model.source)
    return summary


def to_caffe_layers(net) -> list[CaffeLayer]:
    """The net's layers as :class:`CaffeLayer` records (what :func:`save` writes): name, type, bottoms, tops,
    the net's phase and the blobs as float32 arrays, in net order. A layer without a name keeps the name ``""``,
    which the file leaves out as Caffe's ``ToProto`` does (it copies a LayerParameter whose name was never set)."""
    phase = Phase.of(net.phase)
    out = []
    for name, layer in zip(net.layer_names, net.layers):
        blobs = [tensor_to_blob(p.detach()) for p in layer.blobs]
        out.append(CaffeLayer(name=name, type=layer.spec.type, bottoms=list(layer.spec.bottoms),
                              tops=list(layer.spec.tops), blobs=blobs, diffs=[None] * len(blobs), phase=phase,
                              blob_legacy_dims=[False] * len(blobs)))
    return out


def save(net, path) -> None:
    """Caffe's ``Net::ToProto`` + ``WriteProtoToBinaryFile``: writes ``path`` (atomically) as a
    ``.caffemodel`` holding every layer of the net with its blobs as float32 (see :func:`to_caffe_layers`)."""
    write_caffemodel(path, to_caffe_layers(net), name=net.name or None)
    log.info("Wrote %d layers to %s", len(net.layers), os.fspath(path))
