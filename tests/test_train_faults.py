"""Training under faults, each injected into a real ``msfnet-caffe train`` process: an error with data workers
ends the run (and its workers) within seconds; a full disk at a snapshot is one line and leaves no partial
snapshot; a resume never lands on changed, cut or foreign files; two runs never share a snapshot prefix; a
diverging run stops before it snapshots inf or NaN; and the smaller cases (a side file that is not UTF-8, an
empty or cut solver state, a missing current_step, stale temporary files).

Every case checks the exit code, that the error is one ``msfnet-caffe: error:`` line without a traceback, and
that what was written before is still there."""
from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from subprocess_helpers import Command, descendants, wait_until_gone
from training_helpers import STEREO_NET, make_synthetic_set

from msfnet_caffe.files.caffemodel import (
    CaffeModelFormatError,
    encode_solverstate,
    read_caffemodel,
    read_solverstate,
)
from msfnet_caffe.files.protobuf_wire import Reader

TRAIN = ["msfnet_caffe", "train", "--solver", "solver.prototxt"]

# A net that needs no data: DummyData's Gaussian inputs and targets, a quadratic loss (so a huge rate diverges).
DUMMY_NET = """name: "tiny_dummy"
layer { name: "data" type: "DummyData" top: "x" top: "y"
  dummy_data_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } shape { dim: 2 dim: 4 dim: 8 dim: 8 }
                     data_filler { type: "gaussian" std: 1 } data_filler { type: "gaussian" std: 1 } } }
layer { name: "conv1" type: "Convolution" bottom: "x" top: "h"
  convolution_param { num_output: %(width)d kernel_size: 3 pad: 1 weight_filler { type: "msra" } } }
layer { name: "relu1" type: "ReLU" bottom: "h" top: "h" }
layer { name: "conv2" type: "Convolution" bottom: "h" top: "pred"
  convolution_param { num_output: 4 kernel_size: 3 pad: 1 weight_filler { type: "msra" } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "pred" bottom: "y" top: "loss" }
"""

SOLVER = """net: "net.prototxt"
type: "{type}"
base_lr: {base_lr}
lr_policy: "{policy}"
max_iter: {max_iter}
display: 1
snapshot: {snapshot}
snapshot_prefix: "run"
random_seed: 3
solver_mode: CPU
"""


def write_run(folder: Path, *, net: str = DUMMY_NET % {"width": 8}, type: str = "SGD", base_lr: float = 0.001,
              policy: str = "fixed", max_iter: int = 6, snapshot: int = 2, extra: str = "") -> Path:
    (folder / "net.prototxt").write_text(net)
    (folder / "solver.prototxt").write_text(SOLVER.format(type=type, base_lr=base_lr, policy=policy,
                                                          max_iter=max_iter, snapshot=snapshot) + extra)
    return folder


def run_to_end(folder: Path, *args: str, timeout: float = 120, **options) -> tuple[int, str]:
    """Runs ``train`` with ``args`` to its end: (exit code, stderr)."""
    with Command([*TRAIN, *args], cwd=folder, **options) as command:
        stderr = command.rest(timeout=timeout)
        return command.process.returncode, stderr


def error_line(stderr: str) -> str:
    """The run's one error line, checked: the last line, no traceback."""
    assert "Traceback" not in stderr, stderr
    last = stderr.rstrip("\n").splitlines()[-1]
    assert last.startswith("msfnet-caffe: error: "), stderr[-2000:]
    return last


def digests(folder: Path) -> dict[str, str]:
    return {path.name: hashlib.sha256(path.read_bytes()).hexdigest() for path in sorted(folder.glob("run_iter_*"))}


def temporaries(folder: Path) -> list[str]:
    return sorted(path.name for path in folder.glob(".*.tmp"))


def top_level_fields(data: bytes) -> list:
    """The top-level protobuf fields of a file's bytes (number, offset, end)."""
    return list(Reader(data, "<test>", CaffeModelFormatError).fields(0, len(data), "message"))


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    make_synthetic_set(root)
    return root


@pytest.fixture
def trained(tmp_path):
    """A finished run of the dummy net with snapshots at 2, 4 and 6, and their digests."""
    write_run(tmp_path)
    code, stderr = run_to_end(tmp_path)
    assert code == 0, stderr
    return tmp_path, digests(tmp_path)


