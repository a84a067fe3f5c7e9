"""The FlowNet/DispNet Caffe fork's ``DataAugmentation`` layer (``data_augmentation_layer.cpp`` / ``.cu``,
``augmentation_layer_base.cpp``): its deploy path, the crop and the mean subtraction, with the mean blobs it keeps
in a ``.caffemodel``. Its training path (random spatial, chromatic and effect augmentation) is refused.

AugmentationParameter as the fork's caffe.proto declares it (in :mod:`msfnet_caffe.proto.caffe_layers`)::

    optional uint32 crop_width = 33 [default = 0];
    optional uint32 crop_height = 34 [default = 0];
    optional string write_augmented = 2 [default = ""];
    optional float max_multiplier = 3 [default = 255.];
    optional bool augment_during_test = 4 [default = false];
    optional uint32 recompute_mean = 5 [default = 0];
    optional string write_mean = 6 [default = ""];
    optional bool mean_per_pixel = 7 [default = true];
    repeated float mean = 18;
    optional string mode = 8 [default = "add"];
    optional uint32 bottomwidth = 80 [default = 0];
    optional uint32 bottomheight = 81 [default = 0];
    optional uint32 num = 82 [default = 0];
    repeated float chromatic_eigvec = 83;
    optional RandomGeneratorParameter mirror = 10; ... translate 11, rotate 12, zoom 13, squeeze 14,
        translate_x 15, translate_y 16, gamma 35, brightness 36, contrast 37, color 38, lmult_pow 20,
        lmult_mult 21, lmult_add 22, sat_pow 23, sat_mult 24, sat_add 25, col_pow 26, col_mult 27, col_add 28,
        ladd_pow 29, ladd_mult 30, ladd_add 31, col_rotate 32, fog_amount 100, fog_size 101,
        motion_blur_angle 102, motion_blur_size 103, shadow_angle 104, shadow_distance 105,
        shadow_strength 106, noise 107
    message RandomGeneratorParameter {
      optional string rand_type = 1 [default = "uniform"]; optional bool exp = 2 [default = false];
      optional float mean = 4 [default = 0.]; optional float spread = 5 [default = 0.];
      optional float prob = 6 [default = 1.]; optional bool apply_schedule = 7 [default = true];
      optional bool discretize = 8 [default = false]; optional float multiplier = 9 [default = 1.];
    }
"""
from __future__ import annotations

import logging

import numpy as np
import torch

from msfnet_caffe.files.caffemodel import CaffeLayer, CaffeWeightsError
from msfnet_caffe.proto.caffe import Phase
from msfnet_caffe.proto.caffe_layers import AUGMENTATION_PARAMETER, RANDOM_GENERATOR_PARAMETER

from .base import Layer, Shape, shape_str
from .registry import register_layer

__all__ = ["AUGMENTATION_PARAMETER", "RANDOM_GENERATOR_PARAMETER", "DataAugmentationLayer", "RANDOM_FIELDS"]

log = logging.getLogger("msfnet_caffe.layers.data_augmentation")

# The random augmentations, in the groups the fork's Forward_gpu tests (spatial, chromatic, effect, eigen).
RANDOM_FIELDS = (
    "mirror", "translate", "rotate", "zoom", "squeeze", "translate_x", "translate_y",
    "gamma", "brightness", "contrast", "color",
    "fog_amount", "fog_size", "motion_blur_angle", "motion_blur_size", "shadow_angle", "shadow_distance",
    "shadow_strength", "noise",
    "lmult_pow", "lmult_mult", "lmult_add", "sat_pow", "sat_mult", "sat_add", "col_pow", "col_mult", "col_add",
    "ladd_pow", "ladd_mult", "ladd_add", "col_rotate",
)

_F32 = np.float32


