"""The FlowNet/DispNet Caffe fork's ``PFMWriter`` layer (``pfmwriter_layer.cpp``): writes its bottom as PFM
files, one per batch item and forward pass.

WriterParameter as the fork's caffe.proto declares it (in :mod:`msfnet_caffe.proto.caffe_layers`)::

    optional string file = 1 [default = ""];
    optional string folder = 2 [default = ""];
    optional string prefix = 3 [default = ""];
    optional string suffix = 4 [default = ""];
    optional bool normalize = 5 [default = false];
    optional float scale = 6 [default = 1];
"""
from __future__ import annotations

import logging
import os

import numpy as np
import torch

from msfnet_caffe.files.atomic import write_atomically
from msfnet_caffe.proto.caffe_layers import WRITER_PARAMETER

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["PFMWriterLayer", "WRITER_PARAMETER", "pfm_bytes", "pfm_file_name"]

log = logging.getLogger("msfnet_caffe.layers.pfm_writer")

def pfm_file_name(folder: str, prefix: str, suffix: str, iteration: int, item: int, num: int,
                  extension: str = ".pfm", *, number_single_items: bool = True) -> str:
    """The fork's name: ``folder/prefix%07d suffix.pfm`` of the net's iteration, with ``(%03d)`` of the batch
    item after the number when the batch has more than one (FloatWriter's: ``.float3``). Without
    ``number_single_items`` (iResNet's Caffe) a batch of one is ``folder/prefix suffix.pfm``, with no number."""
    if num == 1 and not number_single_items:
        return f"{folder}/{prefix}{suffix}{extension}"
    number = f"{iteration:07d}" + (f"({item:03d})" if num > 1 else "")
    return f"{folder}/{prefix}{number}{suffix}{extension}"


def pfm_bytes(planes: np.ndarray) -> bytes:
    """One (C, H, W) item as the fork writes it (CImg's ``save_pfm`` of the negated values): ``Pf`` for one
    channel, else ``PF`` with channels 0, 1, 2 (a missing one as 0); scale ``1.0`` (big-endian float32), rows
    from the bottom up."""
    planes = -np.asarray(planes, dtype=np.float32)
    channels, height, width = planes.shape
    if channels == 1:
        image, kind = planes[0], "f"
    else:
        image = np.zeros((height, width, 3), dtype=np.float32)
        for c in range(min(channels, 3)):
            image[:, :, c] = planes[c]
        kind = "F"
    header = f"P{kind}\n{width} {height}\n1.0\n".encode()
    return header + np.ascontiguousarray(image[::-1], dtype=">f4").tobytes()


@register_layer
class PFMWriterLayer(Layer):
    """``PFMWriter``: one bottom (N, C, H, W), no tops; each forward writes every item n of the batch to
    :func:`pfm_file_name` (or to ``file`` for every item when it is set), with the values negated, as the fork
    (it negates because DispNet's disparities are x offsets, negative for a left-to-right disparity).
    ``scale`` and ``normalize`` are not used, as in the fork.

    The number in the name is the net's iteration: the fork's ``caffe test`` sets it to the forward pass's index
    (0, 1, ...). Here the layer counts its forward passes (:attr:`iteration`, starting at 0), which gives the same
    numbers; :meth:`set_iter` sets it as the fork's ``Net::set_iter``.

    iResNet's Caffe names a batch of one without the number (``folder/prefix suffix.pfm``, what its
    ``test_rob.py`` reads back): :attr:`number_single_items` False (the deploy command's ``iresnet-rob`` script
    sets it).

    The folder is created when missing (the fork runs ``mkdir -p``); each file is written atomically. A folder
    that cannot be created or written is one LayerError naming the file and the layer. An empty ``folder``
    without ``file`` is refused (the fork would write to the file system's root).
    """

    type_name = "PFMWriter"
    extension = ".pfm"  # the file names' and, through file_bytes, the content's format (FloatWriter: .float3)
    param_field = "writer_param"
    param_schema = WRITER_PARAMETER
    written_paths = {"writer_param": ("folder", "file")}
    exact_bottoms = 1
    exact_tops = 0
    draw_colour = "#ffcc99"

    def __init__(self, spec):
        super().__init__(spec)
        self.iteration = 0
        self.written: list[str] = []
        self.number_single_items = True  # the fork's naming; iResNet's Caffe: False

    @staticmethod
    def file_bytes(planes: np.ndarray) -> bytes:
        return pfm_bytes(planes)

    def set_iter(self, iteration: int) -> None:
        self.iteration = int(iteration)

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        if not p.file and not p.folder:
            raise self.error("writer_param needs folder (or file): with neither the fork writes to '/'",
                             self.param_location("folder"))

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        if len(bottom_shapes[0]) != 4:
            raise self.error(f"takes a 4-D bottom (N, C, H, W), got {shape_str(bottom_shapes[0])}")
        return []

    def forward(self, x: torch.Tensor) -> tuple[()]:
        p = self.params
        data = x.detach().to("cpu", torch.float32).numpy()
        num = data.shape[0]
        self.written = []
        for n in range(num):
            path = p.file or pfm_file_name(p.folder, p.prefix, p.suffix, self.iteration, n, num, self.extension,
                                           number_single_items=self.number_single_items)
            where = self.param_location("file" if p.file else "folder")
            try:
                os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
                write_atomically(path, self.file_bytes(data[n]))
            except OSError as error:
                raise self.error(f"cannot write {path}: {error.strerror or error}", where) from None
            log.info("Saving %s", path)
            self.written.append(path)
        self.iteration += 1
        return ()

    def describe(self) -> list[str]:
        p = self.params
        return [f"file: {p.file}"] if p.file else [f"folder: {p.folder}", f"prefix: {p.prefix}"]
