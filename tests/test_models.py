"""The networks in prototxt/: generated files up to date, every file builds, MSFM is Table 1, variants differ as
the paper's ablations, forward and backward run."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from msfnet_caffe import models
from msfnet_caffe.layers.base import LayerError
from msfnet_caffe.net import Net
from msfnet_caffe.netspec import NetSpec, NetSpecError

PROTOTXT = Path(__file__).resolve().parent.parent / "prototxt"
NETWORK_FILES = sorted(models.NETWORKS)

# Table 1 of the paper at a 768 x 384 input: blob -> (channels, height, width). upsample_5a has 512 channels
# (Table 1 says 32/32, but conv_convat1_5_3a's 672 inputs are 32 + 512 + 128).
TABLE_1 = {
    "conv_1{s}": (32, 192, 384), "conv_1{s}_1": (32, 192, 384),
    "conv_2{s}": (64, 96, 192), "conv_2{s}_1": (64, 96, 192),
    "conv_3{s}": (128, 48, 96), "conv_3{s}_1": (128, 48, 96),
    "conv_4{s}": (256, 24, 48), "conv_4{s}_1": (256, 24, 48),
    "conv_5{s}": (512, 12, 24), "conv_5{s}_1": (512, 12, 24),
    "element_wise_1{s}": (32, 192, 384), "element_wise_2{s}": (64, 96, 192),
    "upsample_2{s}": (32, 384, 768), "upsample_1{s}": (32, 384, 768), "conv_convat_{s}": (32, 384, 768),
    "conv_1{s}_r": (16, 192, 384),
}
TABLE_1_LEFT_ONLY = {
    "element_wise_3a": (128, 48, 96), "element_wise_5a": (512, 12, 24), "down_sample_1a": (32, 48, 96),
    "upsample_5a": (512, 48, 96), "concat1_5_3a": (672, 48, 96), "conv_convat1_5_3a": (64, 48, 96),
}


def table_1_blobs() -> dict[str, tuple[int, int, int]]:
    blobs = {name.format(s=s): shape for name, shape in TABLE_1.items() for s in "ab"}
    blobs.update(TABLE_1_LEFT_ONLY)
    return blobs


def is_training_file(file_name: str) -> bool:
    return "_train" in file_name


def build(file_name: str, **sizes) -> Net:
    """A file's net; training files with Input layers instead of their StereoData layers (no data needed)."""
    if is_training_file(file_name):
        return Net(models.render(file_name, data=None, **sizes), "TRAIN", seed=5)
    return Net(models.render(file_name, **sizes) if sizes else PROTOTXT / file_name, "TEST", seed=5)


def layer_types(net: Net) -> list[str]:
    return [layer.spec.type for layer in net.layers]


@pytest.fixture(scope="module")
def msfnet_deploy() -> Net:
    return build("msfnet_deploy.prototxt")


def test_committed_files_equal_the_generator_output():
    for name, text in models.render_all().items():
        path = PROTOTXT / name
        assert path.exists(), f"{path} missing: run python -m msfnet_caffe.models"
        assert path.read_text() == text, f"{path} is stale: run python -m msfnet_caffe.models"
    network_files = {p.name for p in PROTOTXT.glob("*_train*.prototxt")} | \
        {p.name for p in PROTOTXT.glob("*_deploy.prototxt")}
    assert network_files == set(models.NETWORKS), "network prototxt files the generator does not know"


def test_write_all_writes_every_file(tmp_path):
    written = models.write_all(tmp_path)
    assert sorted(p.name for p in written) == NETWORK_FILES
    assert (tmp_path / "msfnet_train.prototxt").read_text() == (PROTOTXT / "msfnet_train.prototxt").read_text()


