"""Data-parallel training on torch.distributed, with 2 gloo processes on the CPU.

- 2 ranks with half of BVLC Caffe's batch each reproduce Caffe's golden SGD run (iter_size 2, momentum, weight
  decay) and one process of ours on the whole batch; the ranks' parameters stay identical;
- rank 0 alone writes snapshots (each rank runs in its own folder, as on nodes without a shared file system);
  resuming under 2 ranks continues to the same parameters as the uninterrupted run, bit for bit (DummyData and
  Dropout draw different numbers per rank, so every rank's random state must come back);
- rank 0's action requests (SIGINT / SIGHUP) decide for both ranks; a failure on rank 0 raises on both;
- ``torchrun --nproc_per_node 2 -m msfnet_caffe train`` on a StereoData-fed net over a tiny synthetic set gives
  the parameters of one process with twice the batch.

The ranks are subprocesses (this file run as a script) with OMP_NUM_THREADS=1, a free port, a 60 s process-group
timeout and a wall-clock limit, so that a failing child cannot hang the test.
"""
from __future__ import annotations

import base64
import datetime
import json
import logging
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_solver_resume import NET as NOISY_NET  # the same DummyData / Dropout net

from msfnet_caffe.files.caffemodel import read_caffemodel
from msfnet_caffe.runtime.device import DeviceError
from msfnet_caffe.net_io import copy_from
from msfnet_caffe.solver import (
    DataParallelGroup,
    DistributedError,
    LaunchEnvironment,
    Solver,
    SolverAction,
    select_device,
)

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent
GOLDEN = REPO / "tests" / "data" / "caffe-reference" / "cases" / "solver_sgd_momentum_itersize2"
WORLD_SIZE = 2
TIMEOUT_S = 120  # per launch; the runs take a few seconds
EPS = float(np.finfo(np.float32).eps)


NOISY_SOLVER = """net: "{net}"
type: "Adam"
base_lr: 0.05
lr_policy: "multistep"
stepvalue: 3
gamma: 0.5
weight_decay: 0.001
clip_gradients: 0.5
max_iter: 8
snapshot: 4
snapshot_prefix: "{prefix}"
test_iter: 2
test_interval: 3
display: 2
random_seed: 11
"""


# --- the ranks (this file run as a script) ---------------------------------------------------------------------


def golden_half_batch_net(folder: Path) -> Path:
    """Caffe's golden SGD case with Input batch 1 instead of 2 (each rank feeds its half)."""
    net = re.sub(r"(input_param \{\s*shape \{\s*dim: )2", r"\g<1>1", (GOLDEN / "net.prototxt").read_text())
    (folder / "net.prototxt").write_text(net)
    solver = (GOLDEN / "solver.prototxt").read_text()
    (folder / "solver.prototxt").write_text(solver.replace('net: "net.prototxt"', f'net: "{folder / "net.prototxt"}"'))
    return folder / "solver.prototxt"


def parameters(solver: Solver) -> dict[str, np.ndarray]:
    return {f"{i.layer}/{i.index}": i.parameter.detach().numpy().copy() for i in solver.learnable}


def run_golden(parallel: DataParallelGroup, folder: Path) -> dict:
    """Caffe's 6 iterations, rank r fed sample r of each of Caffe's inputs."""
    folder.mkdir(exist_ok=True)
    solver_file = golden_half_batch_net(folder) if parallel.is_main else folder / "solver.prototxt"
    parallel.broadcast_object(None)  # rank 0 has written the files
    arrays = np.load(GOLDEN / "arrays.npz")
    r = parallel.rank

    def feed(k: int, j: int) -> dict[str, torch.Tensor]:  # iteration k, pass j: rank r's sample of Caffe's batch
        return {b: torch.from_numpy(arrays[f"iter_input/{k}/{j}/{b}"][r:r + 1]) for b in ("data", "target")}

    solver = Solver(solver_file, train_feed=feed, parallel=parallel)
    solver.load_weights([str(GOLDEN / "init.caffemodel")])
    steps = []
    solver.callbacks.append(lambda s: steps.append((float(s.smoothed_loss), parameters(s))))
    solver.step(6)
    return {"steps": steps}


