"""``msfnet-caffe test``: on a pair list, the synthetic set, a Scene Flow tree and a KITTI tree, every CSV value
equals metrics.py on the same predictions (the net through DisparityPredictor, SGBM / BM through
classical.py); the table layout; the masks; one-line errors."""
from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
from test_infer import write_pair, write_tiny_net

from msfnet_caffe.classical import BMConfig, SGBMConfig, bm_disparity, sgbm_disparity
from msfnet_caffe.cli.command_line import main
from msfnet_caffe.data import KITTI2015, FlyingThings3D, SyntheticStereo
from msfnet_caffe.data.synthetic import generate
from msfnet_caffe.data.testing import write_kitti_tree, write_sceneflow_tree
from msfnet_caffe.cli.evaluate import KITTI_SPLIT_FILES, dataset_samples, evaluate, make_protocol
from msfnet_caffe.inference import DisparityPredictor
from msfnet_caffe.metrics import KittiAccumulator, KittiMetrics, MetricAccumulator
from msfnet_caffe.cli.predict import make_methods

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, one_thread):
    folder = tmp_path_factory.mktemp("tiny")
    model, weights = write_tiny_net(folder)
    return {"model": model, "weights": weights, "predictor": DisparityPredictor(model, weights)}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "set"
    generate(root, train=0, test=3, height=64, width=128, seed=0, workers=1)
    return root


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def assert_row_equals(row: dict, expected: dict) -> None:
    for key, value in expected.items():
        got = float(row[key])
        assert got == value or (math.isnan(got) and math.isnan(value)), (key, got, value)


def as_uint8(image: np.ndarray) -> np.ndarray:
    return image.astype(np.uint8)


def test_pair_list_net_and_sgbm_columns_equal_metrics_py(tiny, tmp_path, capsys):
    # Different sizes, so the image mean and the pooled value differ.
    written = [write_pair(tmp_path, f"p{k}", height, width, index=k) for k, (height, width) in enumerate(
        ((64, 128), (48, 112)))]
    listing = tmp_path / "pairs.txt"
    listing.write_text("".join(f"{w['left']} {w['right']} {w['gt']}\n" for w in written))
    table = tmp_path / "metrics.csv"
    code, out, err = run(capsys, "test", "--model", tiny["model"], "--weights", tiny["weights"], "--method",
                         "net,sgbm", "--method", "bm", "--pairs", listing, "--classical-max-disparity", "48",
                         "--csv", table)
    assert code == 0, err
    expected = {label: MetricAccumulator(interpolate_missing=True) for label in ("tiny_deploy", "SGBM", "BM")}
    for w in written:
        pair, names = w["pair"], [f"p{written.index(w)}"]
        expected["tiny_deploy"].update(tiny["predictor"].predict(pair.left.astype(np.float32),
                                                                 pair.right.astype(np.float32)),
                                       pair.disparity, names=names)
        expected["SGBM"].update(sgbm_disparity(pair.left, pair.right, SGBMConfig(max_disparity=48)), pair.disparity,
                                names=names)
        expected["BM"].update(bm_disparity(pair.left, pair.right, BMConfig(max_disparity=48), bgr=True),
                              pair.disparity, names=names)
    rows = read_csv(table)
    assert [(r["kind"], r["image"], r["method"]) for r in rows] == [
        (kind, image, label) for label in ("tiny_deploy", "SGBM", "BM")
        for kind, image in (("image", "p0"), ("image", "p1"), ("mean", ""), ("pooled", ""))]
    for row in rows:
        accumulator = expected[row["method"]]
        metrics = {"image": lambda: accumulator.images[int(row["image"][1])].metrics,
                   "mean": accumulator.image_mean, "pooled": accumulator.summary}[row["kind"]]()
        assert_row_equals(row, metrics.as_row())
    assert float(rows[4]["density"]) < 1.0 and float(rows[0]["density"]) == 1.0  # SGBM rejects pixels, the net not

    lines = out.splitlines()
    assert lines[0].startswith("Testing tiny_deploy, SGBM, BM on 2 image(s) of pair list")
    assert lines[2].split() == [">3px(%)", "EPE"] * 3
    assert lines[3].split()[0] == "p0" and len(lines[3].split()) == 7
    summary = lines.index(next(line for line in lines if line.startswith("Summary: mean of 2 image(s)")))
    assert lines[summary + 1].split() == ["Method", ">3px(%)", "EPE", "Density(%)", "s/image"]
    for offset, label in enumerate(("tiny_deploy", "SGBM", "BM"), start=2):
        mean = expected[label].image_mean().all
        cells = lines[summary + offset].split()
        assert cells[:4] == [label, f"{mean.bad[3.0]:.2f}", f"{mean.epe:.3f}", f"{100 * mean.density:.2f}"]