@pytest.mark.parametrize("file_name", NETWORK_FILES)
def test_every_file_builds(file_name):
    net = build(file_name)
    if file_name.endswith("_deploy.prototxt"):
        assert net.outputs == ["disp"]
        n, c, h, w = net.blob_shapes["disp"]
        assert (n, c, h, w) == (models.DEPLOY_BATCH, 1, models.HEIGHT, models.WIDTH)
    else:
        assert net.loss_weights and all(name.startswith("loss_") for name in net.outputs)
        assert net.fed_blobs["disp_gt"] == (models.TRAIN_BATCH, 1, models.HEIGHT, models.WIDTH)


@pytest.mark.parametrize("file_name", ["msfnet_deploy.prototxt", "msfnet_train.prototxt"])
def test_msfm_blobs_have_table_1_resolution_and_channels(file_name):
    net = build(file_name)
    batch = models.TRAIN_BATCH if "train" in file_name else models.DEPLOY_BATCH
    for blob, (c, h, w) in table_1_blobs().items():
        assert net.blob_shapes[blob] == (batch, c, h, w), blob


def test_msfm_layers_are_table_1(msfnet_deploy):
    net = msfnet_deploy
    for blob in ["conv_1a", "conv_2a", "conv_3a", "conv_4a", "conv_5a"]:
        kernel, stride = {"conv_1a": (7, 2), "conv_2a": (5, 2), "conv_3a": (5, 2)}.get(blob, (3, 2))
        layer = net.layer(blob)
        assert (layer.kernel, layer.stride) == ((kernel, kernel), (stride, stride)), blob
    assert net.layer("down_sample_1a").kernel == (3, 3) and net.layer("down_sample_1a").stride == (4, 4)
    assert (net.layer("upsample_5a").kernel, net.layer("upsample_5a").stride) == ((4, 4), (4, 4))
    assert (net.layer("upsample_2a").kernel, net.layer("upsample_2a").stride) == ((8, 8), (4, 4))
    assert (net.layer("upsample_1a").kernel, net.layer("upsample_1a").stride) == ((4, 4), (2, 2))
    assert net.layer("conv_convat1_5_3a").kernel == (1, 1) and net.layer("conv_convat_a").kernel == (1, 1)
    # A ReLU after every convolution and deconvolution except the disparity predictions.
    relu_on = {layer.spec.bottoms[0] for layer in net.layers if layer.spec.type == "ReLU"}
    for layer in net.layers:
        if layer.spec.type in ("Convolution", "Deconvolution"):
            linear = "predict_disp" in layer.spec.name or "upsample_disp" in layer.spec.name or \
                layer.spec.name.endswith("_residual")
            assert (layer.spec.tops[0] in relu_on) != linear, layer.spec.name


def test_left_and_right_towers_share_weights(msfnet_deploy):
    net = msfnet_deploy
    for left, right in [("conv_1a", "conv_1b"), ("conv_5a_1", "conv_5b_1"), ("conv_convat_a", "conv_convat_b"),
                        ("upsample_2a", "upsample_2b"), ("conv_1a_r", "conv_1b_r")]:
        for a, b in zip(net.params[left], net.params[right]):
            assert a is b, (left, right)


