"""Disparity from a stereo pair of any size with a deploy net (``msfnet-caffe infer`` and ``test`` use this).

A deploy net's Input layers fix its size, and MSFNet / DispNetC need heights and widths that are multiples of
64. :class:`DisparityPredictor` therefore pads each pair at the bottom and the right, by repeating the last row
and column, up to the next multiples of 64, runs its one net reshaped to that size (:meth:`Net.reshape`, as a
pycaffe user reshapes the input blobs), and crops the disparity back to the pair's size: the top-left H × W of
the output. A folder of many sizes thus runs in the memory of its largest pair. Padding keeps every pixel's
disparity in the original pixel units, which resampling (DispNet's deploy scales the images to a fixed size and
the disparity by the width ratio) would change by interpolation; ``max_pixels`` resamples only the pairs larger
than it asks, and a new size is first checked against the free memory (:meth:`DisparityPredictor.predict`).

The net's two 3-channel fed blobs are the left and the right image, in the order the prototxt declares them;
its output is the blob ``disp`` (or its only output). CRL's deploy files feed two more blobs and are run the way
CRL's own test script runs them instead (:func:`predictor_for`, :mod:`msfnet_caffe.crl`). Images are (H, W, 3) float32 BGR 0 … 255 as
:func:`msfnet_caffe.data.formats.read_image` gives them (the deploy nets scale them themselves).
"""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from msfnet_caffe.errors import OutOfMemoryError, UsageError, require_file
from msfnet_caffe.runtime.memory import available_bytes, check_enabled, gib, mapped_bytes
from msfnet_caffe.net import Net, NetError
from msfnet_caffe.net_io import copy_from
from msfnet_caffe.proto import parse_file
from msfnet_caffe.proto.caffe import Phase

__all__ = ["DisparityPredictor", "padded_size", "predictor_for"]

log = logging.getLogger("msfnet_caffe.inference")

MULTIPLE = 64


