"""CRL's KITTI test script (Pang et al., ICCVW 2017; ``models/crl/test_kitti.m`` of its release) on the CPU:
:class:`CRLScript` feeds CRL's released deploy file exactly as the script does, so that CRL's ``.caffemodel``
gives CRL's outputs without CRL's GPU-only Caffe.

A CRL deploy net (:func:`is_crl_deploy`) feeds four blobs: the images ``img0`` (left) and ``img1`` (right),
``zero`` (one channel) and ``coord_canon`` (two channels), at the file's size (320 × 1792 in
``deploy_kitti.prototxt``); its output ``predict_flow2_s2`` is the second stage's flow, whose negation is the
disparity. Per pair of H × W images (BGR 0 … 255, as the script's ``imread`` and ``[3, 2, 1]`` give them), with
``Ht × Wt`` the net's size and MATLAB's ``round`` (halves away from zero):

1. ``zero`` is set to zeros and ``coord_canon`` to the pixel grid (channel 0 the column x, channel 1 the row y),
   once: the canonical coordinates the Remap layer subtracts the first stage's disparity from;
2. the frame is split into an upper and a lower band of ``Hs = round(Ht · W / Wt)`` rows each (the first and the
   last Hs rows), and each band is resized to Ht × Wt by MATLAB's ``imresize(..., 'nearest')``
   (:func:`imresize_nearest`);
3. the net runs on each band; the band's disparity is ``-predict_flow2_s2``;
4. the two are assembled into ``Ha = round(Wt · H / W)`` rows: with ``Ho = round(Ht - Ha / 2)`` and a transition
   of ``2 T`` rows (T = 6) centred on row ``Ht - Ho``, the upper band above it, the lower one below it, and a
   linear blend (``linspace(1, 0, 2T)`` of the upper) across it;
5. the assembled map is resized to H × W by ``imresize(..., 'nearest')`` and multiplied by ``W / Wt`` (the
   disparity in the frame's pixels).

The script then writes ``uint16(d · 256)`` PNGs, which ``msfnet-caffe infer --kitti-submission`` does for any
method. Frames whose bands cannot overlap as the script assumes (much taller than KITTI's aspect) are refused.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from msfnet_caffe.errors import UsageError, require_file

__all__ = ["CRL_FEEDS", "CRL_OUTPUT", "CRLScript", "TRANSITION", "imresize_nearest", "is_crl_deploy",
           "matlab_round", "nearest_indices"]

# The blobs test_kitti.m sets (net.blobs(...).set_data) and reads, and its transition half-height trans_n.
CRL_FEEDS = ("img0", "img1", "zero", "coord_canon")
CRL_OUTPUT = "predict_flow2_s2"
TRANSITION = 6


def matlab_round(value: float) -> int:
    """MATLAB's ``round``: to the nearest integer, halves away from zero."""
    return int(math.copysign(math.floor(abs(value) + 0.5), value))


def nearest_indices(in_length: int, out_length: int) -> np.ndarray:
    """The 0-based source index of each output index of MATLAB's ``imresize(..., 'nearest')`` along one axis, as
    its ``contributions`` computes it: ``u = x / s + 0.5 (1 - 1 / s)`` for the 1-based output x and scale
    ``s = out / in`` (doubles), the one tap j of the box kernel ``-0.5 <= u - j < 0.5`` (decided on the double
    u, so a tie goes as MATLAB's arithmetic takes it), clamped into the axis (MATLAB's symmetric border)."""
    scale = out_length / in_length
    x = np.arange(1, out_length + 1, dtype=np.float64)
    u = x / scale + 0.5 * (1 - 1 / scale)
    tap = np.floor(u + 0.5)
    tap = np.where(u - tap < -0.5, tap - 1, np.where(u - tap >= 0.5, tap + 1, tap))  # u + 0.5 may round
    return np.clip(tap.astype(np.int64), 1, in_length) - 1