def test_synthetic_set_with_iterations_and_mask(tiny, synthetic, tmp_path, capsys):
    table = tmp_path / "s.csv"
    code, out, err = run(capsys, "test", "--model", tiny["model"], "--weights", tiny["weights"], "--dataset",
                         "synthetic", "--root", synthetic, "--iterations", "2", "--max-disparity", "20", "--csv", table)
    assert code == 0, err
    dataset = SyntheticStereo(synthetic, "TEST")
    accumulator = MetricAccumulator(max_disparity=20.0, interpolate_missing=True)
    for index in range(2):
        sample = dataset.get(index)
        left, right = (sample[v].numpy().transpose(1, 2, 0) for v in ("left", "right"))
        accumulator.update(tiny["predictor"].predict(left, right), sample["disparity"], names=[sample["id"]])
    rows = read_csv(table)
    assert [r["image"] for r in rows if r["kind"] == "image"] == ["TEST/A/0000/0000", "TEST/A/0000/0001"]
    gt = dataset.get(0)["disparity"].numpy()
    assert int(rows[0]["pixels"]) == int(((gt > 0) & (gt < 20)).sum()) < gt.size  # the mask applies
    assert_row_equals(rows[2], accumulator.image_mean().as_row())
    assert "valid ground truth 0 < d < 20 px" in out.splitlines()[0]


class TerminalStream(io.StringIO):
    """A captured stream that says it is a terminal, so progress bars are drawn in place on it."""

    def isatty(self) -> bool:
        return True


def render_terminal(text: str) -> list[str]:
    """The lines a terminal shows for ``text``: ``\\r`` returns to column 0, ``ESC[K`` erases to the end of the
    line, other characters overwrite the cell under the cursor."""
    lines, line, column = [], [], 0
    index = 0
    while index < len(text):
        if text.startswith("\x1b[K", index):
            del line[column:]
            index += 3
            continue
        char = text[index]
        if char == "\r":
            column = 0
        elif char == "\n":
            lines.append("".join(line))
            line, column = [], 0
        else:
            line[column:column + 1] = [char]
            column += 1
        index += 1
    return lines + (["".join(line)] if line else [])


def timeless(lines: list[str]) -> list[str]:
    """The table's lines without the summary's s/image column (the one figure that differs between runs)."""
    start = next(i for i, line in enumerate(lines) if line.startswith("Summary"))
    return lines[:start + 2] + [line.rsplit(None, 1)[0] for line in lines[start + 2:]]


BAR_LINE = re.compile(r"\[\s*(\d+)/(\d+)\]\s+\d+% \|[#.]{24}\| \S+ pair/s ETA \S+ ")


def test_test_draws_a_progress_bar_on_stderr_apart_from_the_table(synthetic, capsys):
    argv = ["test", "--method", "sgbm", "--classical-max-disparity", "48", "--dataset", "synthetic", "--root",
            synthetic]
    code, plain, err = run(capsys, *argv)
    assert code == 0 and err == ""  # captured stderr is no terminal: no bar unless asked for
    code, table, err = run(capsys, *argv, "--progress")
    assert code == 0 and timeless(table.splitlines()) == timeless(plain.splitlines())  # the bar is on stderr only
    lines = err.splitlines()
    assert lines and all(BAR_LINE.match(line) for line in lines), err
    assert lines[-1].startswith("[3/3] 100% |####") and lines[-1].endswith(" TEST/A/0000/0002")
    code, table, err = run(capsys, *argv, "--no-progress")
    assert code == 0 and timeless(table.splitlines()) == timeless(plain.splitlines()) and err == ""


