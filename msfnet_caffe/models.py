"""The networks of the paper as prototxt: MSFNet, its ablations and the DispNetC baseline.

``python -m msfnet_caffe.models [--out DIR]`` (or ``python prototxt/generate.py``) writes every file of
:data:`NETWORKS` into ``prototxt/``; ``tests/test_models.py`` checks that the committed files equal this
module's output. Edit this module, not the files.

MSFNet (Zhang et al., ACML 2018) has three parts; the choices the paper leaves open are recorded in
``docs/architecture.md`` ("MSFNet as built"):

* **MSFM**, exactly the layers of the paper's Table 1 for both images (conv_1a … conv_5a_1, conv_1b …
  conv_5b_1, the element-wise sums, down_sample_1a, upsample_5a, conv_convat1_5_3a, upsample_1a/2a,
  conv_convat_a and the same for b, conv_1a_r / conv_1b_r), with a ReLU after every convolution and
  deconvolution. Each a/b pair shares its weights (Caffe ``param { name }``). Outputs: the Local Prior
  Feature ``conv_convat1_5_3a`` (64 channels, 1/8) and the Local Details ``conv_convat_a`` / ``conv_convat_b``
  (32 channels, full resolution). Table 1 blobs that no later layer reads (conv_5b_1) go to a Silence layer.
* **SCHM**, a DispNetCorr1D-style encoder–decoder: Correlation1D (k 1, D 40, pad 40: 81 channels) of
  conv_3a_1 and conv_3b_1 at 1/8, concatenated with the Local Prior Feature (81 + 64 = 145 channels, the
  width of DispNetC's conv3 input), encoder conv3_1 … conv6_1 (1/8 … 1/64), decoder with up-convolutions,
  skip connections (conv5_1, conv4_1, conv3_1, then MSFM's element_wise_2a and element_wise_1a at 1/4 and
  1/2) and upsampled coarser predictions; predictions predict_disp6 … predict_disp1 at 1/64 … 1/2, and an
  extra up-convolution joined with the left Local Details gives the full-resolution initial disparity
  predict_disp0.
* **SGRM**, ``stacks`` guidance residual modules. Stack k reads the current disparity d, the error map
  ``|conv_convat_a - warp(conv_convat_b, d)|`` (DisparityWarp, Eltwise SUM with coefficients 1, -1, AbsVal),
  the left Local Details and (after its first stride-2 layer, at 1/2) the Correlation1D (k 1, D 20: 41
  channels) of conv_1a_r and conv_1b_r; three encoder layers (1/2, 1/4, 1/8), three decoder layers (up to
  full resolution, with skips), a residual prediction, and outputs ``d + residual``. The last stack's output
  is the blob ``disp``.

Training files read their data with StereoData layers (:data:`SCENEFLOW` for MSFNet, the ablations and
DispNetC, as the paper; ``msfnet_train_kitti`` / ``dispnetc_train_kitti`` and ``msfnet_train_synthetic`` for
fine-tuning and the CPU demo), a TRAIN layer with random crops and a TEST layer with centred crops for test nets.

Every prediction is a disparity in full-resolution pixels, whatever its scale (as DispNet): the ground truth
is resized with the fork's Downsample layer, values unchanged. Training nets compare each prediction with
it by L1Loss (normalize_by_num_entries: the paper's mean over pixels; NaN ground truth is masked) with the
weights of :data:`MSFNET_LOSS_WEIGHTS` / :data:`DISPNETC_LOSS_WEIGHTS`.

Input images are fed as 0 … 255 values; a Power layer scales them to [-0.5, 0.5] in the net. Heights and
widths must be multiples of 64 (the 1/64 level); the committed files use 384 × 768, the paper's crop.
"""
from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from msfnet_caffe.netspec import NetSpec
from msfnet_caffe.proto import EnumValue