def run_noisy(parallel: DataParallelGroup, folder: Path) -> dict:
    """Uninterrupted 8 iterations, then the same resumed from the snapshot at 4, then action requests; rank r
    in folder/rank<r>, so that what each rank writes is seen."""
    own = folder / f"rank{parallel.rank}"  # folder/rank<r>: each rank's working directory
    own.mkdir(parents=True, exist_ok=True)
    os.chdir(own)
    (folder / f"net{parallel.rank}.prototxt").write_text(NOISY_NET)
    for prefix in ("snap", "resumed", "act"):
        Path(f"{prefix}.prototxt").write_text(NOISY_SOLVER.format(net=folder / f"net{parallel.rank}.prototxt",
                                                                  prefix=prefix))
    result = {}
    straight = Solver("snap.prototxt", parallel=parallel)
    iterations = []
    straight.callbacks.append(lambda s: iterations.append(parameters(s)))
    first_data = []
    straight.net.layer("data").register_forward_hook(lambda m, i, o: first_data.append(o[0].sum().item()))
    straight.solve()
    result.update(straight=iterations, straight_scores=straight.test_scores, first_data=first_data[0])

    resumed = Solver("resumed.prototxt", parallel=parallel)
    resumed.solve("snap_iter_4.solverstate")  # only rank 0's folder holds it
    result.update(resumed=parameters(resumed), resumed_iter=resumed.iter, resumed_scores=resumed.test_scores)

    acting = Solver("act.prototxt", parallel=parallel)
    polls = []

    def rank0_requests():  # data-parallel: polled before the update of iteration `iter`, and during tests
        polls.append(acting.iter)
        if acting.iter == 1:
            return SolverAction.SNAPSHOT                       # -> act_iter_2
        if acting.iter == 3 and polls.count(3) == 1:
            return SolverAction.SNAPSHOT                       # the test's first batch -> act_iter_3, after it
        return SolverAction.STOP if acting.iter == 4 else SolverAction.NONE   # -> stop (and snapshot) at 5

    acting.action_request = rank0_requests if parallel.is_main else (lambda: SolverAction.STOP)  # ignored
    acting.solve()
    result.update(acted_iter=acting.iter, acted_exit=acting.requested_early_exit)
    return result


def run_failure(parallel: DataParallelGroup, folder: Path) -> dict:
    """A weights file that only rank 0 reads is missing: both ranks raise, neither waits."""
    solver_file = folder.parent / "golden" / "solver.prototxt"
    solver = Solver(solver_file, train_feed=lambda k, j: {}, parallel=parallel)
    try:
        solver.load_weights([str(folder.parent / "missing.caffemodel")])
    except (OSError, ValueError) as error:
        return {"error": f"{type(error).__name__}: {error}"}
    return {"error": None}


SCENARIOS = {"golden": run_golden, "noisy": run_noisy, "failure": run_failure}


def rank_main(folder: Path) -> None:
    torch.set_num_threads(1)
    parallel = DataParallelGroup.from_torchrun("cpu", timeout=datetime.timedelta(seconds=60))
    try:
        results = {name: scenario(parallel, folder / name) for name, scenario in SCENARIOS.items()}
        torch.save(results, folder / f"rank{parallel.rank}.pt")
    finally:
        parallel.close()


# --- launching -------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def child_environment(**extra: str) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]), **extra)
    return env


def wait_all(processes: list[subprocess.Popen], logs: list[Path]) -> None:
    """Waits for every process within TIMEOUT_S in all; kills the rest on a timeout; fails with their logs."""
    deadline = datetime.datetime.now() + datetime.timedelta(seconds=TIMEOUT_S)
    try:
        for process in processes:
            process.wait(timeout=max(1.0, (deadline - datetime.datetime.now()).total_seconds()))
    except subprocess.TimeoutExpired:
        pass
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()
    failed = [(p.returncode, log) for p, log in zip(processes, logs) if p.returncode != 0]
    assert not failed, "\n".join(f"exit {code}:\n{log.read_text()[-3000:]}" for code, log in failed)


@pytest.fixture(scope="module")
def rank_results(tmp_path_factory) -> tuple[Path, list[dict]]:
    folder = tmp_path_factory.mktemp("ranks")
    env = child_environment(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(free_port()), WORLD_SIZE=str(WORLD_SIZE),
                            LOCAL_WORLD_SIZE=str(WORLD_SIZE))
    processes, logs = [], []
    for rank in range(WORLD_SIZE):
        logs.append(folder / f"rank{rank}.log")
        with open(logs[-1], "w") as log:
            processes.append(subprocess.Popen([sys.executable, __file__, str(folder)], stdout=log,
                                              stderr=subprocess.STDOUT, cwd=folder,
                                              env={**env, "RANK": str(rank), "LOCAL_RANK": str(rank)}))
    wait_all(processes, logs)
    return folder, [torch.load(folder / f"rank{rank}.pt", weights_only=False) for rank in range(WORLD_SIZE)]