def test_progress_bar_and_rows_share_a_terminal_without_mixing(synthetic, capsys):
    argv = ["--method", "sgbm", "--classical-max-disparity", "48", "--dataset", "synthetic", "--root", synthetic]
    code, plain, _ = run(capsys, "test", *argv)
    terminal = TerminalStream()
    samples = dataset_samples(SyntheticStereo(synthetic, "TEST"))
    evaluate(samples, make_methods(["sgbm"], classical_max_disparity=48), make_protocol("sceneflow"), title=f"synthetic TEST at {synthetic}",
             total=3, out=terminal, err=terminal)  # progress=None: drawn, since the stream is a terminal
    drawn = terminal.getvalue()
    assert "\r\x1b[K[1/3]" in drawn and "\r\x1b[K[3/3]" in drawn  # redrawn in place
    screen = render_terminal(drawn)
    bars = [line for line in screen if BAR_LINE.match(line)]
    assert len(bars) == 1 and bars[0].startswith("[3/3] 100%")  # in place: only the last state stays
    # Every row whole and in order, the bar's last state between the rows and the summary.
    assert timeless([line for line in screen if line not in bars]) == timeless(plain.splitlines())
    rows = plain.splitlines()
    assert screen.index(bars[0]) == next(i for i, line in enumerate(rows) if line.startswith("Summary"))


def test_scene_flow_final_pass_and_an_empty_mask(tiny, tmp_path, capsys):
    root = tmp_path / "ft3d"
    write_sceneflow_tree(root, {"TEST": 2}, height=24, width=40)
    table = tmp_path / "f.csv"
    code, out, err = run(capsys, "test", "--model", tiny["model"], "--weights", tiny["weights"], "--dataset",
                         "sceneflow", "--root", root, "--pass", "final", "--csv", table)
    assert code == 0, err
    dataset = FlyingThings3D(root, "TEST", "final")
    accumulator = MetricAccumulator(interpolate_missing=True)
    for index in range(2):
        sample = dataset.get(index)
        left, right = (sample[v].numpy().transpose(1, 2, 0) for v in ("left", "right"))
        accumulator.update(tiny["predictor"].predict(left, right), sample["disparity"])
    assert_row_equals(read_csv(table)[3], accumulator.summary().as_row())
    # No ground truth below the maximum: NaN in the CSV, '-' in the table, nothing raises.
    code, out, err = run(capsys, "test", "--method", "sgbm", "--classical-max-disparity", "16", "--dataset",
                         "sceneflow", "--root", root, "--max-disparity", "0.001", "--csv", table)
    assert code == 0, err
    rows = read_csv(table)
    assert rows[0]["pixels"] == "0" and rows[0]["epe"] == "nan"
    assert out.splitlines()[3].split()[1:] == ["-", "-"]


def test_kitti_tree_is_measured_as_the_devkit(tiny, tmp_path, capsys):
    root = tmp_path / "kitti"
    written = write_kitti_tree(root, training=3, testing=0, height=40, width=80)
    listing = tmp_path / "val.txt"
    listing.write_text("training/000000_10\ntraining/000002_10\n")
    table = tmp_path / "k.csv"
    code, out, err = run(capsys, "test", "--model", tiny["model"], "--weights", tiny["weights"], "--method", "net,sgbm",
                         "--classical-max-disparity", "32", "--dataset", "kitti2015", "--root", root, "--list-file",
                         listing, "--csv", table)
    assert code == 0, err
    accumulators = {"tiny_deploy": KittiAccumulator(), "SGBM": KittiAccumulator()}
    for name in ("000000_10", "000002_10"):
        arrays = written[f"training/{name}"]
        left, right = arrays["left"].astype(np.float32), arrays["right"].astype(np.float32)
        sgbm = sgbm_disparity(arrays["left"], arrays["right"], SGBMConfig(max_disparity=32))
        for label, disparity in (("tiny_deploy", tiny["predictor"].predict(left, right)), ("SGBM", sgbm)):
            accumulators[label].update(disparity, arrays["disparity"], arrays["disparity_noc"],
                                       obj_map=arrays["obj_map"], names=[f"training/{name}"])
    rows = read_csv(table)
    assert [r["image"] for r in rows[:2]] == ["training/000000_10", "training/000002_10"]
    for row in rows:
        accumulator = accumulators[row["method"]]
        if row["kind"] == "image":
            image = accumulator.images[[i.name for i in accumulator.images].index(row["image"])]
            expected = KittiMetrics(image.all, image.noc)
        elif row["kind"] == "pooled":
            expected = accumulator.summary()
        else:
            expected = KittiMetrics(accumulator.occ.image_mean(), accumulator.noc.image_mean())
        assert_row_equals(row, expected.as_row())
    lines = out.splitlines()
    header = next(k for k, line in enumerate(lines) if line.startswith("Summary: pooled over all pixels of 2 image(s)"))
    assert lines[header + 1].split() == ["All", "Noc"]
    assert lines[header + 2].split() == ["Method"] + ["D1-bg", "D1-fg", "D1-all"] * 2 + ["Density(%)", "s/image"]
    pooled = accumulators["tiny_deploy"].summary()
    assert lines[header + 3].split()[:7] == ["tiny_deploy"] + [
        f"{region.d1:.2f}" for metrics in (pooled.all, pooled.noc) for region in (metrics.bg, metrics.fg, metrics.all)]


