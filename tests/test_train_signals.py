"""Training that is terminated or killed, as real processes: SIGTERM snapshots and stops (in one process and under
torchrun, every rank at the same iteration), and the data workers of a training process end with it however it
ends, SIGKILL included."""
from __future__ import annotations

import os
import signal
import sys
import time

import pytest
from subprocess_helpers import Command, descendants, still_running, wait_until_gone
from training_helpers import STEREO_NET, make_synthetic_set

SOLVER = """net: "net.prototxt"
type: "Adam"
base_lr: 0.001
lr_policy: "fixed"
max_iter: 1000000
display: 1
snapshot_prefix: "run"
random_seed: 3
solver_mode: CPU
"""


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    make_synthetic_set(root)
    return root


def training_folder(tmp_path, synthetic_root, workers: int):
    (tmp_path / "net.prototxt").write_text(STEREO_NET.format(root=synthetic_root, workers=workers))
    (tmp_path / "solver.prototxt").write_text(SOLVER)
    return tmp_path


def snapshots(folder) -> list[str]:
    return sorted(path.name for path in folder.glob("run_iter_*"))


def test_sigterm_snapshots_and_stops_and_the_workers_go(tmp_path, synthetic_root):
    folder = training_folder(tmp_path, synthetic_root, workers=2)
    with Command(["msfnet_caffe", "train", "--solver", "solver.prototxt"], cwd=folder) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        workers = descendants(run.process.pid)
        assert len(workers) >= 3, workers  # the fork server and two loaders (and the resource tracker)
        run.process.send_signal(signal.SIGTERM)
        stop = int(run.wait_for(r"Snapshotting solver state to binary proto file run_iter_(\d+)\.solverstate")[1])
        run.wait_for(r"\] Optimization stopped early\.")
        assert run.process.wait(timeout=60) == 0
    assert stop >= 3
    assert snapshots(folder) == [f"run_iter_{stop}.caffemodel", f"run_iter_{stop}.resume.json",
                                 f"run_iter_{stop}.solverstate"]
    assert not wait_until_gone(workers, timeout=10)


def test_sigterm_to_the_whole_process_group_leaves_the_data_workers_working(tmp_path, synthetic_root):
    # torchrun signals each rank's process group, the workers' fork server included: a server killed by it
    # orphans the workers, whose DataLoader watchdog ends them within 5 s, and the run then fails for want of
    # data. With snapshot-and-go-on the run needs batches after the signal, which shows that.
    folder = training_folder(tmp_path, synthetic_root, workers=2)
    with Command(["msfnet_caffe", "train", "--solver", "solver.prototxt", "--sigterm_effect", "snapshot"],
                 cwd=folder, new_session=True) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        workers = descendants(run.process.pid)
        os.killpg(run.process.pid, signal.SIGTERM)
        run.wait_for(r"Snapshotting solver state to binary proto file run_iter_\d+\.solverstate")
        time.sleep(8)
        assert run.process.poll() is None, run.rest()
        assert still_running(workers) == workers
        run.wait_for(r"\] Iteration \d+, lr = ")  # still training


def test_sigterm_effect_none_leaves_the_run_going(tmp_path, synthetic_root):
    folder = training_folder(tmp_path, synthetic_root, workers=0)
    with Command(["msfnet_caffe", "train", "--solver", "solver.prototxt", "--sigterm_effect", "none"],
                 cwd=folder) as run:
        run.wait_for(r"\] Iteration 2, lr = ")
        run.process.send_signal(signal.SIGTERM)
        run.wait_for(r"\] Iteration 6, lr = ")
        assert run.process.poll() is None
    assert snapshots(folder) == []


def test_workers_end_when_the_training_process_is_killed(tmp_path, synthetic_root):
    folder = training_folder(tmp_path, synthetic_root, workers=2)
    with Command(["msfnet_caffe", "train", "--solver", "solver.prototxt"], cwd=folder) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        workers = descendants(run.process.pid)
        assert len(workers) >= 3, workers
        run.process.kill()
        run.process.wait(timeout=30)
    left = wait_until_gone(workers, timeout=10)
    assert not left, f"still running 10 s after SIGKILL of their owner: {sorted(left)}"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="torchrun's signal forwarding is POSIX")
def test_sigterm_on_torchrun_stops_every_rank_with_one_snapshot(tmp_path, synthetic_root):
    folder = training_folder(tmp_path, synthetic_root, workers=1)
    args = ["torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "msfnet_caffe", "train",
            "--solver", "solver.prototxt", "--collective_timeout", "1"]
    with Command(args, cwd=folder, env={"PYTHONUNBUFFERED": "1"}) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        tree = descendants(run.process.pid)
        run.process.send_signal(signal.SIGTERM)  # what a scheduler sends torchrun; it forwards it to the ranks
        stop = int(run.wait_for(r"Snapshotting solver state to binary proto file run_iter_(\d+)\.solverstate")[1])
        run.wait_for(r"\] Optimization stopped early\.")
        run.rest(timeout=60)
    assert snapshots(folder) == [f"run_iter_{stop}.caffemodel", f"run_iter_{stop}.resume.json",
                                 f"run_iter_{stop}.solverstate"]
    assert not wait_until_gone(tree, timeout=10), still_running(tree)