__all__ = ["DATA_SOURCES", "DISPNETC_LOSS_WEIGHTS", "DataSource", "KITTI", "MSFNET_LOSS_WEIGHTS", "MSFNET_VARIANTS",
           "MSFNetConfig", "NETWORKS", "SCENEFLOW", "SYNTHETIC", "dispnetc", "msfnet", "render", "render_all",
           "write_all"]

HEIGHT, WIDTH = 384, 768  # the paper's training crop
TRAIN_BATCH, DEPLOY_BATCH = 2, 1  # the paper's batch sizes for training and testing

# Loss weight per prediction. SGRM outputs and the initial full-resolution disparity weigh 1; the SCHM
# predictions at 1/2 … 1/64 weigh 1/2 … 1/64 (each is a mean over its pixels).
MSFNET_LOSS_WEIGHTS = {"disp": 1.0, "sgrm_disp": 1.0, "predict_disp0": 1.0, "predict_disp1": 0.5,
                       "predict_disp2": 0.25, "predict_disp3": 0.125, "predict_disp4": 0.0625,
                       "predict_disp5": 0.03125, "predict_disp6": 0.015625}
# DispNetC's finest prediction is at 1/2: it weighs 1, each coarser one half the next finer.
DISPNETC_LOSS_WEIGHTS = {"predict_disp1": 1.0, "predict_disp2": 0.5, "predict_disp3": 0.25,
                         "predict_disp4": 0.125, "predict_disp5": 0.0625, "predict_disp6": 0.03125}

@dataclasses.dataclass(frozen=True)
class DataSource:
    """The StereoData layers of a training file: the TRAIN layer (random crops) and the TEST layer (centred
    crops, batch 1) for test nets; sizes are (height, width), multiples of 64. Paths are relative to the
    current directory, as Caffe's."""

    name: str
    train: dict
    crop: tuple[int, int]
    test: dict
    test_crop: tuple[int, int]


SCENEFLOW = DataSource(
    "sceneflow",
    {"dataset": EnumValue("SCENEFLOW"), "root": "data/FlyingThings3D", "list_file": "data/sceneflow_train.txt",
     "pass": EnumValue("CLEAN"), "num_workers": 4},
    (HEIGHT, WIDTH),  # the paper's random crops of the 540 x 960 frames
    {"dataset": EnumValue("SCENEFLOW"), "root": "data/FlyingThings3D", "list_file": "data/sceneflow_test.txt",
     "pass": EnumValue("CLEAN"), "num_workers": 2},
    (512, 960))  # the largest multiple-of-64 window of a 540 x 960 frame
KITTI = DataSource(
    "kitti",
    {"dataset": EnumValue("KITTI2015"), "root": "data/kitti2015", "list_file": "prototxt/kitti2015_train.txt",
     "num_workers": 4},
    (320, 768),  # KITTI frames are 370 to 376 rows high: 384-row crops do not fit
    {"dataset": EnumValue("KITTI2015"), "root": "data/kitti2015", "list_file": "prototxt/kitti2015_val.txt",
     "num_workers": 2},
    (320, 1216))  # the largest multiple-of-64 window of the smallest (370 x 1224) frames
SYNTHETIC = DataSource(
    "synthetic",
    {"dataset": EnumValue("SYNTHETIC"), "root": "data/synthetic", "split": EnumValue("TRAIN"), "num_workers": 2},
    (128, 128),  # small enough for a few minutes of CPU training (the smallest MSFNet's 1/64 level allows)
    {"dataset": EnumValue("SYNTHETIC"), "root": "data/synthetic", "split": EnumValue("TEST"), "num_workers": 1},
    (128, 256))  # the demo's synthetic frames (msfnet_caffe.cli.demo.DATA_ARGUMENTS), whole
DATA_SOURCES = {source.name: source for source in (SCENEFLOW, KITTI, SYNTHETIC)}

IMAGE_SCALE = 1.0 / 255.0
IMAGE_SHIFT = -0.5
MSRA = {"type": "msra"}
ZERO = {"type": "constant", "value": 0.0}