# --- 1. an error in a run with data workers ------------------------------------------------------------------

def test_a_data_error_with_workers_ends_the_run_in_one_line_and_its_workers_go(tmp_path, synthetic_root):
    root = tmp_path / "data"
    shutil.copytree(synthetic_root, root)
    write_run(tmp_path, net=STEREO_NET.format(root=root, workers=2), type="Adam", max_iter=1000000, snapshot=0)
    with Command(TRAIN, cwd=tmp_path) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        workers = descendants(run.process.pid)
        assert len(workers) >= 3, workers  # the fork server and two loaders (and the resource tracker)
        (root / "frames_cleanpass").rename(root / "moved")
        start = time.monotonic()
        stderr = run.rest(timeout=60)
        took = time.monotonic() - start
    assert run.process.returncode == 1
    assert "no such file" in error_line(stderr)
    assert took < 30, f"the run took {took:.1f} s to end after its data error"
    left = wait_until_gone(workers, timeout=10)
    assert not left, f"workers still running 10 s after their run ended: {sorted(left)}"


# --- 2. a full disk at a snapshot ------------------------------------------------------------------------------

def test_a_snapshot_that_does_not_fit_is_one_line_and_leaves_no_partial_snapshot(tmp_path):
    # Adam's solver state (two history blobs per parameter) is about twice the weights file: under this limit
    # the .caffemodel fits and the .solverstate does not.
    write_run(tmp_path, net=DUMMY_NET % {"width": 64}, type="Adam", max_iter=4, snapshot=2)
    code, stderr = run_to_end(tmp_path)
    assert code == 0, stderr
    model = (tmp_path / "run_iter_4.caffemodel").stat().st_size
    state = (tmp_path / "run_iter_4.solverstate").stat().st_size
    assert state > 1.5 * model
    before = digests(tmp_path)
    write_run(tmp_path, net=DUMMY_NET % {"width": 64}, type="Adam", max_iter=8, snapshot=2)
    code, stderr = run_to_end(tmp_path, "--snapshot", "run_iter_4.solverstate",
                              file_size_limit=(model + state) // 2)
    assert code == 1
    line = error_line(stderr)
    assert line.startswith("msfnet-caffe: error: run_iter_6.solverstate: cannot write the snapshot of iteration 6: "
                           "File too large; none of its files was written"), line
    assert digests(tmp_path) == before  # no file of iteration 6, the earlier ones untouched
    assert temporaries(tmp_path) == []
    code, stderr = run_to_end(tmp_path, "--snapshot", "run_iter_4.solverstate")  # the last snapshot resumes
    assert code == 0, stderr


# --- 3 and 4. a resume from files that are not the snapshot's --------------------------------------------------

def change_weights(folder: Path) -> None:
    path = folder / "run_iter_4.caffemodel"
    data = bytearray(path.read_bytes())
    data[-40:-24] = b"\x7f" * 16  # inside conv2's bias blob's values
    path.write_bytes(bytes(data))


def nan_history(folder: Path) -> None:
    path = folder / "run_iter_4.solverstate"
    data = bytearray(path.read_bytes())
    history = [field for field in top_level_fields(bytes(data)) if field.number == 3]
    data[history[0].end - 8:history[0].end - 4] = np.float32(np.nan).tobytes()  # a value of the first blob
    path.write_bytes(bytes(data))


def cut_weights_at_a_layer(folder: Path) -> None:
    path = folder / "run_iter_4.caffemodel"
    data = path.read_bytes()
    layers = [field for field in top_level_fields(data) if field.number == 100]
    path.write_bytes(data[:layers[1].end])  # the data layer and conv1: conv2 is gone


@pytest.mark.parametrize("damage, file", [(change_weights, "run_iter_4.caffemodel"),
                                          (nan_history, "run_iter_4.solverstate"),
                                          (cut_weights_at_a_layer, "run_iter_4.caffemodel")])
def test_a_snapshot_file_changed_since_it_was_written_is_refused(trained, damage, file):
    folder, before = trained
    damage(folder)
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    line = error_line(stderr)
    assert line.startswith(f"msfnet-caffe: error: {file}: changed since the snapshot of iteration 4 was written "), \
        line
    assert "recorded in run_iter_4.resume.json" in line
    assert {name: digest for name, digest in digests(folder).items() if name != file} == \
        {name: digest for name, digest in before.items() if name != file}  # nothing else written


@pytest.mark.parametrize("weights", [b"", "cut"])
def test_a_resume_needs_every_layer_with_parameters_in_its_weights(trained, weights):
    # Without a side file (as from real Caffe) the files are not checked, but the weights must be the net's.
    folder, _ = trained
    (folder / "run_iter_4.resume.json").unlink()
    if weights == "cut":
        cut_weights_at_a_layer(folder)
    else:
        (folder / "run_iter_4.caffemodel").write_bytes(weights)
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    missing = "2 of the net's layers with parameters ('conv1', 'conv2'" if weights == b"" else \
        "1 of the net's layers with parameters ('conv2'"
    line = error_line(stderr)
    assert line.startswith(f"msfnet-caffe: error: run_iter_4.caffemodel: has no weights for {missing}"), line
    assert "run_iter_4.solverstate is a snapshot of this net" in line


def test_a_resume_into_a_net_whose_layers_were_renamed_is_refused(trained):
    folder, _ = trained
    net = (folder / "net.prototxt").read_text().replace('"conv2"', '"conv2_new"')
    (folder / "net.prototxt").write_text(net)
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    assert "has no weights for 1 of the net's layers with parameters ('conv2_new'" in error_line(stderr)


def test_a_snapshot_without_side_file_resumes_as_in_caffe(trained):
    folder, _ = trained
    (folder / "run_iter_4.resume.json").unlink()
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 0, stderr
    assert "random numbers and data layers start afresh (as in Caffe)" in stderr


# --- 5. two runs with one snapshot prefix ----------------------------------------------------------------------

def test_a_second_run_with_the_same_prefix_stops_at_its_start_naming_the_first(tmp_path):
    write_run(tmp_path, max_iter=1000000, snapshot=5)
    with Command(TRAIN, cwd=tmp_path) as first:
        first.wait_for(r"\] Iteration 3, lr = ")
        code, stderr = run_to_end(tmp_path)
        assert code == 1
        line = error_line(stderr)
        assert line.startswith(f"msfnet-caffe: error: run.lock: another training run writes snapshot prefix 'run' "
                               f"(pid {first.process.pid} on "), line
        assert "Starting Optimization" not in stderr
        assert first.process.poll() is None  # the first run goes on
        first.wait_for(r"\] Iteration 12, lr = ")
        first.process.kill()  # kill -9: the kernel releases its lock
        first.process.wait(timeout=30)
    (tmp_path / "solver.prototxt").write_text((tmp_path / "solver.prototxt").read_text().replace(
        "max_iter: 1000000", "max_iter: 2"))
    code, stderr = run_to_end(tmp_path)
    assert code == 0, stderr


# --- 6. a diverging run ----------------------------------------------------------------------------------------

def test_a_diverging_run_stops_naming_the_iteration_and_layer_and_snapshots_no_inf_or_nan(tmp_path):
    write_run(tmp_path, base_lr=1000000, max_iter=30, snapshot=1)
    code, stderr = run_to_end(tmp_path)
    assert code == 1
    line = error_line(stderr)
    assert "the first layer with non-finite values is 'conv" in line, line
    assert "the run is stopped without a snapshot of this state" in line
    stopped = int(line.split("iteration ")[1].split(":")[0])
    assert 1 <= stopped < 30
    models = sorted(tmp_path.glob("run_iter_*.caffemodel"))
    assert len(models) == stopped  # the snapshots of iterations 1 .. stopped (its state is the last finite one)
    for path in models:
        assert all(np.isfinite(blob).all() for layer in read_caffemodel(path).layers for blob in layer.blobs), path


def test_nonfinite_effect_none_trains_on_as_caffe_does(tmp_path):
    write_run(tmp_path, base_lr=1000000, max_iter=12, snapshot=12)
    code, stderr = run_to_end(tmp_path, "--nonfinite_effect", "none")
    assert code == 0, stderr
    assert "Optimization Done." in stderr
    weights = [blob for layer in read_caffemodel(tmp_path / "run_iter_12.caffemodel").layers for blob in layer.blobs]
    assert not all(np.isfinite(blob).all() for blob in weights)


# --- 7. the smaller cases --------------------------------------------------------------------------------------

def test_a_side_file_that_is_not_utf8_is_one_line(trained):
    folder, _ = trained
    (folder / "run_iter_4.resume.json").write_bytes(b'{"format": "\xff\xfe"}')
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    assert error_line(stderr).startswith("msfnet-caffe: error: run_iter_4.resume.json: not a resume state file ")


def test_an_empty_or_cut_solver_state_says_so(trained):
    folder, _ = trained
    (folder / "run_iter_4.resume.json").unlink()
    path = folder / "run_iter_4.solverstate"
    data = path.read_bytes()
    path.write_bytes(b"")
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    assert error_line(stderr) == ("msfnet-caffe: error: run_iter_4.solverstate: the file is empty (0 bytes): not a "
                                  "solver state, or one whose writing was cut off")
    history = [field for field in top_level_fields(data) if field.number == 3]
    path.write_bytes(data[:history[1].end])  # two of SGD's four history blobs, at a field boundary
    code, stderr = run_to_end(folder, "--snapshot", "run_iter_4.solverstate")
    assert code == 1
    assert error_line(stderr).startswith("msfnet-caffe: error: run_iter_4.solverstate: the file is truncated: it "
                                         "ends after 2 of the 4 history blobs")


def test_a_solver_state_without_current_step_resumes_the_multistep_schedule_where_it_was(tmp_path):
    step = 'stepvalue: 3\nstepvalue: 5\ngamma: 0.5\n'
    write_run(tmp_path, policy="multistep", max_iter=8, snapshot=4, extra=step)
    code, straight = run_to_end(tmp_path)
    assert code == 0, straight
    state = read_solverstate(tmp_path / "run_iter_4.solverstate")
    assert state.current_step == 1
    (tmp_path / "run_iter_4.resume.json").unlink()
    data = encode_solverstate(state)
    ending = [field for field in top_level_fields(data)][-1]
    assert ending.number == 4  # current_step, written last
    (tmp_path / "run_iter_4.solverstate").write_bytes(data[:ending.offset])
    code, resumed = run_to_end(tmp_path, "--snapshot", "run_iter_4.solverstate")
    assert code == 0, resumed
    assert ("run_iter_4.solverstate has no current_step (written by a Caffe before 2015, or cut just before its "
            "last field): the learning-rate step is taken from the schedule at iteration 4: 1") in resumed

    def rates(log: str) -> list[str]:
        return [line.split("] ", 1)[1] for line in log.splitlines() if ", lr = " in line]

    assert rates(resumed) == rates(straight)[4:]
    assert "Iteration 4, lr = 0.0005" in rates(resumed)


def test_stale_temporary_files_of_the_prefix_are_removed_at_start(tmp_path):
    write_run(tmp_path, max_iter=2, snapshot=0)
    ours = [tmp_path / ".run_iter_6.caffemodel.k3j2h1.tmp", tmp_path / ".run_iter_6.solverstate.a8b7c6.tmp"]
    theirs = tmp_path / ".other_iter_6.caffemodel.x1y2z3.tmp"
    for path in [*ours, theirs]:
        path.write_bytes(b"\0" * 4096)
    code, stderr = run_to_end(tmp_path)
    assert code == 0, stderr
    assert temporaries(tmp_path) == [theirs.name]
    for path in ours:
        assert f"Removed {path.name} (4096 bytes), left by a snapshot whose writing was cut off" in stderr



def test_the_parameter_check_tells_an_overflowing_sum_from_a_non_finite_value(tmp_path, monkeypatch):
    # The check sums the parameters; finite values whose sum overflows must not stop the run.
    import torch

    from msfnet_caffe.solver import DivergenceError, Solver

    write_run(tmp_path)
    monkeypatch.chdir(tmp_path)
    solver = Solver("solver.prototxt")
    weights = solver.net.layers[solver.net.layer_names.index("conv2")].blobs[0]
    with torch.no_grad():
        weights.fill_(3e38)  # finite, but its sum is inf
        solver._check_finite_parameters()
        weights.view(-1)[5] = float("nan")
        with pytest.raises(DivergenceError) as info:
            solver._check_finite_parameters()
    assert ("the first layer with non-finite values is 'conv2' (Convolution): parameter 0 has 1 of 288 values "
            "non-finite (nan)") in str(info.value)
