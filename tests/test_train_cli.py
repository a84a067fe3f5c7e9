"""``msfnet-caffe train``: the example trained through the command line, resumed from its snapshot bit for bit;
Caffe's log lines, the progress line, SIGINT / SIGHUP (in a real subprocess), and the command's errors."""
from __future__ import annotations

import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest
import torch
from subprocess_helpers import Command

from msfnet_caffe.cli.command_line import main
from msfnet_caffe.proto import parse_file, to_text
from msfnet_caffe.solver import SolverAction
from msfnet_caffe.cli.train import ProgressLine, SignalHandler

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "dummy_regression_solver.prototxt"
GLOG = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d\.\d{6} +\d+ [\w.]+\.py:\d+\] ")


def example_solver(path: Path, **changes) -> Path:
    """The example solver with some fields changed (snapshot_prefix into the test's folder, fewer iterations)."""
    message = parse_file(EXAMPLE)
    for item in message:
        if item.name in changes:
            item.value = changes.pop(item.name)
    for name, value in changes.items():
        message.add(name, value)
    path.write_text(to_text(message))
    return path


def run(capsys, *argv) -> tuple[int, list[str]]:
    code = main(list(argv))
    return code, capsys.readouterr().err.splitlines()


def losses(lines: list[str]) -> dict[int, float]:
    found = {}
    for line in lines:
        match = re.search(r"\] Iteration (\d+) \(\S+ iter/s, \S+s/\d+ iters\), loss = (\S+)$", line)
        if match:
            found[int(match[1])] = float(match[2])
    return found


def test_train_the_example_then_resume_it_bit_for_bit(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)  # the example names its net relative to the repository root, as Caffe would
    settings = dict(max_iter=60, snapshot=30, display=10, test_interval=30, stepvalue=40)
    first = example_solver(tmp_path / "first.prototxt", snapshot_prefix=str(tmp_path / "first"), **settings)
    code, lines = run(capsys, "train", "--solver", str(first), "--progress")
    assert code == 0, "\n".join(lines[-5:])
    log_lines = [line for line in lines if not line.startswith("[iter ")]
    # Every line is a glog line, but for the solver's parameters that "Initializing solver from parameters:" dumps.
    assert [line for line in log_lines if not GLOG.match(line)] == to_text(parse_file(first)).splitlines()
    text = "\n".join(log_lines)
    for message in ("Use CPU.", "Starting Optimization", "Solving dummy_regression", "Learning Rate Policy: multistep",
                    "Iteration 30, Testing net (#0)", "MultiStep Status: Iteration 40, step = 1",
                    f"Snapshotting to binary proto file {tmp_path / 'first'}_iter_30.caffemodel",
                    f"Snapshotting solver state to binary proto file {tmp_path / 'first'}_iter_60.solverstate",
                    "Iteration 60, loss = "):
        assert "] " + message in text, message
    assert text.count("] Optimization Done.") == 2  # solver.cpp's and caffe.cpp's, as in a Caffe log
    assert re.search(r"\] {5}Train net output #0: loss = \S+ \(\* 1 = \S+ loss\)", text)
    assert re.search(r"\] {5}Test net output #0: loss = \S+ \(\* 1 = \S+ loss\)", text)
    progress = [line for line in lines if line.startswith("[iter ")]
    assert progress and re.fullmatch(r"\[iter 60/60 100\.0%\] \S+ iter/s, ETA 0:00:00, loss \S+", progress[-1])
    trained = losses(lines)
    assert sorted(trained) == [0, 10, 20, 30, 40, 50] and trained[50] < 0.5 * trained[0]  # it learns

    second = example_solver(tmp_path / "second.prototxt", snapshot_prefix=str(tmp_path / "second"), **settings)
    code, lines = run(capsys, "train", "--solver", str(second),
                      "--snapshot", f"{tmp_path / 'first'}_iter_30.solverstate")
    assert code == 0, "\n".join(lines[-5:])
    assert any(line.endswith(f"] Resuming from {tmp_path / 'first'}_iter_30.solverstate") for line in lines)
    assert sorted(losses(lines)) == [30, 40, 50]
    assert (tmp_path / "first_iter_60.caffemodel").read_bytes() == (tmp_path / "second_iter_60.caffemodel").read_bytes()
    assert not (tmp_path / "second_iter_30.caffemodel").exists()

    code, lines = run(capsys, "train", "--solver", str(second), "--weights", str(tmp_path / "first_iter_60.caffemodel"),
                      "-q")
    assert code == 0 and not any("Iteration" in line for line in lines)  # -q: warnings and errors only


@pytest.fixture
def tiny_input_net(tmp_path):
    (tmp_path / "input_net.prototxt").write_text(
        'name: "fed"\nlayer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 1 dim: 2 '
        'dim: 2 } } }\nlayer { name: "loss" type: "EuclideanLoss" bottom: "data" bottom: "data" top: "loss" }\n')
    return tmp_path