class _Builder:
    """Layer helpers over a NetSpec: a convolution is its layer plus (optionally) an in-place ReLU."""

    def __init__(self, name: str, relu_slope: float):
        self.spec = NetSpec(name)
        self.relu_slope = relu_slope

    def relu(self, blob: str) -> str:
        fields = {"relu_param": {"negative_slope": self.relu_slope}} if self.relu_slope else {}
        self.spec.layer(f"relu_{blob}", "ReLU", [blob], [blob], **fields)
        return blob

    @staticmethod
    def _params(share: str | None, learn: bool = True) -> list[dict]:
        mults = [{"lr_mult": 1.0, "decay_mult": 1.0}, {"lr_mult": 2.0, "decay_mult": 0.0}] if learn else \
            [{"lr_mult": 0.0, "decay_mult": 0.0}]
        if share is None:
            return mults
        names = [f"{share}_w", f"{share}_b"]
        return [{"name": n, **m} for n, m in zip(names, mults)]

    def conv(self, name: str, bottom: str, num_output: int, kernel: int, stride: int = 1,
             pad: int | None = None, *, share: str | None = None, relu: bool = True) -> str:
        pad = (kernel - 1) // 2 if pad is None else pad
        (top,) = self.spec.layer(name, "Convolution", [bottom], params=self._params(share), convolution_param={
            "num_output": num_output, "pad": pad, "kernel_size": kernel, "stride": stride,
            "weight_filler": MSRA, "bias_filler": ZERO})
        return self.relu(top) if relu else top

    def deconv(self, name: str, bottom: str, num_output: int, kernel: int, stride: int, pad: int, *,
               share: str | None = None, relu: bool = True) -> str:
        (top,) = self.spec.layer(name, "Deconvolution", [bottom], params=self._params(share),
                                 convolution_param={"num_output": num_output, "pad": pad, "kernel_size": kernel,
                                                    "stride": stride, "weight_filler": MSRA, "bias_filler": ZERO})
        return self.relu(top) if relu else top

    def upsample_bilinear(self, name: str, bottom: str, channels: int, factor: int) -> str:
        """A fixed (lr_mult 0) bilinear Deconvolution, Caffe's standard upsampling: kernel 2f, stride f,
        pad f/2, one group per channel (top = f × bottom)."""
        (top,) = self.spec.layer(name, "Deconvolution", [bottom], params=self._params(None, learn=False),
                                 convolution_param={"num_output": channels, "group": channels, "bias_term": False,
                                                    "pad": factor // 2, "kernel_size": 2 * factor,
                                                    "stride": factor, "weight_filler": {"type": "bilinear"}})
        return top

    def concat(self, name: str, bottoms: Sequence[str]) -> str:
        return self.spec.layer(name, "Concat", bottoms)[0]

    def add(self, name: str, bottoms: Sequence[str], coeff: Sequence[float] | None = None) -> str:
        param: dict = {"operation": EnumValue("SUM")}
        if coeff is not None:
            param["coeff"] = [float(c) for c in coeff]
        return self.spec.layer(name, "Eltwise", bottoms, eltwise_param=param)[0]

    def correlation(self, name: str, first: str, second: str, max_displacement: int) -> str:
        (top,) = self.spec.layer(name, "Correlation1D", [first, second], correlation_param={
            "pad": max_displacement, "kernel_size": 1, "max_displacement": max_displacement,
            "stride_1": 1, "stride_2": 1})
        return self.relu(top)

    def images(self, batch: int, height: int, width: int, ground_truth: bool,
               data: DataSource | None = None) -> tuple[str, ...]:
        """The input blobs: Input layers (deploy nets, and training nets without a data source, fed from
        Python), or a data source's TRAIN and TEST StereoData layers."""
        names = ["image_left", "image_right"] + (["disp_gt"] if ground_truth else [])
        if data is None:
            for name in names:
                channels = 1 if name == "disp_gt" else 3
                self.spec.layer(name, "Input", tops=[name],
                                input_param={"shape": {"dim": [batch, channels, height, width]}})
        else:
            for phase, fields, size, phase_batch in (("TRAIN", data.train, data.crop, batch),
                                                     ("TEST", data.test, data.test_crop, 1)):
                param = {"dataset": fields["dataset"], "root": fields["root"]}
                param.update({k: v for k, v in fields.items()
                              if k not in ("dataset", "root", "num_workers", "seed")})
                param.update({"batch_size": phase_batch, "crop_height": size[0], "crop_width": size[1],
                              "shuffle": phase == "TRAIN", "seed": fields.get("seed", 0),
                              "num_workers": fields["num_workers"]})
                self.spec.layer(f"data_{phase.lower()}", "StereoData", tops=names,
                                include={"phase": EnumValue(phase)}, stereo_data_param=param)
        for name in names[:2]:
            self.spec.layer(f"{name}_scale", "Power", [name], [name],
                            power_param={"scale": IMAGE_SCALE, "shift": IMAGE_SHIFT})
        return tuple(names)

    def losses(self, predictions: dict[str, float], ground_truth: str, full_resolution: Sequence[str]) -> None:
        """One L1Loss per prediction against the ground truth, resized to the prediction's size (Downsample,
        values unchanged) unless the prediction is in ``full_resolution``."""
        for prediction, weight in predictions.items():
            target = ground_truth
            if prediction not in full_resolution:
                (target,) = self.spec.layer(f"{ground_truth}_{prediction}", "Downsample",
                                            [ground_truth, prediction])
            self.spec.layer(f"loss_{prediction}", "L1Loss", [prediction, target], loss_weight=weight,
                            l1_loss_param={"normalize_by_num_entries": True})

    def silence(self, blobs: Sequence[str]) -> None:
        if blobs:
            self.spec.layer("silence_unused", "Silence", blobs, tops=[])