def padded_size(height: int, width: int, multiple: int = MULTIPLE) -> tuple[int, int]:
    """The smallest (H', W') >= (H, W) with both multiples of ``multiple``."""
    return -(-height // multiple) * multiple, -(-width // multiple) * multiple


def _scaled(height: int, width: int, max_pixels: int | None) -> tuple[int, int]:
    """``height`` x ``width`` scaled down, the aspect kept, to at most ``max_pixels`` pixels (None: as it is)."""
    if max_pixels is None or height * width <= max_pixels:
        return height, width
    factor = math.sqrt(max_pixels / (height * width))
    return max(1, int(height * factor)), max(1, int(width * factor))


def predictor_for(model: str | os.PathLike, weights: str | os.PathLike | None, *, device: str | torch.device = "cpu",
                  allow_random_weights: bool = False, max_pixels: int | None = None, extra_bytes_per_pixel: int = 0):
    """The predictor of a deploy file: CRL's test script (:class:`msfnet_caffe.crl.CRLScript`) for a file that
    feeds the blobs that script sets (``img0``, ``img1``, ``zero``, ``coord_canon``), else a
    :class:`DisparityPredictor` (``max_pixels``, ``extra_bytes_per_pixel``: see there). Both have
    ``predict(left, right)``."""
    from msfnet_caffe.crl import CRLScript, is_crl_deploy

    if is_crl_deploy(parse_file(require_file(model, "model"))):
        if max_pixels is not None:
            raise UsageError(f"{model}: CRL's test script runs every frame at the net's own size; --max-pixels does "
                             f"not apply to it")
        return CRLScript(model, weights, device=device, allow_random_weights=allow_random_weights)
    return DisparityPredictor(model, weights, device=device, allow_random_weights=allow_random_weights,
                              max_pixels=max_pixels, extra_bytes_per_pixel=extra_bytes_per_pixel)


class DisparityPredictor:
    """Runs a deploy net with given weights on stereo pairs of any size (see the module docstring)."""

    def __init__(self, model: str | os.PathLike, weights: str | os.PathLike | None, *,
                 device: str | torch.device = "cpu", allow_random_weights: bool = False, max_pixels: int | None = None,
                 check_memory: bool | None = None, extra_bytes_per_pixel: int = 0):
        if max_pixels is not None and max_pixels < 1:
            raise UsageError(f"max_pixels must be at least 1, got {max_pixels}")
        # A pair of more pixels runs resized to at most this many (see predict); None: every pair at its size.
        self.max_pixels = max_pixels
        # Compare each new size's memory estimate with the free memory before running it (see predict); None:
        # as MSFNET_CAFFE_MEMORY_CHECK says (msfnet_caffe.runtime.memory.check_enabled).
        self.check_memory = check_enabled() if check_memory is None else check_memory
        # What the caller needs per pixel of a pair after its forward, while the net's memory is still mapped
        # (infer's files: msfnet_caffe.cli.predict.NetMethod), counted in the check.
        self.extra_bytes_per_pixel = extra_bytes_per_pixel
        # The size the last pair ran at when it was resized for max_pixels (None: at its own size).
        self.last_run_size: tuple[int, int] | None = None
        self.model_path = Path(require_file(model, "model"))
        if weights is None and not allow_random_weights:
            raise UsageError(f"{model}: no weights given (a .caffemodel); an untrained net predicts nothing useful")
        self.weights = None if weights is None else Path(require_file(weights, "weights"))
        self.device = torch.device(device)
        net = Net(parse_file(self.model_path), Phase.TEST, seed=0)
        images = [name for name, shape in net.fed_blobs.items() if len(shape) == 4 and shape[1] == 3]
        if len(images) != 2 or len(net.fed_blobs) != 2:
            raise NetError(None, f"{model}: a deploy net needs exactly two fed 3-channel image blobs (left, right), "
                                 f"this one feeds {dict(net.fed_blobs)}")
        self.left_blob, self.right_blob = images
        outputs = net.outputs
        self.output_blob = "disp" if "disp" in outputs else (outputs[0] if len(outputs) == 1 else None)
        if self.output_blob is None:
            raise NetError(None, f"{model}: no output blob 'disp' and {len(outputs)} outputs {outputs}")
        if self.weights is not None:
            copy_from(net, self.weights)
        self.net = net.to(self.device).eval()

    def net_for(self, height: int, width: int) -> Net:
        """The net, reshaped for a padded size when its inputs have another (its parameters stay as loaded)."""
        shape = (1, 3, height, width)
        if self.net.fed_blobs[self.left_blob] != shape or self.net.fed_blobs[self.right_blob] != shape:
            self.net.reshape(**{self.left_blob: shape, self.right_blob: shape})
        return self.net

    def forward_bytes(self, height: int, width: int) -> int:
        """The estimated peak bytes of the net's forward on a pair padded to ``height`` x ``width`` (beyond its
        weights)."""
        shape = (1, 3, height, width)
        return self.net.memory_estimate(**{self.left_blob: shape, self.right_blob: shape}).forward

    def pair_bytes(self, height: int, width: int, run: tuple[int, int] | None = None) -> int:
        """What predicting a pair of ``height`` x ``width`` takes from the machine beside the images already read,
        run at ``run`` (default :meth:`run_size`): the forward's estimate there, padded (:meth:`forward_bytes`), as
        the allocator maps it (:func:`msfnet_caffe.runtime.memory.mapped_bytes`), the float32 copies of the pair it
        makes on the way (the resized pair, the padded one) and the caller's ``extra_bytes_per_pixel``."""
        run = self.run_size(height, width) if run is None else run
        padded = padded_size(*run)
        copies = 2 * 3 * 4 * ((run[0] * run[1] if run != (height, width) else 0) + padded[0] * padded[1])
        extra = self.extra_bytes_per_pixel * height * width
        return mapped_bytes(self.forward_bytes(*padded), self.device) + copies + extra

    def _require_fits(self, height: int, width: int) -> None:
        """An OutOfMemoryError, before any work, when the forward on a pair of ``height`` x ``width`` (at its run
        size, padded) would not fit in the free memory (the Net's estimate from the shapes,
        :meth:`Net.memory_estimate`); it names ``max_pixels`` and the largest value that leaves a tenth of the
        free memory spare (the estimate is within about 6 % of the real peak, and the free memory moves)."""
        available, source = available_bytes(self.device)
        run = self.run_size(height, width)
        padded = padded_size(*run)
        need = self.pair_bytes(height, width)
        if available is None or need <= available:
            return
        budget = available * 0.9
        low, high = 1, height * width  # the largest max_pixels whose pair fits the budget
        while low < high:
            middle = (low + high + 1) // 2
            fits = self.pair_bytes(height, width, _scaled(height, width, middle)) <= budget
            low, high = (middle, high) if fits else (low, middle - 1)
        at = f"run at {run[0]} x {run[1]}, " if run != (height, width) else ""
        fits = self.pair_bytes(height, width, _scaled(height, width, low)) <= budget
        remedy = (f"run it resized with --max-pixels {low} (DisparityPredictor's max_pixels; the largest that leaves "
                  f"a tenth of that spare), or where more memory is free" if fits else
                  "its outputs alone do not fit at any size: run it where more memory is free")
        raise OutOfMemoryError(f"{self.model_path.name}: a {height} x {width} pair ({at}padded to {padded[0]} x "
                               f"{padded[1]}) needs about {gib(need)} (the net's forward, the pair's copies and "
                               f"outputs), and {gib(available)} is free ({source}): {remedy}")

    def run_size(self, height: int, width: int) -> tuple[int, int]:
        """The size a pair of ``height`` x ``width`` runs at: its own, or scaled down (the aspect kept) to at most
        ``max_pixels`` pixels."""
        return _scaled(height, width, self.max_pixels)

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (H, W) float32 in pixels for one pair of (H, W, 3) images of the same size: at its own size,
        or resized for ``max_pixels``. With ``check_memory``, a size the net has not yet run at is first compared
        with the free memory (an OutOfMemoryError before any work; see :meth:`pair_bytes`)."""
        for name, image in (("left", left), ("right", right)):
            if image.ndim != 3 or image.shape[2] != 3:
                raise UsageError(f"the {name} image must be (H, W, 3), got shape {tuple(image.shape)}")
        if left.shape != right.shape:
            raise UsageError(f"left and right images differ in size: {left.shape[1]}x{left.shape[0]} and "
                             f"{right.shape[1]}x{right.shape[0]}")
        height, width = left.shape[:2]
        run_height, run_width = self.run_size(height, width)
        if self.check_memory and self.net.fed_blobs[self.left_blob][2:] != padded_size(run_height, run_width):
            self._require_fits(height, width)
        if (run_height, run_width) == (height, width):
            self.last_run_size = None
            return self._predict_padded(left, right)
        # As the fork's demo scales its pair to the net's size: the images resized (INTER_AREA, which averages
        # the pixels a downscale merges), the disparity resized back and its values scaled by the width ratio.
        if self.last_run_size != (run_height, run_width):
            log.warning("a %d x %d pair runs resized to %d x %d (max_pixels %d); its disparity is resized back and "
                        "scaled by %.4g", height, width, run_height, run_width, self.max_pixels, width / run_width)
        self.last_run_size = (run_height, run_width)
        small = [cv2.resize(np.asarray(image, dtype=np.float32), (run_width, run_height), interpolation=cv2.INTER_AREA)
                 for image in (left, right)]
        disparity = self._predict_padded(*small)
        return (cv2.resize(disparity, (width, height), interpolation=cv2.INTER_LINEAR)
                * np.float32(width / run_width)).astype(np.float32)

    def _predict_padded(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The net's disparity for a pair at its own size: padded to multiples of 64, cropped back."""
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