@register_layer
class DataAugmentationLayer(Layer):
    """``DataAugmentation``: one bottom (N, C, H, W), one top (N, C, crop_height, crop_width); the crop when
    both crop sizes are set, else (H, W).

    Forward, as the fork's ``Forward_gpu`` runs without random augmentation:

    - the iteration counter (blob 0) is incremented;
    - with the crop set, each top pixel (x, y) samples the bottom at ``x + W/2 - crop_width/2``,
      ``y + H/2 - crop_height/2`` (float32), clamped to ``[0, W - 1.05]`` and ``[0, H - 1.05]``, bilinearly from
      its 4 neighbours: the centred crop, with the fork's clamp (its last column and row are 0.05 / 0.95 blends
      even when nothing is cropped); without a crop the bottom is copied;
    - ``recompute_mean > 0``: while the counter is at most ``recompute_mean`` the per-pixel mean (blob 1,
      (1, C, crop_height, crop_width)) becomes the running mean of the batches seen, and the per-channel mean
      (blob 2, (1, C, 1, 1)) its spatial average; then the per-pixel mean (``mean_per_pixel``) or the
      per-channel mean is subtracted. Else with three ``mean`` values and ``mean_per_pixel: false`` those are
      subtracted per channel; else nothing.

    Blobs: 3 with ``recompute_mean`` (counter, per-pixel mean, per-channel mean), else the counter alone; they
    are not learnt. Loading weights follows the fork's ``adjust_blobs`` (its custom copy, see
    :meth:`custom_copy`), not the generic shape check.

    Refused: random augmentation (any of :data:`RANDOM_FIELDS`) where the fork would draw it (TRAIN, or TEST with
    ``augment_during_test``, with the crop set), and a second bottom or top (the augmentation coefficients).
    """

    type_name = "DataAugmentation"
    param_field = "augmentation_param"
    param_schema = AUGMENTATION_PARAMETER
    min_bottoms = 1
    max_bottoms = 2
    min_tops = 1
    max_tops = 2

    def __init__(self, spec):
        super().__init__(spec)
        self._crop: tuple[int, int] | None = None

    @property
    def crops(self) -> bool:
        p = self.params
        return p.is_set("crop_width") and p.is_set("crop_height")

    def layer_setup(self, bottom_shapes: list[Shape], generator: torch.Generator | None) -> None:
        p = self.params
        if len(self.spec.bottoms) > 1:
            raise self.error("a second bottom (augmentation coefficients from another DataAugmentation layer) is "
                             "not supported", self.spec.layer.location_of("bottom"))
        if len(self.spec.tops) > 1:
            raise self.error("a second top (the augmentation coefficients) is not supported",
                             self.spec.layer.location_of("top"))
        if self.crops and (self.spec.phase == Phase.TRAIN or p.augment_during_test):
            for name in RANDOM_FIELDS:
                if p.is_set(name):
                    when = "in TRAIN" if self.spec.phase == Phase.TRAIN else "with augment_during_test in TEST"
                    raise self.error(f"random augmentation ({name}) is not supported: only the deploy path (crop "
                                     f"and mean subtraction) is; the fork would draw it {when}",
                                     p.location_of(name))
        self._crop = (p.crop_height, p.crop_width) if self.crops else None
        self._check_bottom(bottom_shapes[0])
        num, channels, height, width = bottom_shapes[0]
        out_h, out_w = self._crop or (height, width)
        if p.recompute_mean == 0 and len(p.mean) not in (0, 3):
            log.warning("layer %s: mean has %d values; the fork subtracts it only with 3", self.spec.name,
                        len(p.mean))
        zeros = None  # constant 0: the fork's fresh blobs (and Reshape sets the counter to 0)
        self.add_blob((1, 1, 1, 1), zeros, generator)
        if p.recompute_mean > 0:
            self.add_blob((1, channels, out_h, out_w), zeros, generator)
            self.add_blob((1, channels, 1, 1), zeros, generator)
        for blob in self.blobs:
            blob.requires_grad_(False)

    def _check_bottom(self, shape: Shape) -> None:
        if len(shape) != 4:
            raise self.error(f"takes a 4-D bottom (N, C, H, W), got {shape_str(shape)}")
        if self._crop is not None and (self._crop[0] > shape[2] or self._crop[1] > shape[3]):
            raise self.error(f"crop {self._crop[0]} x {self._crop[1]} (height x width) is larger than the bottom "
                             f"{shape_str(shape)}", self.param_location("crop_width"))

    def top_shapes(self, bottom_shapes: list[Shape]) -> list[Shape]:
        self._check_bottom(bottom_shapes[0])
        num, channels, height, width = bottom_shapes[0]
        out_h, out_w = self._crop or (height, width)
        if len(self.blobs) > 1 and tuple(self.blobs[1].shape[1:]) != (channels, out_h, out_w):
            # The recomputed mean is a blob of the set-up size: another size would need another blob.
            raise self.error(f"with recompute_mean the mean blob is {shape_str(tuple(self.blobs[1].shape))}, made for "
                             f"the bottom it was set up with; {shape_str(bottom_shapes[0])} does not match it",
                             self.param_location("recompute_mean"))
        return [(num, channels, out_h, out_w)]

    # --- forward ---------------------------------------------------------------------------------------------

    def _crop_sample(self, x: torch.Tensor) -> torch.Tensor:
        """The fork's SpatialAugmentation kernel for an identity transform: the centred crop, sampled bilinearly
        at float32 positions clamped to [0, size - 1.05]."""
        _, _, height, width = x.shape
        out_h, out_w = self._crop

        def axis(out: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
            offset = _F32(-0.5) * _F32(out) + _F32(0.5) * _F32(size)  # t4 / t5 after the two leftMultiply
            pos = np.arange(out, dtype=_F32) + offset
            pos = np.clip(pos, _F32(0), _F32(size) - _F32(1.05)).astype(_F32)
            low = np.floor(pos).astype(np.int64)
            return torch.from_numpy(low), torch.from_numpy((pos - low.astype(_F32)).astype(_F32))

        (y0, yd), (x0, xd) = axis(out_h, height), axis(out_w, width)
        device = x.device
        y0, yd, x0, xd = y0.to(device), yd.to(device, x.dtype), x0.to(device), xd.to(device, x.dtype)
        rows0, rows1 = x[:, :, y0], x[:, :, y0 + 1]
        tl, tr = rows0[:, :, :, x0], rows0[:, :, :, x0 + 1]
        bl, br = rows1[:, :, :, x0], rows1[:, :, :, x0 + 1]
        xd, yd = xd.view(1, 1, 1, -1), yd.view(1, 1, -1, 1)
        one = torch.ones((), dtype=x.dtype, device=device)
        # The kernel's sum, term by term in its order.
        return ((one - xd) * (one - yd) * tl + xd * yd * br) + (one - xd) * yd * bl + xd * (one - yd) * tr

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        p = self.params
        with torch.no_grad():
            counter = self.blobs[0]
            counter.fill_(float(int(counter.reshape(-1)[0].item()) + 1))
            num_iter = int(counter.reshape(-1)[0].item())
        top = self._crop_sample(x) if self._crop is not None else x
        num, channels, height, width = top.shape
        if p.recompute_mean > 0:
            pixel_mean, channel_mean = self.blobs[1], self.blobs[2]
            if num_iter <= p.recompute_mean:
                with torch.no_grad():
                    batch = top.detach().to(pixel_mean.dtype)
                    updated = pixel_mean[0] * float(num_iter - 1)
                    for n in range(num):
                        updated = updated + batch[n] * (1.0 / num)
                    updated = updated * (1.0 / num_iter)
                    pixel_mean.copy_(updated.unsqueeze(0))
                    channel_mean.copy_(updated.mean(dim=(1, 2)).view(1, channels, 1, 1))
            mean = pixel_mean if p.mean_per_pixel else channel_mean
            top = top - mean.detach().to(top.dtype)
        elif len(p.mean) == 3 and not p.mean_per_pixel:
            mean = torch.tensor(list(p.mean), dtype=top.dtype, device=top.device).view(1, 3, 1, 1)
            top = top - mean
        return (top,)

    # --- weights -------------------------------------------------------------------------------------------------

    def custom_copy(self, source: str, layer: CaffeLayer):
        """The fork's ``adjust_blobs`` (its ``CustomCopyBlobs``), checked now and applied by the returned
        function: with ``recompute_mean > 0`` and at least 2 blobs in the file, the counter is copied, and the
        per-channel mean (``mean_per_pixel: false``), or the per-pixel mean (same size; another size: the
        per-channel mean is its spatial average and the per-pixel mean that, everywhere). Otherwise nothing is
        copied. A mean blob whose channels (or shape) do not fit is a CaffeWeightsError naming the file, the layer
        and both shapes."""
        p = self.params
        blobs = layer.blobs
        if p.recompute_mean == 0 or len(blobs) < 2:
            log.info("Data augmentation layer %s: no blobs to copy", self.spec.name)
            return lambda: None
        pixel, channel = self.blobs[1], self.blobs[2]
        channels = pixel.shape[1]

        def fail(index: int, expected: str) -> CaffeWeightsError:
            found = blobs[index].shape if index < len(blobs) else None
            return CaffeWeightsError(
                f"{source}: cannot copy the mean blobs of DataAugmentation layer {layer.name!r}: blob {index} "
                f"should be {expected}, the weights file's shape is "
                f"{shape_str(found) if found is not None else 'absent'}")

        if blobs[0].size < 1:
            raise fail(0, "the iteration counter (1 1 1 1)")
        source_pixel = blobs[1]
        if source_pixel.ndim != 4 or source_pixel.shape[0] != 1 or source_pixel.shape[1] != channels:
            raise fail(1, f"a per-pixel mean of {channels} channels (1 {channels} H W); the net's is "
                          f"{shape_str(tuple(pixel.shape))}")
        if not p.mean_per_pixel and (len(blobs) < 3 or blobs[2].size != channels):
            raise fail(2, f"a per-channel mean of {channels} values; the net's is {shape_str(tuple(channel.shape))}")
        counter_value = float(np.asarray(blobs[0]).reshape(-1)[0])
        channel_values = np.asarray(blobs[2], dtype=np.float32).reshape(-1).copy() if not p.mean_per_pixel else None
        pixel_values = np.asarray(source_pixel, dtype=np.float32)

        def apply() -> None:
            with torch.no_grad():
                self.blobs[0].fill_(counter_value)
                if channel_values is not None:
                    channel.copy_(torch.from_numpy(channel_values).view_as(channel).to(channel.dtype))
                    return
                source_mean = torch.from_numpy(pixel_values[0])
                per_channel = source_mean.mean(dim=(1, 2))
                channel.copy_(per_channel.view_as(channel).to(channel.dtype))
                if tuple(source_pixel.shape[2:]) == tuple(pixel.shape[2:]):
                    pixel.copy_(torch.from_numpy(pixel_values).to(pixel.dtype))
                else:
                    pixel.copy_(per_channel.view(1, -1, 1, 1).expand_as(pixel).to(pixel.dtype))
            log.info("Data augmentation layer %s: recovered iteration count %g", self.spec.name, counter_value)

        return apply

    def describe(self) -> list[str]:
        p = self.params
        lines = [f"crop: {p.crop_height} x {p.crop_width}"] if self.crops else []
        if p.recompute_mean:
            lines.append(f"recompute_mean: {p.recompute_mean} ({'per pixel' if p.mean_per_pixel else 'per channel'})")
        elif len(p.mean) == 3 and not p.mean_per_pixel:
            lines.append("mean: " + " ".join(f"{m:g}" for m in p.mean))
        return lines