# ---------------------------------------------------------------------------------------------------- MSFNet


@dataclasses.dataclass(frozen=True)
class MSFNetConfig:
    """One MSFNet variant.

    ``stacks``: guidance residual modules in SGRM (Table 4: 1, 2, 3). ``guidance``: SGRM reads the error map
    (Table 2). ``local_prior``: SCHM's cost volume is joined with the Local Prior Feature, else with the left
    Local Details averaged to 1/8 (Table 3, "local details only"). ``local_details``: SGRM's features and its
    error map, and SCHM's last decoder layer, use the Local Details, else the Local Prior Features of both
    images upsampled ×8 (Table 3, "local prior only"). ``prior_in_sgrm``: each stack also reads the prior,
    the 1/8 feature SCHM's cost volume is joined with, upsampled ×8 (Table 3's "local prior in SGRM" column,
    the redundant input): the Local Prior Feature, or in "local details only" the pooled Local Details that
    stand in for it. Table 3 ticks that column in its first three rows, so those variants set it.
    """

    name: str
    description: str
    stacks: int = 3
    guidance: bool = True
    local_prior: bool = True
    local_details: bool = True
    prior_in_sgrm: bool = False


MSFNET_VARIANTS = (
    MSFNetConfig("msfnet", "MSFNet as in the paper (Tables 2-4, last rows)"),
    MSFNetConfig("msfnet_no_guidance", "Table 2: without the guidance mechanism (no error map in SGRM)",
                 guidance=False),
    MSFNetConfig("msfnet_local_details_only",
                 "Table 3 row 1: local details only (no Local Prior Feature; its stand-in also fed to SGRM)",
                 local_prior=False, prior_in_sgrm=True),
    MSFNetConfig("msfnet_local_prior_only",
                 "Table 3 row 2: local prior feature only (no Local Details; the prior also fed to SGRM)",
                 local_details=False, prior_in_sgrm=True),
    MSFNetConfig("msfnet_prior_in_sgrm", "Table 3 row 3: the Local Prior Feature also fed to SGRM",
                 prior_in_sgrm=True),
    MSFNetConfig("msfnet_1stack", "Table 4: one guidance residual module", stacks=1),
    MSFNetConfig("msfnet_2stacks", "Table 4: two guidance residual modules", stacks=2),
)