def test_correlations_and_guidance_wiring(msfnet_deploy):
    net = msfnet_deploy
    corr = net.layer("corr")
    assert corr.spec.bottoms == ("conv_3a_1", "conv_3b_1") and net.blob_shapes["corr"] == (1, 81, 48, 96)
    assert net.blob_shapes["cost"] == (1, 145, 48, 96)
    assert net.layer("corr_r").spec.bottoms == ("conv_1a_r", "conv_1b_r")
    assert net.blob_shapes["corr_r"] == (1, 41, 192, 384)
    for scale, level in [(64, 6), (32, 5), (16, 4), (8, 3), (4, 2), (2, 1), (1, 0)]:
        assert net.blob_shapes[f"predict_disp{level}"] == (1, 1, 384 // scale, 768 // scale)
    warps = [layer for layer in net.layers if layer.spec.type == "DisparityWarp"]
    assert [w.spec.bottoms for w in warps] == [("conv_convat_b", "predict_disp0"), ("conv_convat_b", "sgrm1_disp"),
                                              ("conv_convat_b", "sgrm2_disp")]
    assert net.layer("sgrm1_input").spec.bottoms == ("predict_disp0", "sgrm1_error", "conv_convat_a")
    assert net.blob_shapes["sgrm1_concat1"] == (1, 32 + 41, 192, 384)
    assert net.layer("sgrm3_sum").spec.bottoms == ("sgrm2_disp", "sgrm3_residual")
    assert net.layer("iconv0").spec.bottoms == ("concat0",) and "conv_convat_a" in net.layer("concat0").spec.bottoms


def test_ablations_differ_as_the_paper_describes():
    def net_of(variant):
        return build(f"{variant}_deploy.prototxt")

    no_guidance = net_of("msfnet_no_guidance")
    assert "DisparityWarp" not in layer_types(no_guidance)
    assert no_guidance.layer("sgrm1_input").spec.bottoms == ("predict_disp0", "conv_convat_a")

    details_only = net_of("msfnet_local_details_only")
    assert details_only.layer("cost").spec.bottoms == ("corr", "details_pool_a")
    assert details_only.blob_shapes["cost"] == (1, 81 + 32, 48, 96)

    prior_only = net_of("msfnet_local_prior_only")
    assert prior_only.layer("sgrm1_warp").spec.bottoms == ("prior_up_b", "predict_disp0")
    assert prior_only.blob_shapes["prior_up_a"] == (1, 64, 384, 768)
    assert "conv_convat_a" not in prior_only.layer("concat0").spec.bottoms
    fixed = [(p.lr_mult, p.decay_mult) for p in prior_only.learnable_params() if p.layer == "prior_up_a"]
    assert fixed == [(0, 0)]

    redundant = net_of("msfnet_prior_in_sgrm")
    assert redundant.blob_shapes["sgrm1_input"] == (1, 1 + 32 + 32 + 64, 384, 768)
    assert details_only.blob_shapes["sgrm1_input"] == (1, 1 + 32 + 32 + 32, 384, 768)
    assert prior_only.blob_shapes["sgrm1_input"] == (1, 1 + 64 + 64 + 64, 384, 768)

    for variant, stacks in [("msfnet_1stack", 1), ("msfnet_2stacks", 2), ("msfnet", 3)]:
        types = layer_types(net_of(variant))
        assert types.count("DisparityWarp") == stacks, variant


# Table 3's "local prior in SGRM" column is ticked in rows 1, 2 and 3, not in row 4 (MSFNet) nor in the other
# tables' variants. The prior is what SCHM's cost volume is joined with (the Local Prior Feature; in "local details
# only" the pooled Local Details that stand in for it), brought to full resolution by a fixed bilinear ×8
# Deconvolution, and it is the last input of every stack's input Concat (the stacks' first layer reads that Concat).
# variant -> (the prior's full-resolution blob, the 1/8 blob it upsamples, its channels, the stacks' feature blob)
PRIOR_IN_SGRM = {
    "msfnet_local_details_only": ("details_pool_up_a", "details_pool_a", 32, "conv_convat_a"),
    "msfnet_local_prior_only": ("prior_up_a", "conv_convat1_5_3a", 64, "prior_up_a"),
    "msfnet_prior_in_sgrm": ("prior_up_a", "conv_convat1_5_3a", 64, "conv_convat_a"),
}
NO_PRIOR_IN_SGRM = ["msfnet", "msfnet_no_guidance", "msfnet_1stack", "msfnet_2stacks"]


def stack_inputs(net: Net) -> list[tuple[str, ...]]:
    """The bottoms of each SGRM stack's input Concat, checked to be what the stack's first layer reads."""
    stacks = sorted(int(layer.spec.name[4:-6]) for layer in net.layers
                    if layer.spec.name.startswith("sgrm") and layer.spec.name.endswith("_conv1"))
    inputs = []
    for k in stacks:
        assert net.layer(f"sgrm{k}_conv1").spec.bottoms == (f"sgrm{k}_input",)
        assert net.layer(f"sgrm{k}_input").spec.type == "Concat"
        inputs.append(net.layer(f"sgrm{k}_input").spec.bottoms)
    return inputs


@pytest.mark.parametrize("kind", ["deploy", "train"])
@pytest.mark.parametrize("variant", sorted(PRIOR_IN_SGRM))
def test_table_3_rows_1_to_3_feed_the_prior_to_every_stack(variant, kind):
    net = build(f"{variant}_{kind}.prototxt")
    prior, context, channels, features = PRIOR_IN_SGRM[variant]
    assert net.layer("cost").spec.bottoms == ("corr", context)  # the prior is SCHM's context
    upsample = net.layer(prior)
    assert upsample.spec.type == "Deconvolution" and upsample.spec.bottoms == (context,)
    assert net.blob_shapes[prior][1:] == (channels, models.HEIGHT, models.WIDTH)
    assert [(p.lr_mult, p.decay_mult) for p in net.learnable_params() if p.layer == prior] == [(0, 0)]
    inputs = stack_inputs(net)
    assert len(inputs) == 3
    previous = ["predict_disp0", "sgrm1_disp", "sgrm2_disp"]
    for k, bottoms in enumerate(inputs, start=1):
        assert bottoms == (previous[k - 1], f"sgrm{k}_error", features, prior), (variant, k)
    if variant == "msfnet_local_details_only":  # row 1 uses no Local Prior Feature: only Silence reads it
        readers = [layer.spec.type for layer in net.layers if "conv_convat1_5_3a" in layer.spec.bottoms
                   and "conv_convat1_5_3a" not in layer.spec.tops]  # an in-place ReLU is not a reader
        assert readers == ["Silence"]


@pytest.mark.parametrize("variant", NO_PRIOR_IN_SGRM)
def test_msfnet_and_the_other_variants_feed_no_prior_to_sgrm(variant):
    net = build(f"{variant}_deploy.prototxt")
    assert net.layer("cost").spec.bottoms == ("corr", "conv_convat1_5_3a")
    assert "prior_up_a" not in net.blob_shapes and "details_pool_up_a" not in net.blob_shapes
    for k, bottoms in enumerate(stack_inputs(net), start=1):
        previous = "predict_disp0" if k == 1 else f"sgrm{k - 1}_disp"
        error = () if variant == "msfnet_no_guidance" else (f"sgrm{k}_error",)
        assert bottoms == (previous, *error, "conv_convat_a"), (variant, k)


def test_variant_flags_follow_table_3():
    flags = {config.name: config.prior_in_sgrm for config in models.MSFNET_VARIANTS}
    assert flags == {**{name: True for name in PRIOR_IN_SGRM}, **{name: False for name in NO_PRIOR_IN_SGRM}}


def test_training_losses_cover_every_prediction():
    net = build("msfnet_train.prototxt")
    expected = {f"loss_predict_disp{s}" for s in range(7)} | {"loss_disp", "loss_sgrm1_disp", "loss_sgrm2_disp"}
    assert set(net.loss_weights) == expected
    assert net.loss_weights["loss_disp"] == 1.0 and net.loss_weights["loss_predict_disp6"] == 0.015625
    assert net.layer("disp_gt_predict_disp3").spec.type == "Downsample"
    assert net.layer("loss_disp").spec.bottoms == ("disp", "disp_gt")
    dispnet = build("dispnetc_train.prototxt")
    assert set(dispnet.loss_weights) == {f"loss_predict_disp{s}" for s in range(1, 7)}


# Every training file has its solver file. The ablations' and DispNetC's are the paper's schedules,
# solver_sceneflow's (solver_kitti's for DispNetC on KITTI), with only net and snapshot_prefix changed.
SOLVER_OF = {
    "msfnet_train.prototxt": "solver_sceneflow.prototxt", "msfnet_train_kitti.prototxt": "solver_kitti.prototxt",
    "msfnet_train_synthetic.prototxt": "solver_synthetic.prototxt",
    **{f"{c.name}_train.prototxt": f"solver_sceneflow_{c.name.removeprefix('msfnet_')}.prototxt"
       for c in models.MSFNET_VARIANTS if c.name != "msfnet"},
    "dispnetc_train.prototxt": "solver_sceneflow_dispnetc.prototxt",
    "dispnetc_train_kitti.prototxt": "solver_kitti_dispnetc.prototxt",
}


def prototxt_dict(file_name: str) -> dict:
    from msfnet_caffe.proto import parse, to_dict

    return to_dict(parse((PROTOTXT / file_name).read_text()))


def test_every_training_file_has_its_solver():
    assert set(SOLVER_OF) == {name for name in NETWORK_FILES if is_training_file(name)}
    solvers = {prototxt_dict(path.name)["net"]: path.name for path in PROTOTXT.glob("solver_*.prototxt")}
    assert solvers == {f"prototxt/{net}": solver for net, solver in SOLVER_OF.items()}


@pytest.mark.parametrize("net_file", [net for net, solver in SOLVER_OF.items()
                                      if solver.startswith(("solver_sceneflow_", "solver_kitti_"))])
def test_variant_solvers_are_the_papers_schedules_for_their_net(net_file):
    kitti = net_file.endswith("_kitti.prototxt")
    base, base_net = ("solver_kitti.prototxt", "msfnet_train_kitti.prototxt") if kitti else \
        ("solver_sceneflow.prototxt", "msfnet_train.prototxt")
    stem = net_file.removesuffix("_train_kitti.prototxt").removesuffix("_train.prototxt")
    expected = {**prototxt_dict(base), "net": f"prototxt/{net_file}",
                "snapshot_prefix": f"snapshots/{stem}_{'kitti' if kitti else 'sceneflow'}"}
    assert prototxt_dict(SOLVER_OF[net_file]) == expected

    def data_layers(file_name: str) -> list:  # the StereoData layers: the same data as the base solver's net
        return [layer for layer in prototxt_dict(file_name)["layer"] if layer["type"] == "StereoData"]
    assert len(data_layers(net_file)) == 2 and data_layers(net_file) == data_layers(base_net)


@pytest.mark.parametrize("file_name", [name for name in NETWORK_FILES if name.endswith("_train.prototxt")])
def test_forward_and_backward_run(file_name):
    torch.manual_seed(0)
    net = build(file_name, batch=1, height=128, width=256)
    gt = torch.rand(1, 1, 128, 256) * 16
    gt[..., :4, :4] = float("nan")  # invalid ground truth is masked by L1Loss and Downsample
    net(image_left=torch.rand(1, 3, 128, 256) * 255, image_right=torch.rand(1, 3, 128, 256) * 255, disp_gt=gt)
    loss = net.loss()
    assert torch.isfinite(loss)
    loss.backward()
    first, last = net.params["conv_1a" if "msfnet" in file_name else "conv1a"][0], net.learnable_params()[-1]
    assert first.grad is not None and first.grad.abs().sum() > 0
    assert last.parameter.grad is not None and torch.isfinite(last.parameter.grad).all()


def test_deploy_forward_gives_full_resolution_disparity():
    net = build("msfnet_1stack_deploy.prototxt", height=128, width=256)
    with torch.no_grad():
        out = net(image_left=torch.rand(1, 3, 128, 256) * 255, image_right=torch.rand(1, 3, 128, 256) * 255)
    assert out["disp"].shape == (1, 1, 128, 256) and torch.isfinite(out["disp"]).all()


def test_sizes_must_be_multiples_of_64():
    with pytest.raises(LayerError, match="concat5.*must have the same shape"):
        build("msfnet_deploy.prototxt", height=96, width=256)


def test_netspec_refuses_duplicates_and_unknown_bottoms():
    spec = NetSpec("t")
    spec.layer("data", "Input", tops=["data"], input_param={"shape": {"dim": [1, 1, 2, 2]}})
    with pytest.raises(NetSpecError, match="second layer named 'data'"):
        spec.layer("data", "ReLU", ["data"], ["data"])
    with pytest.raises(NetSpecError, match="reads blob 'nothing'"):
        spec.layer("relu", "ReLU", ["nothing"])
    net = Net(spec.to_text(header="tiny"), "TEST")
    assert net.fed_blobs == {"data": (1, 1, 2, 2)}


@pytest.fixture(scope="module")
def data_tree(tmp_path_factory):
    """A working directory with the data the training files name (Scene Flow, KITTI and synthetic frames of the
    real sizes, with their list files) and a copy of the prototxt files."""
    from msfnet_caffe.data.testing import write_training_data

    root = tmp_path_factory.mktemp("work")
    write_training_data(root)
    for path in PROTOTXT.glob("*.prototxt"):
        (root / "prototxt" / path.name).write_text(path.read_text())
    return root


@pytest.mark.parametrize("file_name, crop, test_crop", [
    ("msfnet_train.prototxt", (384, 768), (512, 960)), ("dispnetc_train.prototxt", (384, 768), (512, 960)),
    ("msfnet_no_guidance_train.prototxt", (384, 768), (512, 960)),
    ("msfnet_train_kitti.prototxt", (320, 768), (320, 1216)),
    ("msfnet_train_synthetic.prototxt", (128, 128), (128, 256))])
def test_training_files_read_their_data(file_name, crop, test_crop, data_tree, monkeypatch):
    monkeypatch.chdir(data_tree)  # the files' paths are relative to the current directory, as Caffe's
    train = Net(PROTOTXT / file_name, "TRAIN", seed=5)
    assert train.layer("data_train").spec.type == "StereoData"
    assert [train.blob_shapes[b] for b in ("image_left", "disp_gt")] == [(2, 3, *crop), (2, 1, *crop)]
    test = Net(PROTOTXT / file_name, "TEST", seed=5)
    assert test.layer_names[0] == "data_test" and test.blob_shapes["image_left"] == (1, 3, *test_crop)


@pytest.mark.parametrize("solver", ["solver_sceneflow.prototxt", "solver_kitti.prototxt", "solver_synthetic.prototxt"])
def test_solvers_name_a_net_that_builds(solver, data_tree, monkeypatch):
    from msfnet_caffe.solver import read_solver_parameter

    monkeypatch.chdir(data_tree)  # Caffe resolves net paths against the current directory
    spec = read_solver_parameter(Path("prototxt") / solver)
    phase, level, stages = spec.train_net.net_state(spec.train_net.load())
    net = Net(spec.train_net.load(), phase, level=level, stages=stages)
    assert net.name == "msfnet" and net.loss_weights and net.layer_names[0] == "data_train"


def test_msfnets_deep_levels_take_im2col_gemm_at_the_demo_size():
    """At batch 2 x 128 x 256 the 2 x 4 and 4 x 8 levels (at most GEMM_COLUMNS_MAX output pixels of a
    Convolution, input pixels of a Deconvolution, in the batch) take Caffe's im2col + GEMM; the rest stays on
    oneDNN or the few-output operator."""
    from msfnet_caffe.layers.base_conv import BaseConvolutionLayer
    from msfnet_caffe.ops import GEMM_COLUMNS_MAX

    net = build("msfnet_train.prototxt", batch=2, height=128, width=256)
    taking = set()
    for name, layer in zip(net.layer_names, net.layers):
        if isinstance(layer, BaseConvolutionLayer):
            bottom, top = net.blob_shapes[layer.spec.bottoms[0]], net.blob_shapes[layer.spec.tops[0]]
            if layer.takes_im2col_gemm(bottom):
                taking.add(name)
                pixels = bottom if layer.reverse_dimensions else top
                assert pixels[0] * pixels[2] * pixels[3] <= GEMM_COLUMNS_MAX, name
    assert {"conv6", "conv6_1", "conv5_1", "upconv5", "upconv4", "conv_5a", "upsample_5a", "iconv5"} <= taking
    assert not {"conv_1a", "iconv0", "sgrm1_conv1", "upconv0", "conv4_1", "upconv3", "predict_disp0"} & taking
