"""Datasets on tiny real-layout trees: listing, sample assembly, crops, targets, list files, bad data (each a
DataError naming the file); the CRL filter and the committed KITTI 2015 split."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from msfnet_caffe.data import lists
from msfnet_caffe.cli import main as cli_main
from msfnet_caffe.data.datasets import KITTI2015, FlyingThings3D, SampleFiles, StereoDataset
from msfnet_caffe.data.formats import DataError, read_list_file, write_image, write_pfm
from msfnet_caffe.data.sampling import centre_origin, crop_origin, epoch_order
from msfnet_caffe.data.testing import write_kitti_tree, write_sceneflow_tree

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def sceneflow(tmp_path):
    return tmp_path, write_sceneflow_tree(tmp_path)


@pytest.fixture
def kitti(tmp_path):
    return tmp_path, write_kitti_tree(tmp_path)


def chw(image):
    return torch.from_numpy(image.astype(np.float32).transpose(2, 0, 1))


def test_sceneflow_lists_and_assembles_full_frames(sceneflow):
    root, arrays = sceneflow
    data = FlyingThings3D(root, "TRAIN", "clean")
    assert [s.id for s in data.samples] == sorted(i for i in arrays if i.startswith("TRAIN"))
    assert data.available_targets == ("disparity",) and len(data) == 4
    sample = data[2]
    expected = arrays[sample["id"]]
    assert sample["index"] == 2 and set(sample) == {"left", "right", "disparity", "index", "id"}
    assert torch.equal(sample["left"], chw(expected["left"])) and torch.equal(sample["right"], chw(expected["right"]))
    assert sample["disparity"].shape == (1, 24, 40) and sample["disparity"].dtype == torch.float32
    assert torch.equal(sample["disparity"][0], torch.from_numpy(expected["disparity"]))
    final = FlyingThings3D(root, "TRAIN", "final").get(2)
    assert torch.equal(final["left"], 255 - sample["left"])  # the final pass's files
    assert [s.id for s in FlyingThings3D(root, "TEST").samples] == sorted(i for i in arrays if i.startswith("TEST"))


def test_crops_random_are_a_function_of_seed_epoch_index_and_centre_is_fixed(sceneflow):
    root, arrays = sceneflow
    data = FlyingThings3D(root, crop_size=(16, 24), random_crop=True, seed=5)
    full = FlyingThings3D(root)
    for index in range(len(data)):
        for epoch in (0, 1):
            y0, x0 = crop_origin(5, epoch, index, (24, 40), (16, 24))
            sample = data.get(index, epoch)
            reference = full.get(index)
            for key in ("left", "right", "disparity"):
                assert torch.equal(sample[key], reference[key][:, y0:y0 + 16, x0:x0 + 24]), (index, epoch, key)
    corners = {crop_origin(5, e, i, (24, 40), (16, 24)) for e in range(4) for i in range(4)}
    assert len(corners) > 8 and all(0 <= y <= 8 and 0 <= x <= 16 for y, x in corners)
    assert crop_origin(5, 1, 2, (24, 40), (16, 24)) == crop_origin(5, 1, 2, (24, 40), (16, 24))
    centred = FlyingThings3D(root, crop_size=(16, 24)).get(1, epoch=7)
    assert centre_origin((24, 40), (16, 24)) == (4, 8)
    assert torch.equal(centred["left"], full.get(1)["left"][:, 4:20, 8:32])
    with pytest.raises(DataError, match="is 24x40 \\(HxW\\), smaller than the crop 32x24"):
        FlyingThings3D(root, crop_size=(32, 24)).get(0)


def test_epoch_order():
    assert epoch_order(0, 3, 5, shuffle=False).tolist() == [0, 1, 2, 3, 4]
    orders = [epoch_order(7, e, 50, shuffle=True) for e in range(3)]
    assert all(sorted(o.tolist()) == list(range(50)) for o in orders)
    assert not np.array_equal(orders[0], orders[1]) and np.array_equal(orders[2], epoch_order(7, 2, 50, True))
    assert not np.array_equal(orders[0], epoch_order(8, 0, 50, True))


def test_kitti_targets_and_nan(kitti):
    root, arrays = kitti
    data = KITTI2015(root, "training")
    assert data.available_targets == ("disparity", "disparity_noc", "obj_map")
    sample = data.get(1)
    expected = arrays["training/000001_10"]
    assert sample["id"] == "training/000001_10"
    for key in ("disparity", "disparity_noc"):
        torch.testing.assert_close(sample[key][0], torch.from_numpy(expected[key]), equal_nan=True)
    assert torch.isnan(sample["disparity"]).float().mean() > 0.2
    assert torch.equal(sample["obj_map"][0], torch.from_numpy(expected["obj_map"].astype(np.float32)))
    only = KITTI2015(root, targets=("disparity",)).get(0)
    assert set(only) == {"left", "right", "disparity", "index", "id"}
    testing = KITTI2015(root, "testing")
    assert testing.available_targets == () and set(testing.get(0)) == {"left", "right", "index", "id"}
    with pytest.raises(ValueError, match="KITTI2015 has no disparity \\(it has: no ground truth\\)"):
        KITTI2015(root, "testing", targets=("disparity",))


def test_list_files_select_samples_and_errors_name_file_and_line(sceneflow, kitti, tmp_path):
    root, arrays = sceneflow
    listing = tmp_path / "list.txt"
    listing.write_text("# two\nTEST/A/0000/0006\nTRAIN/B/0000/0007\n")
    assert [s.id for s in FlyingThings3D(root, list_file=listing).samples] == ["TEST/A/0000/0006",
                                                                               "TRAIN/B/0000/0007"]
    for text, message in [("TRAIN/A/0000/0006\nTRAIN/A/0000/0006\n", "list.txt:2: 'TRAIN/A/0000/0006' is listed "
                                                                     "again \\(first on line 1\\)"),
                          ("TRAIN/A/0000/0006\ntraining/000000_10\n", "list.txt:2: 'training/000000_10' is not a "
                                                                      "sample id of this dataset"),
                          ("# nothing\n", "list.txt: lists no samples")]:
        listing.write_text(text)
        with pytest.raises(DataError, match=message):
            FlyingThings3D(root, list_file=listing)
    listing.write_text("training/000001_10\ntesting/000000_10\n")
    with pytest.raises(DataError, match="mixes training and testing"):
        KITTI2015(kitti[0], list_file=listing)
    listing.write_text("TRAIN/C/0009/0009\n")  # listed, but its files are missing
    data = FlyingThings3D(root, list_file=listing)
    with pytest.raises(DataError, match="frames_cleanpass/TRAIN/C/0009/left/0009.png: no such file"):
        data.get(0)


def test_missing_roots_and_empty_splits(tmp_path):
    with pytest.raises(DataError, match="nowhere: no such directory"):
        FlyingThings3D(tmp_path / "nowhere")
    with pytest.raises(DataError, match="frames_cleanpass/TRAIN: no samples found"):
        FlyingThings3D(tmp_path)
    with pytest.raises(DataError, match="training/image_2: no samples found"):
        KITTI2015(tmp_path)
    with pytest.raises(ValueError, match="split must be one of TRAIN, TEST"):
        FlyingThings3D(tmp_path, "VAL")


def test_bad_samples_name_the_file(sceneflow):
    root, _ = sceneflow
    data = FlyingThings3D(root)
    files = data.samples[0]
    write_image(files.right, np.zeros((24, 39, 3), np.uint8))
    with pytest.raises(DataError, match=f"{files.right}: is 24x39 \\(HxW\\), but the left image {files.left} is "
                                        f"24x40"):
        data.get(0)
    files = data.samples[1]
    write_pfm(files.disparity, np.zeros((23, 40), np.float32))
    with pytest.raises(DataError, match=f"{files.disparity}: is 23x40 \\(HxW\\), but the left image"):
        data.get(1)
    bad = np.ones((24, 40), np.float32)
    bad[3, 4], bad[5, 6], bad[7, 8] = np.nan, np.inf, -np.inf
    files = data.samples[2]
    write_pfm(files.disparity, bad)
    with pytest.raises(DataError, match=f"{files.disparity}: 3 non-finite disparities \\(1 NaN, 2 inf\\), first at "
                                        f"row 3"):
        data.get(2)
    write_pfm(files.disparity, np.ones((24, 40, 3), np.float32))
    with pytest.raises(DataError, match="a disparity PFM has one channel \\(Pf\\), this one has 3"):
        data.get(2)
    files = data.samples[3]
    files.left.write_bytes(files.left.read_bytes()[:100])
    with pytest.raises(DataError, match=f"{files.left}: truncated PNG"):
        data.get(3)


def test_full_frames_of_another_size_are_refused_when_a_frame_size_is_set(sceneflow):
    root, _ = sceneflow
    data = FlyingThings3D(root, frame_size=(24, 40))
    data.get(0)
    data.frame_size = (24, 41)
    with pytest.raises(DataError, match="is 24x40 \\(HxW\\), but the frames of this set are 24x41"):
        data.get(0)


def test_base_class_argument_checks(tmp_path):
    files = [SampleFiles("x", tmp_path / "l.png", tmp_path / "r.png")]
    with pytest.raises(ValueError, match="no samples"):
        StereoDataset([])
    with pytest.raises(ValueError, match="random_crop needs a crop_size"):
        StereoDataset(files, random_crop=True)
    with pytest.raises(ValueError, match="crop_size must be"):
        StereoDataset(files, crop_size=(0, 4))


def test_crl_filter_and_list(tmp_path):
    arrays = write_sceneflow_tree(tmp_path, {"TRAIN": 5}, height=8, width=10)
    ids = sorted(arrays)
    fractions = {ids[0]: 0.25, ids[1]: 0.26, ids[2]: 1.0, ids[3]: 0.0}  # ids[4]: none above 300 (max 20)
    for sample_id, fraction in fractions.items():
        disparity = np.full((8, 10), 10.0, np.float32)
        disparity.flat[: int(round(fraction * 80))] = 300.5
        disparity.flat[-1] = 300.0  # exactly 300 is not above it
        write_pfm(FlyingThings3D.files_of(tmp_path, sample_id, "clean").disparity, disparity)
    result = lists.crl_filter(tmp_path, "TRAIN")
    assert result.kept == [ids[0], ids[3], ids[4]] and result.dropped == [ids[1], ids[2]] and not result.bad
    assert lists.crl_filter(tmp_path, "TRAIN", workers=2).kept == result.kept
    out = tmp_path / "lists" / "train.txt"
    assert cli_main(["crl-filter", "--root", str(tmp_path), "--split", "TRAIN", "--out", str(out)]) == 0
    assert [s.id for s in FlyingThings3D(tmp_path, list_file=out).samples] == result.kept
    assert "kept 3 of 5 (dropped 2, unreadable 0)" in out.read_text()
    broken = FlyingThings3D.files_of(tmp_path, ids[3], "clean").disparity
    broken.write_bytes(broken.read_bytes()[:-4])
    with pytest.raises(DataError, match=f"{broken}: truncated"):
        lists.crl_filter(tmp_path, "TRAIN")
    skipping = lists.crl_filter(tmp_path, "TRAIN", skip_bad=True)
    assert skipping.kept == [ids[0], ids[4]] and [b[0] for b in skipping.bad] == [ids[3]]
    assert cli_main(["crl-filter", "--root", str(tmp_path), "--split", "TRAIN", "--out", str(out)]) == 1


def test_committed_kitti_split_regenerates(tmp_path):
    train, val = lists.kitti2015_split()
    assert len(train) == 160 and len(val) == 40 and not set(train) & set(val)
    assert sorted(train + val) == [f"training/{i:06d}_10" for i in range(200)]
    assert lists.kitti2015_split(lists.KITTI2015_SPLIT_SEED + 1) != (train, val)
    assert cli_main(["kitti-split", "--out-dir", str(tmp_path)]) == 0
    for name in ("kitti2015_train.txt", "kitti2015_val.txt"):
        assert (tmp_path / name).read_bytes() == (REPO / "prototxt" / name).read_bytes(), name
    assert [i for i, _ in read_list_file(REPO / "prototxt" / "kitti2015_val.txt")] == val