# Table 1 (output channels, kernel, stride) of the two towers; "x" stands for a (left) or b (right).
_TOWER = (("conv_1x", 32, 7, 2), ("conv_1x_1", 32, 3, 1), ("conv_2x", 64, 5, 2), ("conv_2x_1", 64, 3, 1),
          ("conv_3x", 128, 5, 2), ("conv_3x_1", 128, 3, 1), ("conv_4x", 256, 3, 2), ("conv_4x_1", 256, 3, 1),
          ("conv_5x", 512, 3, 2), ("conv_5x_1", 512, 3, 1))


def _msfm_tower(b: _Builder, image: str, side: str) -> None:
    bottom = image
    for pattern, channels, kernel, stride in _TOWER:
        name = pattern.replace("x", side)
        bottom = b.conv(name, bottom, channels, kernel, stride, share=pattern.replace("x", ""))


def _element_wise(b: _Builder, level: int, side: str) -> str:
    """Table 1's element_wise_<level><side> = conv_<level><side> + conv_<level><side>_1 (made once)."""
    name = f"element_wise_{level}{side}"
    if name not in b.spec.blobs:
        b.add(name, [f"conv_{level}{side}", f"conv_{level}{side}_1"])
    return name


def _local_prior(b: _Builder, side: str) -> str:
    """Table 1's Local Prior Feature of one image: conv_convat1_5_3<side>, 64 channels at 1/8."""
    s = side
    for level in (1, 3, 5):
        _element_wise(b, level, s)
    down = b.conv(f"down_sample_1{s}", f"element_wise_1{s}", 32, 3, 4, 1, share="down_sample_1")
    up = b.deconv(f"upsample_5{s}", f"element_wise_5{s}", 512, 4, 4, 0, share="upsample_5")
    joined = b.concat(f"concat1_5_3{s}", [down, up, f"element_wise_3{s}"])
    return b.conv(f"conv_convat1_5_3{s}", joined, 64, 1, share="conv_convat1_5_3")


def _local_details(b: _Builder, side: str) -> str:
    """Table 1's Local Details of one image: conv_convat_<side>, 32 channels at full resolution."""
    s = side
    _element_wise(b, 1, s)
    _element_wise(b, 2, s)
    up2 = b.deconv(f"upsample_2{s}", f"element_wise_2{s}", 32, 8, 4, 2, share="upsample_2")
    up1 = b.deconv(f"upsample_1{s}", f"element_wise_1{s}", 32, 4, 2, 1, share="upsample_1")
    joined = b.concat(f"concat_{s}", [up1, up2])
    return b.conv(f"conv_convat_{s}", joined, 32, 1, share="conv_convat")


def _decoder_level(b: _Builder, level: int, features: str, prediction: str, skip: str, channels: int) -> tuple:
    """DispNet's decoder step to level ``level``: upconv, upsampled coarser prediction, skip; iconv; predict."""
    upconv = b.deconv(f"upconv{level}", features, channels, 4, 2, 1)
    upsampled = b.deconv(f"upsample_disp{level + 1}to{level}", prediction, 1, 4, 2, 1, relu=False)
    joined = b.concat(f"concat{level}", [upconv, upsampled, skip])
    iconv = b.conv(f"iconv{level}", joined, channels, 3)
    return iconv, b.conv(f"predict_disp{level}", iconv, 1, 3, relu=False)