def test_kitti_default_split_is_the_committed_validation_list():
    assert KITTI_SPLIT_FILES["val"].is_file() and KITTI_SPLIT_FILES["train"].is_file()
    ids = [line for line in KITTI_SPLIT_FILES["val"].read_text().splitlines() if line and not line.startswith("#")]
    assert len(ids) == 40 and all(re.fullmatch(r"training/\d{6}_10", i) for i in ids)
    assert make_protocol("kitti").name == "kitti" and make_protocol("sceneflow").max_disparity == 192.0
    assert make_protocol("sceneflow", full_range=True).max_disparity is None
    assert KITTI2015.ID_PATTERN.fullmatch(ids[0])


@pytest.mark.parametrize("argv, message", [
    ([], r"give a dataset \(--dataset with --root\) or --pairs LIST"),
    (["--dataset", "synthetic"], r"--dataset synthetic needs --root DIR"),
    (["--method", "net", "--pairs", "{pairs}"], r"--method net needs --model"),
    (["--model", "{model}", "--pairs", "{pairs}"], r"--weights is required with a model"),
    (["--model", "{model}", "--weights", "{model}.missing", "--pairs", "{pairs}"], r"no such weights file"),
    (["--method", "sgbm,sift", "--pairs", "{pairs}"], r"unknown method 'sift' \(known: net, sgbm, bm\)"),
    (["--method", "sgbm", "--pairs", "{pairs}"], r"pairs.txt:1: no ground-truth column"),
    (["--method", "sgbm", "--pairs", "{pairs}", "--iterations", "0"], r"--iterations must be at least 1"),
    (["--method", "sgbm", "--pairs", "{pairs}", "--csv", "{tmp}/no/such/dir/x.csv"], r"no such directory for the CSV"),
    (["--method", "sgbm", "--dataset", "kitti2015", "--root", "{kitti}"],
     r"training/image_2/000004_10.png: no such file \(of sample training/000004_10\)"),
    (["--method", "sgbm", "--dataset", "kitti2015", "--root", "{kitti}", "--split", "testing"],
     r"have no ground truth"),
    (["--method", "sgbm", "--dataset", "kitti2015", "--root", "{kitti}", "--full-range"], r"without a maximum"),
    (["--method", "sgbm", "--dataset", "synthetic", "--root", "{tmp}"], r"not a synthetic stereo set"),
    (["--method", "sgbm", "--dataset", "sceneflow", "--root", "{tmp}", "--split", "VAL"], r"must be TRAIN or TEST"),
])
def test_errors_are_one_line_before_any_work(tiny, tmp_path, capsys, argv, message):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    write_kitti_tree(tmp_path / "kitti", training=2, testing=0)
    names = {"pairs": pairs, "model": tiny["model"], "tmp": tmp_path, "kitti": tmp_path / "kitti"}
    code, out, err = run(capsys, "test", *[a.format(**names) for a in argv])
    assert code == 1 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("msfnet-caffe: error: ")
    assert re.search(message, err), err
