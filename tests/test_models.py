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

    for variant, stacks in [("msfnet_1stack", 1), ("msfnet_2stacks", 2), ("msfnet", 3)]:
        types = layer_types(net_of(variant))
        assert types.count("DisparityWarp") == stacks, variant


def test_training_losses_cover_every_prediction():
    net = build("msfnet_train.prototxt")
    expected = {f"loss_predict_disp{s}" for s in range(7)} | {"loss_disp", "loss_sgrm1_disp", "loss_sgrm2_disp"}
    assert set(net.loss_weights) == expected
    assert net.loss_weights["loss_disp"] == 1.0 and net.loss_weights["loss_predict_disp6"] == 0.015625
    assert net.layer("disp_gt_predict_disp3").spec.type == "Downsample"
    assert net.layer("loss_disp").spec.bottoms == ("disp", "disp_gt")
    dispnet = build("dispnetc_train.prototxt")
    assert set(dispnet.loss_weights) == {f"loss_predict_disp{s}" for s in range(1, 7)}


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
    """The data the training files name, relative to a working directory: a Scene Flow frame per split with its
    list files, two KITTI training frames with a list file, and a small synthetic set, each of the real size."""
    from msfnet_caffe.data.formats import write_list_file
    from msfnet_caffe.data.synthetic import generate
    from msfnet_caffe.data.testing import write_kitti_tree, write_sceneflow_tree

    root = tmp_path_factory.mktemp("work")
    written = write_sceneflow_tree(root / "data" / "FlyingThings3D", {"TRAIN": 1, "TEST": 1}, height=540, width=960)
    for split in ("train", "test"):
        write_list_file(root / "data" / f"sceneflow_{split}.txt",
                        [i for i in written if i.startswith(split.upper())])
    kitti = write_kitti_tree(root / "data" / "kitti2015", training=2, testing=0, height=375, width=1242)
    for name in ("kitti2015_train.txt", "kitti2015_val.txt"):
        write_list_file(root / "prototxt" / name, sorted(kitti))
    generate(root / "data" / "synthetic", train=2, test=1, height=256, width=512, seed=0, workers=1)
    for path in PROTOTXT.glob("*.prototxt"):
        (root / "prototxt" / path.name).write_text(path.read_text())
    return root


@pytest.mark.parametrize("file_name, crop, test_crop", [
    ("msfnet_train.prototxt", (384, 768), (512, 960)), ("dispnetc_train.prototxt", (384, 768), (512, 960)),
    ("msfnet_no_guidance_train.prototxt", (384, 768), (512, 960)),
    ("msfnet_train_kitti.prototxt", (320, 768), (320, 1216)),
    ("msfnet_train_synthetic.prototxt", (128, 256), (256, 512))])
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