def _schm(b: _Builder, context: str, detail_left: str) -> str:
    corr = b.correlation("corr", "conv_3a_1", "conv_3b_1", 40)
    cost = b.concat("cost", [corr, context])
    x = b.conv("conv3_1", cost, 256, 3)
    for level, channels in ((4, 512), (5, 512), (6, 1024)):
        x = b.conv(f"conv{level}", x, channels, 3, 2)
        x = b.conv(f"conv{level}_1", x, channels, 3)
    prediction = b.conv("predict_disp6", x, 1, 3, relu=False)
    skips = {5: ("conv5_1", 512), 4: ("conv4_1", 256), 3: ("conv3_1", 128), 2: ("element_wise_2a", 64),
             1: ("element_wise_1a", 32), 0: (detail_left, 32)}
    for level in range(5, -1, -1):
        skip, channels = skips[level]
        x, prediction = _decoder_level(b, level, x, prediction, skip, channels)
    return prediction


def _guidance_residual_module(b: _Builder, k: int, disparity: str, detail_left: str, detail_right: str | None,
                              extra: Sequence[str], correlation: str, top: str) -> str:
    p = f"sgrm{k}_"
    inputs = [disparity]
    if detail_right is not None:
        (warped,) = b.spec.layer(f"{p}warp", "DisparityWarp", [detail_right, disparity], [f"{p}warped"])
        difference = b.add(f"{p}difference", [detail_left, warped], coeff=(1.0, -1.0))
        (error,) = b.spec.layer(f"{p}error", "AbsVal", [difference])
        inputs.append(error)
    inputs += [detail_left, *extra]
    stack_input = b.concat(f"{p}input", inputs)
    conv1 = b.conv(f"{p}conv1", stack_input, 32, 3, 2)
    conv2 = b.conv(f"{p}conv2", b.concat(f"{p}concat1", [conv1, correlation]), 64, 3, 2)
    conv3 = b.conv(f"{p}conv3", conv2, 128, 3, 2)
    up2 = b.deconv(f"{p}upconv2", conv3, 64, 4, 2, 1)
    up1 = b.deconv(f"{p}upconv1", b.concat(f"{p}skip2", [up2, conv2]), 32, 4, 2, 1)
    up0 = b.deconv(f"{p}upconv0", b.concat(f"{p}skip1", [up1, conv1]), 32, 4, 2, 1)
    residual = b.conv(f"{p}residual", b.concat(f"{p}skip0", [up0, stack_input]), 1, 3, relu=False)
    return b.spec.layer(f"{p}sum", "Eltwise", [disparity, residual], [top],
                        eltwise_param={"operation": EnumValue("SUM")})[0]