# --- the tests -------------------------------------------------------------------------------------------------


def blob_scales(arrays) -> dict[str, float]:
    scales: dict[str, float] = {}
    for key in arrays:
        match = re.fullmatch(r"iter_param/\d+/(.+)", key)
        if match:
            scales[match[1]] = max(scales.get(match[1], 0.0), float(np.abs(arrays[key]).max()))
    return scales


def single_process_golden(monkeypatch) -> list[dict[str, np.ndarray]]:
    monkeypatch.chdir(GOLDEN)
    arrays = np.load("arrays.npz")
    solver = Solver("solver.prototxt", train_feed=lambda k, j: {
        b: torch.from_numpy(arrays[f"iter_input/{k}/{j}/{b}"]) for b in ("data", "target")})
    copy_from(solver.net, "init.caffemodel")
    steps = []
    solver.callbacks.append(lambda s: steps.append(parameters(s)))
    solver.step(6)
    return steps


def test_two_ranks_with_half_the_batch_each_reproduce_caffe_and_one_process(rank_results, monkeypatch):
    """Tolerances: against Caffe those of tests/test_solver_golden.py (32 float32 ulps of each blob's scale); against
    one process of ours 4 ulps: the ranks' gradients are the same sums split in two halves and averaged (exact
    for 2 ranks), so only the order of the float32 additions differs."""
    _, results = rank_results
    arrays = np.load(GOLDEN / "arrays.npz")
    scales = blob_scales(arrays)
    rank0, rank1 = (results[r]["golden"]["steps"] for r in range(WORLD_SIZE))
    single = single_process_golden(monkeypatch)
    assert len(rank0) == len(rank1) == len(single) == 6
    worst_caffe = worst_single = 0.0
    for k, ((loss0, params0), (loss1, params1)) in enumerate(zip(rank0, rank1)):
        assert loss0 == loss1  # the averaged loss
        assert abs(loss0 - float(arrays[f"loss/{k}"])) <= 8 * EPS * abs(float(arrays[f"loss/{k}"])), k
        for name, value in params0.items():
            np.testing.assert_array_equal(value, params1[name])  # identical on both ranks
            scale = EPS * scales[name]
            worst_caffe = max(worst_caffe, np.abs(value - arrays[f"iter_param/{k}/{name}"]).max() / scale)
            worst_single = max(worst_single, np.abs(value - single[k][name]).max() / scale)
    assert worst_caffe <= 32 and worst_single <= 4, (worst_caffe, worst_single)


def test_rank_0_alone_writes_snapshots_with_every_rank_s_state(rank_results):
    folder, results = rank_results
    assert sorted(os.listdir(folder / "noisy" / "rank1")) == ["act.prototxt", "resumed.prototxt", "snap.prototxt"]
    written = sorted(name for name in os.listdir(folder / "noisy" / "rank0") if not name.endswith(".prototxt"))
    assert written == sorted(f"{prefix}_iter_{i}.{ext}" for prefix, iters in (
        ("snap", (4, 8)), ("resumed", (8,)), ("act", (2, 3, 4, 5))) for i in iters
        for ext in ("caffemodel", "solverstate", "resume.json"))
    side = json.loads((folder / "noisy" / "rank0" / "snap_iter_4.resume.json").read_text())
    assert side["world_size"] == 2 and len(side["other_ranks"]) == 1
    other = side["other_ranks"][0]
    assert set(other) == {"rng", "nets"} and set(other["nets"]) == {"train", "test#0"}
    # rank r seeds with random_seed + r (Caffe's rule): DummyData and Dropout draw differently on each rank.
    assert other["nets"]["train"]["generators"]["data"] != side["nets"]["train"]["generators"]["data"]
    assert results[0]["noisy"]["first_data"] != results[1]["noisy"]["first_data"]


def test_resume_under_two_ranks_continues_bit_for_bit(rank_results):
    folder, results = rank_results
    for rank in range(WORLD_SIZE):
        noisy = results[rank]["noisy"]
        assert noisy["resumed_iter"] == 8
        for name, value in noisy["straight"][-1].items():
            np.testing.assert_array_equal(noisy["resumed"][name], value)
    # rank 0 alone tests (Caffe's root solver); its test net's random state came back too
    assert results[0]["noisy"]["resumed_scores"] == results[0]["noisy"]["straight_scores"] != [[]]
    assert results[1]["noisy"]["resumed_scores"] == results[1]["noisy"]["straight_scores"] == [[]]
    for k, (a, b) in enumerate(zip(results[0]["noisy"]["straight"], results[1]["noisy"]["straight"], strict=True)):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"iteration {k} {name}")
    assert (folder / "noisy" / "rank0" / "resumed_iter_8.caffemodel").read_bytes() == \
        (folder / "noisy" / "rank0" / "snap_iter_8.caffemodel").read_bytes()