def imresize_nearest(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """MATLAB's ``imresize(array, [height width], 'nearest')`` of an (H, W) or (H, W, C) array (no antialiasing:
    MATLAB uses none for 'nearest')."""
    rows = nearest_indices(array.shape[0], height)
    columns = nearest_indices(array.shape[1], width)
    return array[rows][:, columns]


def _input_tops(message) -> dict[str, tuple[int, ...]]:
    """The tops of a NetParameter's Input layers and their declared shapes."""
    shapes = {}
    for layer in message.get_all("layer"):
        if layer.get("type") != "Input":
            continue
        param = layer.get("input_param")
        declared = param.get_all("shape") if param is not None else []
        for index, top in enumerate(layer.get_all("top")):
            shape = declared[index] if index < len(declared) else (declared[0] if len(declared) == 1 else None)
            shapes[top] = tuple(int(d) for d in shape.get_all("dim")) if shape is not None else ()
    return shapes


def is_crl_deploy(message) -> bool:
    """Whether a NetParameter feeds the blobs CRL's test script sets (:data:`CRL_FEEDS`) through Input layers."""
    return set(CRL_FEEDS) <= set(_input_tops(message))


class CRLScript:
    """CRL's test_kitti.m for one deploy net and weights (see the module docstring); :meth:`predict` gives the
    disparity of a pair of any size."""

    def __init__(self, model: str | os.PathLike, weights: str | os.PathLike | None, *,
                 device: str | torch.device = "cpu", allow_random_weights: bool = False):
        from msfnet_caffe.net import Net, NetError
        from msfnet_caffe.net_io import copy_from
        from msfnet_caffe.proto import parse_file
        from msfnet_caffe.proto.caffe import Phase

        self.model_path = Path(require_file(model, "model"))
        if weights is None and not allow_random_weights:
            raise UsageError(f"{model}: no weights given (CRL's crl.caffemodel)")
        self.device = torch.device(device)
        net = Net(parse_file(self.model_path), Phase.TEST, seed=0)
        fed = dict(net.fed_blobs)
        expected = {"img0": 3, "img1": 3, "zero": 1, "coord_canon": 2}
        wrong = {name: fed.get(name) for name, channels in expected.items()
                 if fed.get(name) is None or len(fed[name]) != 4 or fed[name][:2] != (1, channels)}
        sizes = {tuple(shape[2:]) for shape in fed.values()}
        if wrong or set(fed) != set(expected) or len(sizes) != 1:
            raise NetError(None, f"{model}: CRL's test script feeds img0 and img1 (1 x 3), zero (1 x 1) and coord_canon "
                                 f"(1 x 2), all of one size; this net feeds {fed}")
        if CRL_OUTPUT not in net.outputs:
            raise NetError(None, f"{model}: CRL's test script reads the output '{CRL_OUTPUT}'; this net's outputs are "
                                 f"{net.outputs}")
        (self.height, self.width), = sizes
        if weights is not None:
            copy_from(net, require_file(weights, "weights"))
        self.net = net.to(self.device).eval()
        ys, xs = torch.meshgrid(torch.arange(self.height, dtype=torch.float32),
                                torch.arange(self.width, dtype=torch.float32), indexing="ij")
        self._fixed = {"zero": torch.zeros(1, 1, self.height, self.width, device=self.device),
                       "coord_canon": torch.stack([xs, ys]).unsqueeze(0).to(self.device)}

    def disparity_of_band(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """``-predict_flow2_s2`` of one pair at the net's size ((Ht, Wt, 3) images)."""
        def blob(image: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32))[None]

        with torch.no_grad():
            out = self.net(img0=blob(left).to(self.device), img1=blob(right).to(self.device), **self._fixed)
        flow = out[CRL_OUTPUT]
        if tuple(flow.shape) != (1, 1, self.height, self.width):
            from msfnet_caffe.net import NetError

            raise NetError(None, f"{self.model_path}: '{CRL_OUTPUT}' is {list(flow.shape)}; CRL's script reads a "
                                 f"[1, 1, {self.height}, {self.width}] map")
        return -flow[0, 0].float().cpu().numpy()

    def predict(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (H, W) float32 in pixels for one pair of (H, W, 3) BGR images (test_kitti.m's steps)."""
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3:
            raise UsageError(f"the images must be (H, W, 3) and of one size, got {left.shape} and {right.shape}")
        height, width = left.shape[:2]
        ht, wt, t = self.height, self.width, TRANSITION
        shrink = matlab_round(ht * width / wt)
        assembled = matlab_round(wt * height / width)
        overlap = matlab_round(ht - assembled / 2)
        offset = assembled - ht + overlap
        if not (0 < shrink <= height and ht - overlap - t >= 0 and ht - offset - t >= 0 and offset - t >= 0
                and ht - overlap + t <= assembled):
            raise UsageError(f"CRL's script splits a frame into two overlapping bands of {ht} x {wt}; a "
                             f"{height} x {width} frame does not fit that (its aspect is far from KITTI's)")
        bands = []
        for rows in (slice(0, shrink), slice(height - shrink, height)):
            bands.append(self.disparity_of_band(imresize_nearest(left[rows], ht, wt),
                                                imresize_nearest(right[rows], ht, wt)))
        up, down = bands
        result = np.zeros((assembled, wt), np.float64)  # the script's double array
        middle = ht - overlap
        result[:middle - t] = up[:middle - t]
        result[middle + t:] = down[ht - offset + t:]
        # MATLAB's single .* double is single: the bands are single, so the blend is computed in float32.
        alpha = np.linspace(1, 0, 2 * t)[:, None]
        result[middle - t:middle + t] = (up[middle - t:middle + t] * alpha.astype(np.float32)
                                         + down[ht - offset - t:ht - offset + t] * (1 - alpha).astype(np.float32))
        return (imresize_nearest(result, height, width) * width / wt).astype(np.float32)