def msfnet(config: MSFNetConfig = MSFNET_VARIANTS[0], *, train: bool = False, batch: int | None = None,
           height: int = HEIGHT, width: int = WIDTH, data: DataSource | None = None) -> NetSpec:
    """The MSFNet variant ``config`` as a NetSpec: a training net (ground truth, losses; StereoData layers of
    ``data``, or Input layers of ``batch`` x ``height`` x ``width`` without it) or a deploy net."""
    batch = (TRAIN_BATCH if train else DEPLOY_BATCH) if batch is None else batch
    b = _Builder(config.name, relu_slope=0.0)
    left, right, *gt = b.images(batch, height, width, ground_truth=train, data=data if train else None)
    _msfm_tower(b, left, "a")
    _msfm_tower(b, right, "b")
    prior_left = _local_prior(b, "a")
    details = (_local_details(b, "a"), _local_details(b, "b"))
    b.conv("conv_1a_r", "conv_1a", 16, 3, share="conv_1_r")
    b.conv("conv_1b_r", "conv_1b", 16, 3, share="conv_1_r")

    if config.local_details:
        detail_left, detail_right = details
    else:  # the Local Prior Features of both images, brought to full resolution
        prior_right = _local_prior(b, "b")
        detail_left = b.upsample_bilinear("prior_up_a", prior_left, 64, 8)
        detail_right = b.upsample_bilinear("prior_up_b", prior_right, 64, 8)
    if config.local_prior:
        context = prior_left
    else:
        context = b.spec.layer("details_pool_a", "Pooling", [details[0]], pooling_param={
            "pool": EnumValue("AVE"), "kernel_size": 8, "stride": 8})[0]
    initial = _schm(b, context, detail_left)

    extra = []
    if config.prior_in_sgrm:  # the prior (SCHM's 1/8 context) at full resolution, a further input of every stack
        if not config.local_details:  # local prior only: already upsampled (prior_up_a), the stacks' features
            extra = [detail_left]
        elif config.local_prior:
            extra = [b.upsample_bilinear("prior_up_a", prior_left, 64, 8)]
        else:  # local details only: the pooled Local Details stand in for the Local Prior Feature
            extra = [b.upsample_bilinear("details_pool_up_a", context, 32, 8)]
    correlation = b.correlation("corr_r", "conv_1a_r", "conv_1b_r", 20)
    disparity = initial
    stack_outputs = []
    for k in range(1, config.stacks + 1):
        top = "disp" if k == config.stacks else f"sgrm{k}_disp"
        disparity = _guidance_residual_module(b, k, disparity, detail_left,
                                              detail_right if config.guidance else None, extra, correlation, top)
        stack_outputs.append(disparity)

    # Blobs no later layer reads (an in-place ReLU does not count as a reader).
    read = {bottom for layer in b.spec.layers for bottom in layer.get("bottom", ())
            if bottom not in layer.get("top", ())}
    produced = [top for layer in b.spec.layers for top in layer.get("top", ())]
    unused = sorted({t for t in produced if t not in read and t != "disp"})
    b.silence(unused)
    if train:
        full_resolution = ["disp", *stack_outputs[:-1], "predict_disp0"]
        weights = {name: MSFNET_LOSS_WEIGHTS["sgrm_disp" if name.startswith("sgrm") else name]
                   for name in full_resolution}
        weights.update({f"predict_disp{s}": MSFNET_LOSS_WEIGHTS[f"predict_disp{s}"] for s in range(1, 7)})
        b.losses(weights, gt[0], full_resolution)
    return b.spec


# ---------------------------------------------------------------------------------------------------- DispNetC


def dispnetc(*, train: bool = False, batch: int | None = None, height: int = HEIGHT, width: int = WIDTH,
             data: DataSource | None = None) -> NetSpec:
    """DispNetCorr1D (Mayer et al., CVPR 2016) with leaky ReLUs (slope 0.1) as the original.

    Shared conv1 / conv2 towers, Correlation1D (k 1, D 40, pad 40: 81 channels) at 1/4 joined with conv_redir,
    encoder conv3 … conv6_1, decoder upconv5 … iconv1 with predictions at 1/64 … 1/2. The deploy net
    upsamples predict_disp1 ×2 with a fixed bilinear deconvolution to the full-resolution ``disp``.
    """
    batch = (TRAIN_BATCH if train else DEPLOY_BATCH) if batch is None else batch
    b = _Builder("dispnetc", relu_slope=0.1)
    left, right, *gt = b.images(batch, height, width, ground_truth=train, data=data if train else None)
    for image, side in ((left, "a"), (right, "b")):
        x = b.conv(f"conv1{side}", image, 64, 7, 2, share="conv1")
        b.conv(f"conv2{side}", x, 128, 5, 2, share="conv2")
    corr = b.correlation("corr", "conv2a", "conv2b", 40)
    redir = b.conv("conv_redir", "conv2a", 64, 1)
    x = b.conv("conv3", b.concat("corr_concat", [redir, corr]), 256, 5, 2)
    x = b.conv("conv3_1", x, 256, 3)
    for level, channels in ((4, 512), (5, 512), (6, 1024)):
        x = b.conv(f"conv{level}", x, channels, 3, 2)
        x = b.conv(f"conv{level}_1", x, channels, 3)
    prediction = b.conv("predict_disp6", x, 1, 3, relu=False)
    skips = {5: ("conv5_1", 512), 4: ("conv4_1", 256), 3: ("conv3_1", 128), 2: ("conv2a", 64), 1: ("conv1a", 32)}
    for level in range(5, 0, -1):
        skip, channels = skips[level]
        x, prediction = _decoder_level(b, level, x, prediction, skip, channels)
    if train:
        b.losses(DISPNETC_LOSS_WEIGHTS, gt[0], full_resolution=())
    else:
        b.upsample_bilinear("disp", prediction, 1, 2)
    return b.spec