def test_a_two_rank_snapshot_resumes_in_one_process_with_a_warning(rank_results, monkeypatch, caplog):
    folder, _ = rank_results
    monkeypatch.chdir(folder / "noisy" / "rank0")
    solver = Solver("act.prototxt")  # rank 0's solver file (its net), restoring the 2-rank snapshot
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe"):
        solver.restore("snap_iter_4.solverstate")
    assert solver.iter == 4 and any("snap_iter_4.resume.json was written by 2 ranks and is resumed by 1" in message
                                    for message in caplog.messages)
    side = json.loads(Path("snap_iter_4.resume.json").read_text())
    generator = solver.net.layer("data").generator.get_state()
    assert base64.b64encode(generator.numpy().tobytes()).decode() == side["nets"]["train"]["generators"]["data"]
    saved = read_caffemodel("snap_iter_4.caffemodel")
    np.testing.assert_array_equal(solver.net.params["conv1"][0].detach().numpy(), saved.layer("conv1").blobs[0])


def test_rank_0_s_requests_decide_and_its_failures_raise_everywhere(rank_results):
    _, results = rank_results
    assert [(r["noisy"]["acted_iter"], r["noisy"]["acted_exit"]) for r in results] == [(5, True), (5, True)]
    assert re.fullmatch(r"(FileNotFoundError|OSError|CaffeWeightsError|ValueError): .*missing\.caffemodel.*",
                        results[0]["failure"]["error"]), results[0]["failure"]["error"]
    assert results[1]["failure"]["error"].startswith("DistributedError: rank 1: rank 0 failed: ")


# --- the command line under torchrun ---------------------------------------------------------------------------

STEREO_NET = """name: "tiny_stereo"
layer {{ name: "data" type: "StereoData" top: "left" top: "right" top: "disp"
  stereo_data_param {{ dataset: SYNTHETIC root: "{root}" batch_size: {batch} crop_height: 32 crop_width: 64
                      shuffle: true seed: 5 num_workers: 0 }} }}
layer {{ name: "scale_l" type: "Power" bottom: "left" top: "left_s" power_param {{ scale: 0.00392157 }} }}
layer {{ name: "scale_r" type: "Power" bottom: "right" top: "right_s" power_param {{ scale: 0.00392157 }} }}
layer {{ name: "pair" type: "Concat" bottom: "left_s" bottom: "right_s" top: "pair" }}
layer {{ name: "conv1" type: "Convolution" bottom: "pair" top: "conv1"
  convolution_param {{ num_output: 4 kernel_size: 3 pad: 1 weight_filler {{ type: "msra" }} }} }}
layer {{ name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }}
layer {{ name: "conv2" type: "Convolution" bottom: "conv1" top: "pred"
  convolution_param {{ num_output: 1 kernel_size: 3 pad: 1 weight_filler {{ type: "msra" }}
                      bias_filler {{ type: "constant" value: 4 }} }} }}
layer {{ name: "loss" type: "L1Loss" bottom: "pred" bottom: "disp" top: "loss"
  l1_loss_param {{ normalize_by_num_entries: true }} }}
"""

STEREO_SOLVER = """net: "{net}"
type: "Adam"
base_lr: 0.01
momentum: 0.9
momentum2: 0.999
lr_policy: "fixed"
max_iter: 6
display: 2
snapshot_prefix: "{prefix}"
random_seed: 3
solver_mode: CPU
"""


def loss_lines(text: str) -> dict[int, float]:
    return {int(m[1]): float(m[2]) for m in re.finditer(r"\] Iteration (\d+) \(\S+ iter/s, \S+s/\d+ iters\), "
                                                         r"loss = (\S+)", text)}


def output_lines(text: str) -> list[float]:
    return [float(m[1]) for m in re.finditer(r"\] {5}Train net output #0: loss = (\S+) \(", text)]


