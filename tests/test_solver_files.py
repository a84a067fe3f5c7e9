"""Every solver file of prototxt/ (``solver_*.prototxt``, so a new one is covered when it is added) trains the
net and reads the data that docs/training.md's solver tables and the file's own header name for it.

Each solver is run as ``msfnet-caffe train --gpu cpu`` would run it, in a temporary working directory (the
files' paths are relative to the current directory, as in Caffe) that holds fixture data in the layout of each
dataset (``msfnet_caffe.data.testing.write_training_data``): one training iteration (``solve()`` with max_iter
1), then one forward of each of its test nets, or, for a solver without any, of its net's TEST phase. After the
run, each StereoData layer of those nets is asked what it opened: the dataset class, root, split or list file
(with the ids read from it), and how many samples it delivered.

To take seconds on the CPU (MSFNet takes 15 to 30 s per iteration at 384 x 768 here), the copies that run differ
from the committed files in these fields only: in the nets, each StereoData layer's crop_height / crop_width
(128 x 128, the smallest crop MSFNet takes: its 1/64 prediction must be 2 x 2 for the Downsample of the ground
truth), batch_size (1) and num_workers (0: worker processes take seconds to start); in the solver, max_iter (1),
snapshot (0) and snapshot_after_train (false). Everything else (dataset, root, split, list_file, the wiring,
the schedule) is the committed files'.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from msfnet_caffe.data.datasets import KITTI2015, FlyingThings3D, SyntheticStereo
from msfnet_caffe.data.testing import write_training_data
from msfnet_caffe.net import Net
from msfnet_caffe.proto import Message, parse_file, to_text
from msfnet_caffe.solver import Solver, read_solver_parameter

# One thread: on the busy 2-core machine a second OpenMP thread made an iteration up to 8x slower, not faster.
pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent
SOLVER_FILES = sorted(path.name for path in (REPO / "prototxt").glob("solver_*.prototxt"))

CROP = (128, 128)
FRAME = (128, 192)  # fixture frames: at least the crop, and multiples of 64 in case a net reads full frames

DATASET_CLASSES = {"SCENEFLOW": FlyingThings3D, "KITTI2015": KITTI2015, "SYNTHETIC": SyntheticStereo}
# How a solver's title line (its first line) names each dataset.
TITLE_NAMES = {"Scene Flow": "SCENEFLOW", "KITTI": "KITTI2015", "synthetic": "SYNTHETIC"}


@dataclass(frozen=True)
class ReadmeRow:
    """One row of README's solver table. ``samples`` and ``crops`` by phase: ("list_file", path) or ("split",
    name), and (height, width)."""

    solver: str
    net: str
    dataset: str
    root: str
    samples: dict[str, tuple[str, str]]
    crops: dict[str, tuple[int, int]]


def readme_rows() -> dict[str, ReadmeRow]:
    """docs/training.md's solver tables (solver -> net -> dataset; dataset -> root, samples, crops), by solver
    file name."""
    datasets, solvers = {}, []
    for line in (REPO / "docs" / "training.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| `solver_"):
            solver, net, dataset = cells
            solvers.append((solver.strip("`"), net.strip("`"), dataset))
        elif len(cells) == 4 and cells[0] in DATASET_CLASSES:
            dataset, root, samples, crops = cells
            found = re.findall(r"`([^`]+)`|split (\w+)", samples)
            sizes = re.findall(r"(\d+)×(\d+)", crops)
            assert len(found) == 2 and len(sizes) == 2, f"docs/training.md: TRAIN and TEST each in {line!r}"
            datasets[dataset] = (root.strip("`"), found, sizes)
    rows = {}
    for solver, net, dataset in solvers:
        assert dataset in datasets, f"docs/training.md: no row for the dataset {dataset} of {solver}"
        root, found, sizes = datasets[dataset]
        rows[solver] = ReadmeRow(
            solver=f"prototxt/{solver}", net=f"prototxt/{net}", dataset=dataset, root=root,
            samples={phase: ("list_file", listed) if listed else ("split", split)
                     for phase, (listed, split) in zip(("TRAIN", "TEST"), found)},
            crops={phase: (int(h), int(w)) for phase, (h, w) in zip(("TRAIN", "TEST"), sizes)})
    return rows


README_ROWS = readme_rows()


def readme_row(solver_file: str) -> ReadmeRow:
    if solver_file not in README_ROWS:
        pytest.fail(f"docs/training.md's solver table has no row for prototxt/{solver_file}")
    return README_ROWS[solver_file]


def set_field(message: Message, name: str, value) -> None:
    """Sets every occurrence of a scalar field, or adds it."""
    entries = message.get_fields(name)
    for entry in entries:
        entry.value = value
    if not entries:
        message.add(name, value)


def write_small_net(net_path: str, workdir: Path) -> dict[str, tuple[int, int]]:
    """Writes ``workdir/net_path``: the committed net with every StereoData layer's crop (unless 0 x 0, full
    frames), batch size and worker count made small. Returns each data layer's crop as committed."""
    message = parse_file(REPO / net_path)
    committed = {}
    for layer in message.get_all("layer"):
        if layer.get("type") != "StereoData":
            continue
        param = layer["stereo_data_param"]
        crop = (param.get("crop_height", 0), param.get("crop_width", 0))
        committed[layer["name"]] = crop
        if crop != (0, 0):
            set_field(param, "crop_height", CROP[0])
            set_field(param, "crop_width", CROP[1])
        set_field(param, "batch_size", 1)
        set_field(param, "num_workers", 0)
    target = workdir / net_path
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(to_text(message))
    return committed


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A working directory with the fixture data at the paths the nets name; returns it and the ids of each list
    file written."""
    root = tmp_path_factory.mktemp("solver_files")
    lists = write_training_data(root, sceneflow_size=FRAME, kitti_size=FRAME, synthetic_size=FRAME)
    return root, lists


def test_readme_table_lists_every_solver_file():
    assert SOLVER_FILES, "no prototxt/solver_*.prototxt found"
    assert sorted(README_ROWS) == SOLVER_FILES, ("docs/training.md's solver table needs one row per "
                                                 "prototxt/solver_*.prototxt")
    for name, row in README_ROWS.items():
        assert row.solver == f"prototxt/{name}" and row.dataset in DATASET_CLASSES, row
        assert (REPO / row.net).is_file(), f"README: {row.net} does not exist"


@pytest.mark.parametrize("solver_file", SOLVER_FILES)
def test_solver_header_names_its_dataset_and_itself(solver_file):
    """The title line names the dataset README's row gives; the command in the comments runs this very file."""
    row = readme_row(solver_file)
    lines = (REPO / "prototxt" / solver_file).read_text().splitlines()
    title = lines[0]
    assert title.startswith("#"), f"{solver_file} starts with a comment saying what it trains"
    named = [dataset for words, dataset in TITLE_NAMES.items() if words in title]
    assert named == [row.dataset], f"{solver_file}'s title {title!r} names {named}, README says {row.dataset}"
    commands = re.findall(r"msfnet-caffe train --solver (\S+)", "\n".join(x for x in lines if x.startswith("#")))
    assert commands and set(commands) == {f"prototxt/{solver_file}"}, commands