# ---------------------------------------------------------------------------------------------------- files


def _msfnet_files() -> dict[str, Callable[..., NetSpec]]:
    files = {}
    for config in MSFNET_VARIANTS:
        files[f"{config.name}_train.prototxt"] = lambda c=config, data=SCENEFLOW, **kw: msfnet(c, train=True,
                                                                                             data=data, **kw)
        files[f"{config.name}_deploy.prototxt"] = lambda c=config, data=None, **kw: msfnet(c, **kw)
    return files


# file name -> function(batch=None, height=..., width=..., data=<its DataSource>) -> NetSpec. Training files read
# their data through StereoData layers; data=None gives Input layers of the given size instead.
NETWORKS: dict[str, Callable[..., NetSpec]] = {
    **_msfnet_files(),
    "msfnet_train_kitti.prototxt": lambda data=KITTI, **kw: msfnet(train=True, data=data, **kw),
    "msfnet_train_synthetic.prototxt": lambda data=SYNTHETIC, **kw: msfnet(train=True, data=data, **kw),
    "dispnetc_train.prototxt": lambda data=SCENEFLOW, **kw: dispnetc(train=True, data=data, **kw),
    "dispnetc_train_kitti.prototxt": lambda data=KITTI, **kw: dispnetc(train=True, data=data, **kw),
    "dispnetc_deploy.prototxt": lambda data=None, **kw: dispnetc(**kw),
}

_DESCRIPTIONS = {f"{c.name}_{kind}.prototxt": f"{c.description}; {kind} net" for c in MSFNET_VARIANTS
                 for kind in ("train", "deploy")}
_DESCRIPTIONS["msfnet_train_kitti.prototxt"] = "MSFNet; train net on KITTI 2015 (fine-tuning)"
_DESCRIPTIONS["msfnet_train_synthetic.prototxt"] = "MSFNet; train net on the synthetic set (the CPU demo)"
_DESCRIPTIONS["dispnetc_train.prototxt"] = "DispNetCorr1D baseline (Mayer et al. 2016); train net"
_DESCRIPTIONS["dispnetc_train_kitti.prototxt"] = ("DispNetCorr1D baseline (Mayer et al. 2016); train net on KITTI 2015 "
                                                  "(fine-tuning)")
_DESCRIPTIONS["dispnetc_deploy.prototxt"] = "DispNetCorr1D baseline (Mayer et al. 2016); deploy net"


def render(file_name: str, **options) -> str:
    """The prototxt text of one file of :data:`NETWORKS`; ``batch``, ``height``, ``width`` override the sizes
    and ``data=None`` replaces a training file's StereoData layers by Input layers of that size."""
    header = (f"{_DESCRIPTIONS[file_name]}.\n"
              "Generated by `python -m msfnet_caffe.models` (msfnet_caffe/models.py): edit that, not this file.")
    return NETWORKS[file_name](**options).to_text(header)


def render_all(**options) -> dict[str, str]:
    return {name: render(name, **options) for name in NETWORKS}


def write_all(directory: str | Path) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in render_all().items():
        path = directory / name
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m msfnet_caffe.models", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "prototxt"),
                        help="directory to write the prototxt files into (default: the repository's prototxt/)")
    args = parser.parse_args(argv)
    for path in write_all(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