def test_torchrun_command_line_equals_one_process_with_twice_the_batch(tmp_path, monkeypatch, capsys):
    from msfnet_caffe.cli.command_line import main
    from msfnet_caffe.data.synthetic import generate

    generate(tmp_path / "synthetic", train=4, test=1, height=64, width=128, seed=2, workers=1)
    for name, batch in (("two_ranks", 1), ("one_rank", 2)):
        (tmp_path / f"{name}_net.prototxt").write_text(STEREO_NET.format(root=tmp_path / "synthetic", batch=batch))
        (tmp_path / f"{name}.prototxt").write_text(STEREO_SOLVER.format(net=tmp_path / f"{name}_net.prototxt",
                                                                        prefix=name))
    log = tmp_path / "torchrun.log"
    with open(log, "w") as out:
        process = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
                                    str(WORLD_SIZE), "-m", "msfnet_caffe", "train", "--solver", "two_ranks.prototxt",
                                    "--collective_timeout", "1"],
                                   stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path, env=child_environment())
        wait_all([process], [log])
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--solver", "one_rank.prototxt"]) == 0
    one_log = capsys.readouterr().err
    two_log = log.read_text()
    assert "Data-parallel training on 2 ranks (gloo)" in two_log and "[rank 1]" not in two_log  # rank 1 is quiet
    two, one = loss_lines(two_log), loss_lines(one_log)
    assert sorted(two) == sorted(one) == [0, 2, 4]
    for k in one:  # the displayed loss is the ranks' mean: the global batch's
        assert two[k] == pytest.approx(one[k], rel=1e-5), (k, two[k], one[k])
    assert output_lines(two_log) == pytest.approx(output_lines(one_log), rel=1e-5) and len(output_lines(one_log)) == 3
    assert sorted(name for name in os.listdir(tmp_path) if name.startswith("two_ranks_iter")) == [
        "two_ranks_iter_6.caffemodel", "two_ranks_iter_6.resume.json", "two_ranks_iter_6.solverstate"]
    two_model, one_model = read_caffemodel(tmp_path / "two_ranks_iter_6.caffemodel"), read_caffemodel(
        tmp_path / "one_rank_iter_6.caffemodel")
    # Within 64 float32 ulps of each blob's scale (measured: at most 19): the same gradient sums in another order,
    # through 6 Adam steps, whose division by sqrt(v) magnifies the rounding of small gradients.
    for name in ("conv1", "conv2"):
        for got, want in zip(two_model.layer(name).blobs, one_model.layer(name).blobs, strict=True):
            error = float(np.abs(got - want).max()) / (EPS * float(np.abs(want).max()))
            assert error <= 64, (name, error)
    side = json.loads((tmp_path / "two_ranks_iter_6.resume.json").read_text())
    data_state = side["nets"]["train"]["data"]["data"]
    assert (data_state["epoch"], data_state["position"]) == divmod(6 * 2, 4)  # the items of both ranks


# --- set-up rules (in this process) ----------------------------------------------------------------------------


def test_launch_environment():
    assert LaunchEnvironment.from_environ({}) is None
    full = {"RANK": "1", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "h",
            "MASTER_PORT": "29500"}
    assert LaunchEnvironment.from_environ(full) == LaunchEnvironment(1, 4, 1, 2)
    for change, message in [({"MASTER_PORT": None}, "WORLD_SIZE=4 is set, but MASTER_PORT is not"),
                            ({"RANK": "x"}, "environment variable RANK='x': expected an integer"),
                            ({"RANK": "4"}, r"RANK=4 is not in \[0, WORLD_SIZE=4\)"),
                            ({"LOCAL_RANK": "2"}, r"LOCAL_RANK=2 is not in \[0, LOCAL_WORLD_SIZE=2\)")]:
        environ = {k: v for k, v in {**full, **change}.items() if v is not None}
        with pytest.raises(DistributedError, match=message):
            LaunchEnvironment.from_environ(environ)
    with pytest.raises(DistributedError, match="process group is not initialised"):
        DataParallelGroup("cpu")


def test_devices_under_torchrun(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    launch = LaunchEnvironment(rank=3, world_size=4, local_rank=1, local_world_size=2)
    assert select_device("all", launch=launch) == torch.device("cuda", 1)
    assert select_device("2,3", launch=launch) == torch.device("cuda", 3)
    assert select_device("cpu", launch=launch) == torch.device("cpu")
    with pytest.raises(DeviceError, match="each of the 2 processes of this node takes one id of the list, which "
                                          "has 1"):
        select_device("0", launch=launch)
    with pytest.raises(DeviceError, match=r"training on 4 GPUs in one process is not implemented: .*\(torchrun "
                                          r"--nproc_per_node 4 -m msfnet_caffe train"):
        select_device("all")


if __name__ == "__main__":
    rank_main(Path(sys.argv[1]))
