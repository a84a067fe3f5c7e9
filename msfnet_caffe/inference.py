"""Disparity from a stereo pair of any size with a deploy net (``msfnet-caffe infer`` and ``test`` use this).

A deploy net's Input layers fix its size, and MSFNet / DispNetC need heights and widths that are multiples of
64. :class:`DisparityPredictor` therefore pads each pair at the bottom and the right, by repeating the last row
and column, up to the next multiples of 64, runs a net built for that size (nets are built once per padded
size and share one set of weights), and crops the disparity back to the pair's size: the top-left H × W of
the output. Padding keeps every pixel's disparity in the original pixel units, which resampling (DispNet's
deploy scales the images to a fixed size and the disparity by the width ratio) would change by interpolation.

The net's two 3-channel fed blobs are the left and the right image, in the order the prototxt declares them;
its output is the blob ``disp`` (or its only output). CRL's deploy files feed two more blobs and are run the way
CRL's own test script runs them instead (:func:`predictor_for`, :mod:`msfnet_caffe.crl`). Images are (H, W, 3) float32 BGR 0 … 255 as
:func:`msfnet_caffe.data.formats.read_image` gives them (the deploy nets scale them themselves).
"""
from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import torch

from msfnet_caffe.errors import UsageError, require_file
from msfnet_caffe.layers.registry import layer_class, registered_types
from msfnet_caffe.net import Net, NetError
from msfnet_caffe.net_io import copy_from
from msfnet_caffe.proto import Message, parse_file
from msfnet_caffe.proto.caffe import Phase

__all__ = ["DisparityPredictor", "padded_size", "predictor_for", "with_input_shapes"]

MULTIPLE = 64


def padded_size(height: int, width: int, multiple: int = MULTIPLE) -> tuple[int, int]:
    """The smallest (H', W') >= (H, W) with both multiples of ``multiple``."""
    return -(-height // multiple) * multiple, -(-width // multiple) * multiple


def with_input_shapes(message: Message, shapes: dict[str, tuple[int, ...]]) -> Message:
    """A copy of a NetParameter whose Input layers declare the given top shapes (Caffe's ``net.blobs[b]
    .reshape(...)`` done on the definition; every other field keeps its file location). Every name in
    ``shapes`` must be the top of an Input layer with one ``shape`` per top."""
    message = copy.deepcopy(message)
    found = set()
    known = registered_types()
    for layer in message.get_all("layer"):
        type_name = layer.get("type")
        if type_name in known:  # the layer's class says how its tops are resized (Input: its shapes)
            found |= layer_class(type_name, layer.get("name"), layer.location).resize_tops(layer, shapes)
    missing = sorted(set(shapes) - found)
    if missing:
        raise NetError(None, f"{message.filename}: no Input layer has the top(s) {', '.join(missing)}")
    return message


def predictor_for(model: str | os.PathLike, weights: str | os.PathLike | None, *, device: str | torch.device = "cpu",
                  allow_random_weights: bool = False):
    """The predictor of a deploy file: CRL's test script (:class:`msfnet_caffe.crl.CRLScript`) for a file that
    feeds the blobs that script sets (``img0``, ``img1``, ``zero``, ``coord_canon``), else a
    :class:`DisparityPredictor`. Both have ``predict(left, right)``."""
    from msfnet_caffe.crl import CRLScript, is_crl_deploy

    kind = CRLScript if is_crl_deploy(parse_file(require_file(model, "model"))) else DisparityPredictor
    return kind(model, weights, device=device, allow_random_weights=allow_random_weights)


class DisparityPredictor:
    """Runs a deploy net with given weights on stereo pairs of any size (see the module docstring)."""

    def __init__(self, model: str | os.PathLike, weights: str | os.PathLike | None, *,
                 device: str | torch.device = "cpu", allow_random_weights: bool = False):
        self.model_path = Path(require_file(model, "model"))
        if weights is None and not allow_random_weights:
            raise UsageError(f"{model}: no weights given (a .caffemodel); an untrained net predicts nothing useful")
        self.weights = None if weights is None else Path(require_file(weights, "weights"))
        self.device = torch.device(device)
        self.message = parse_file(self.model_path)
        self._nets: dict[tuple[int, int], Net] = {}
        template = Net(self.message, Phase.TEST, seed=0)
        images = [name for name, shape in template.fed_blobs.items() if len(shape) == 4 and shape[1] == 3]
        if len(images) != 2 or len(template.fed_blobs) != 2:
            raise NetError(None, f"{model}: a deploy net needs exactly two fed 3-channel image blobs (left, right), "
                                 f"this one feeds {dict(template.fed_blobs)}")
        self.left_blob, self.right_blob = images
        outputs = template.outputs
        self.output_blob = "disp" if "disp" in outputs else (outputs[0] if len(outputs) == 1 else None)
        if self.output_blob is None:
            raise NetError(None, f"{model}: no output blob 'disp' and {len(outputs)} outputs {outputs}")
        if self.weights is not None:
            copy_from(template, self.weights)
        self._weights_source = template
        template_size = template.fed_blobs[self.left_blob][2:]
        self._nets[tuple(template_size)] = template.to(self.device).eval()

    def net_for(self, height: int, width: int) -> Net:
        """The net for a padded size (built on first use; its parameters are the loaded ones)."""
        key = (height, width)
        if key not in self._nets:
            shapes = {blob: (1, 3, height, width) for blob in (self.left_blob, self.right_blob)}
            net = Net(with_input_shapes(self.message, shapes), Phase.TEST, seed=0)
            source = self._weights_source
            # Both nets come from the same definition, so layer i is layer i (names can be "" and repeat).
            for layer, source_layer in zip(net.layers, source.layers):
                for target, value in zip(layer.blobs, source_layer.blobs):
                    target.data = value.data  # the same storage: one copy of the weights for every size
            self._nets[key] = net.to(self.device).eval()
        return self._nets[key]

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (H, W) float32 in pixels for one pair of (H, W, 3) images of the same size."""
        for name, image in (("left", left), ("right", right)):
            if image.ndim != 3 or image.shape[2] != 3:
                raise UsageError(f"the {name} image must be (H, W, 3), got shape {tuple(image.shape)}")
        if left.shape != right.shape:
            raise UsageError(f"left and right images differ in size: {left.shape[1]}x{left.shape[0]} and "
                             f"{right.shape[1]}x{right.shape[0]}")
        height, width = left.shape[:2]
        padded = padded_size(height, width)
        net = self.net_for(*padded)

        def blob(image):
            array = np.pad(np.asarray(image, dtype=np.float32),
                           ((0, padded[0] - height), (0, padded[1] - width), (0, 0)), mode="edge")
            return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1)))[None].to(self.device)

        with torch.no_grad():
            out = net(**{self.left_blob: blob(left), self.right_blob: blob(right)})[self.output_blob]
        if out.dim() != 4 or tuple(out.shape[:2]) != (1, 1) or tuple(out.shape[2:]) != padded:
            # Cropping a lower-resolution or multi-channel output would silently give a wrong map.
            raise NetError(None, f"{self.model_path}: output blob '{self.output_blob}' is {list(out.shape)} for "
                                 f"inputs of {padded[0]}x{padded[1]}; a disparity predictor needs [1, 1, {padded[0]}, "
                                 f"{padded[1]}] (full resolution, one channel)")
        return out[0, 0, :height, :width].float().cpu().numpy()