def check_data_layers(net: Net, net_file: str, row: ReadmeRow, committed_crops: dict[str, tuple[int, int]],
                      lists: dict[str, list[str]], delivered: int) -> None:
    """Each StereoData layer of ``net`` (built from ``net_file``) opened the dataset, root and split or list file
    that README's row gives for the net's phase, has the crop README gives in the committed file
    (``committed_crops``, by layer name), and delivered ``delivered`` samples in the run."""
    phase = net.phase.name
    layers = [layer for layer in net.layers if layer.spec.type == "StereoData"]
    assert layers, f"{net_file} ({phase}) reads no StereoData"
    for layer in layers:
        where = f"{row.solver}: {net_file} {phase} layer '{layer.spec.name}'"
        dataset = layer.dataset
        assert layer.params.dataset.name == row.dataset, where
        assert type(dataset) is DATASET_CLASSES[row.dataset], where
        assert dataset.root == Path(row.root), where
        ids = [sample.id for sample in dataset.samples]
        kind, expected = row.samples[phase]
        if kind == "list_file":
            assert layer.params.list_file == expected, where
            assert ids == lists[expected], f"{where}: the samples are not those of {expected}"
        else:
            assert not layer.params.list_file and dataset.split == expected, where
            assert ids and all(i.startswith(f"{expected}/") for i in ids), where
        assert committed_crops[layer.spec.name] == row.crops[phase], f"{where}: crop in the committed file"
        assert dataset.crop_size == CROP and dataset.random_crop == (phase == "TRAIN"), where
        assert layer.batches.consumed == delivered, f"{where}: samples delivered in the run"


def forward_once(net: Net) -> None:
    with torch.no_grad():
        net()
    assert net.loss_weights and math.isfinite(net.loss().item()), f"{net.name} ({net.phase.name}): test loss"


@pytest.mark.parametrize("solver_file", SOLVER_FILES)
def test_solver_runs_an_iteration_on_the_net_and_data_readme_names(solver_file, workdir, monkeypatch):
    root, lists = workdir
    row = readme_row(solver_file)
    spec = read_solver_parameter(REPO / "prototxt" / solver_file)  # the committed file
    net_files = [spec.train_net.path, *(source.path for source in spec.test_nets)]
    assert net_files == [row.net] * len(net_files), f"{solver_file} trains and tests {net_files}, README: {row.net}"

    # The data checks below hold on their own: the nets copied are those the solver file names.
    committed_crops = {path: write_small_net(path, root) for path in net_files}
    solver_message = parse_file(REPO / "prototxt" / solver_file)
    for name, value in (("max_iter", 1), ("snapshot", 0), ("snapshot_after_train", False)):
        set_field(solver_message, name, value)
    (root / "prototxt" / solver_file).write_text(to_text(solver_message))
    monkeypatch.chdir(root)  # net paths and data roots are relative to the current directory, as in Caffe

    solver = Solver(f"prototxt/{solver_file}", device=torch.device("cpu"))
    solver.solve()
    assert solver.iter == 1 and math.isfinite(solver.smoothed_loss)
    p = spec.params
    train_file = spec.train_net.path
    # Batches are 1 sample, so a layer delivers one per forward: iter_size for the iteration, and one more for
    # solve()'s final display at iteration 1.
    check_data_layers(solver.net, train_file, row, committed_crops[train_file], lists,
                      delivered=p.iter_size + int(p.display > 0 and 1 % p.display == 0))
    if solver.test_nets:
        # solve() tested at iteration 0 with test_initialization and at 1 when test_interval divides it.
        tests_in_solve = int(p.test_initialization) + (1 % p.test_interval == 0) if p.test_interval else 0
        for index, (net, source) in enumerate(zip(solver.test_nets, spec.test_nets)):
            forward_once(net)  # one pass, not test_iter of them: the data layer is what is checked
            check_data_layers(net, source.path, row, committed_crops[source.path], lists,
                              delivered=1 + tests_in_solve * p.test_iter[index])
    else:  # no test nets: the net's TEST phase, once, so that its test data layer is run too
        test_net = Net(Path(train_file), "TEST")
        forward_once(test_net)
        check_data_layers(test_net, train_file, row, committed_crops[train_file], lists, delivered=1)