@pytest.mark.parametrize("extra, solver_text, message", [
    (["--weights", "w.caffemodel", "--snapshot", "{dir}/s.solverstate"], None,
     "Give a snapshot to resume training or weights to finetune but not both."),
    (["--gpu", "0"], None, "--gpu 0 asks for CUDA, but CUDA is not available"),
    ([], 'net: "{dir}/input_net.prototxt"\nbase_lr: 0.1\nlr_policy: "fixed"\nsolver_mode: GPU\n',
     "s.prototxt:4:1: solver_mode: GPU (device_id 0) asks for CUDA"),
    ([], 'net: "{dir}/input_net.prototxt"\nbase_lr: 0.1\nlr_policy: "fixd"\n',
     's.prototxt:3:1: unknown lr_policy "fixd"'),
    ([], None, "net 'fed' (TRAIN) has blobs fed from outside (data: Input layers or net inputs)"),
])
def test_errors_are_one_line(tiny_input_net, monkeypatch, capsys, extra, solver_text, message):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    folder = tiny_input_net
    text = solver_text or 'net: "{dir}/input_net.prototxt"\nbase_lr: 0.1\nlr_policy: "fixed"\nmax_iter: 1\n'
    (folder / "s.prototxt").write_text(text.format(dir=folder) + f'snapshot_prefix: "{folder}/snap"\n')
    (folder / "s.solverstate").write_bytes(b"")
    code, lines = run(capsys, "train", "--solver", str(folder / "s.prototxt"), *[a.format(dir=folder) for a in extra])
    errors = [line for line in lines if line.startswith("msfnet-caffe: error: ")]
    assert code == 1 and len(errors) == 1 and message in errors[0], lines


def test_missing_solver_file(capsys, tmp_path):
    code, lines = run(capsys, "train", "--solver", str(tmp_path / "nope.prototxt"))
    assert code == 1 and lines[-1] == f"msfnet-caffe: error: {tmp_path / 'nope.prototxt'}: no such solver file"


def test_signal_handler_maps_signals_to_caffe_s_actions():
    # Saved first: started in the background, this process has SIGINT ignored, and the context restores that.
    before = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM)}
    for signum in before:
        signal.signal(signum, signal.default_int_handler)  # ignored ones would stay ignored (next test)
    try:
        with SignalHandler("stop", "snapshot", "none") as handler:
            assert handler.check() is SolverAction.NONE
            os.kill(os.getpid(), signal.SIGHUP)
            os.kill(os.getpid(), signal.SIGINT)  # handled: no KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGTERM)  # "none": caught and ignored, as Caffe's effect
            assert [handler.check(), handler.check(), handler.check(), handler.check()] == [
                SolverAction.SNAPSHOT, SolverAction.STOP, SolverAction.NONE, SolverAction.NONE]
            assert handler.stopped_by is signal.SIGINT
        assert all(signal.getsignal(signum) is signal.default_int_handler for signum in before)
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)
    with pytest.raises(ValueError, match='Invalid signal effect "later" was specified for sigterm_effect'):
        SignalHandler("stop", "snapshot", "later")


def test_signals_ignored_at_start_stay_ignored(caplog):
    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a process started with `cmd &` from a script
    try:
        with caplog.at_level("INFO", logger="msfnet_caffe"), SignalHandler() as handler:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) == handler._handle
            os.kill(os.getpid(), signal.SIGINT)
            assert handler.check() is SolverAction.NONE
        assert "SIGINT is ignored in this process (started in the background?): it stays ignored" in caplog.text
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_progress_line_text():
    line = ProgressLine(sys.stderr, 350_000, in_place=False)
    line.start(0)
    assert line.text(0, 1.5, time.perf_counter()) == "[iter 0/350000 0.0%] 0 iter/s, ETA ?, loss 1.5"
    line._start = (100.0, 0)
    assert line.text(1000, 0.25, 200.0) == "[iter 1000/350000 0.3%] 10 iter/s, ETA 9:41:40, loss 0.25"
    assert line.text(100, 0.25, 200.0) == "[iter 100/350000 0.0%] 1 iter/s, ETA 4d 01:11:40, loss 0.25"


def test_sighup_snapshots_and_sigint_stops_a_real_run(tmp_path):
    solver = example_solver(tmp_path / "long.prototxt", snapshot_prefix=str(tmp_path / "long"), max_iter=100000,
                            snapshot=0, display=1, test_interval=100000)
    with Command(["msfnet_caffe", "train", "--solver", str(solver)], cwd=REPO) as run:
        run.wait_for(r"\] Iteration 3, lr = ")
        run.process.send_signal(signal.SIGHUP)
        hup = int(run.wait_for(r"Snapshotting solver state to binary proto file .*long_iter_(\d+)\.solverstate")[1])
        run.wait_for(rf"\] Iteration {hup + 2}, lr = ")  # it goes on
        run.process.send_signal(signal.SIGINT)
        stop = int(run.wait_for(r"Snapshotting solver state to binary proto file .*long_iter_(\d+)\.solverstate")[1])
        run.wait_for(r"\] Optimization stopped early\.")
        assert run.process.wait(timeout=60) == 0
    assert stop > hup >= 3
    assert (tmp_path / f"long_iter_{hup}.caffemodel").exists() and (tmp_path / f"long_iter_{stop}.resume.json").exists()
