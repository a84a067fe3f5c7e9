"""``msfnet-caffe reproduce``: a tiny reproduction (two rows, a few iterations, tiny data, no data workers) runs
end to end and writes its three files; one interrupted (SIGTERM, then kill -9 of its process group) and re-run
gives the same figures as one that was not; a re-run with other arguments, a missing Scene Flow root, list or
row is one line before any training; the paper-scale jobs' files are the solvers of prototxt/ with three fields
changed; the table's orderings and seed spread."""
from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from subprocess_helpers import Command

from msfnet_caffe.cli.command_line import main
from msfnet_caffe.data.synthetic import generate
from msfnet_caffe.proto import parse_file
from msfnet_caffe.cli import reproduce
from msfnet_caffe.cli.reproduce import CLAIMS, ROWS, Settings, _write_job_files, parse_seeds, summarise

REPO = Path(__file__).resolve().parent.parent
ROWS_RUN = "dispnetc,1stack"  # the two cheapest rows
TINY = ["--scale", "cpu", "--rows", ROWS_RUN, "--iterations", "4", "--test-pairs", "2", "--workers", "0"]
FIGURES = ("row", "seed", "iterations", "bad3", "epe", "pairs")  # what does not depend on when and where it ran


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_synthetic")
    generate(root, train=4, test=2, height=128, width=256, seed=1, max_disparity=32, workers=1)
    return root


@pytest.fixture(scope="module")
def uninterrupted(tiny_set, tmp_path_factory):
    # A process of its own, as the interrupted runs (Command: one thread), so that the arithmetic is the same.
    out = tmp_path_factory.mktemp("reproduce") / "out"
    with Command(["msfnet_caffe", "reproduce", *TINY, "--root", str(tiny_set), "--out", str(out)],
                 cwd=out.parent) as run:
        stderr = run.rest(timeout=600)
    assert run.process.returncode == 0, stderr
    return out


def figures(out: Path) -> list[tuple]:
    with open(out / "results.csv", newline="") as table:
        return [tuple(row[key] for key in FIGURES) for row in csv.DictReader(table)]


def test_a_tiny_reproduction_writes_its_table_results_and_figure(uninterrupted):
    rows = figures(uninterrupted)
    assert [row[:3] for row in rows] == [("dispnetc", "1", "4"), ("1stack", "1", "4")]
    assert all(float(row[3]) >= 0 and float(row[4]) > 0 and row[5] == "2" for row in rows)
    table = (uninterrupted / "table.md").read_text()
    assert "| DispNetC (quoted) | Table 5 | 9.67 | 1.84 |" in table and "| one stack | Table 4 | 5.38 | 1.63 |" in table
    assert (uninterrupted / "table.png").read_bytes().startswith(b"\x89PNG")
    baseline = json.loads((uninterrupted / "constant.json").read_text())
    assert baseline["training_frames"] == 4 and baseline["pairs"] == 2 and 0 < baseline["disparity"] <= 32
    assert 0 < baseline["epe"] and f"| constant baseline: every pixel {baseline['disparity']:.2f} px" in table
    job = uninterrupted / "1stack" / "seed1"
    solver = parse_file(job / "solver.prototxt")
    assert (solver["max_iter"], solver["random_seed"], solver["type"]) == (4, 1, "Adam")
    train = (job / "train.prototxt").read_text()
    assert "seed: 1" in train and "num_workers: 0" in train and "crop_height: 128" in train
    assert "Optimization Done." in (job / "train.log").read_text()
    # Snapshots every iteration; once tested, the job keeps only the final one (the one its test read).
    assert sorted(path.name for path in job.glob("snap_iter_*")) == [
        "snap_iter_4.caffemodel", "snap_iter_4.resume.json", "snap_iter_4.solverstate"]
    assert (job / "test.txt").read_text().startswith("Testing msfnet_1stack_deploy on 2 image(s) of synthetic TEST")


def test_an_interrupted_reproduction_goes_on_to_the_same_figures(tiny_set, uninterrupted, tmp_path):
    out = tmp_path / "out"
    command = ["msfnet_caffe", "reproduce", *TINY, "--root", str(tiny_set), "--out", str(out)]
    first, second = out / "dispnetc" / "seed1", out / "1stack" / "seed1"
    # SIGTERM in the first job: it snapshots and stops, exit status 128 + 15.
    with Command(command, cwd=tmp_path) as run:
        run.wait_for(r"dispnetc seed 1: training from the start")
        wait_for_file(first / "snap_iter_1.solverstate", run)
        run.process.send_signal(signal.SIGTERM)
        assert run.process.wait(timeout=120) == 128 + signal.SIGTERM, run.rest()
    assert not (first / "result.json").exists()
    # kill -9 of the whole process group in the second job: its last snapshot is all that is left of it.
    with Command(command, cwd=tmp_path, new_session=True) as run:
        run.wait_for(r"dispnetc seed 1: training from iteration \d+ to 4")
        wait_for_file(second / "snap_iter_2.solverstate", run)
        os.killpg(run.process.pid, signal.SIGKILL)
        run.process.wait(timeout=30)
    assert (first / "result.json").is_file() and not (second / "result.json").exists()
    with Command(command, cwd=tmp_path) as run:
        stderr = run.rest(timeout=300)
    assert run.process.returncode == 0, stderr
    assert "dispnetc seed 1: training" not in stderr  # a finished job is not trained again
    assert "1stack seed 1: training from iteration 2 to 4" in stderr
    assert figures(out) == figures(uninterrupted)


def test_a_tested_job_keeps_its_final_snapshot_and_other_files(tmp_path):
    job = reproduce.Job(ROWS["msfnet"], 1, tmp_path)
    names = ["snap_iter_2.caffemodel", "snap_iter_2.solverstate", "snap_iter_10.caffemodel", "snap_iter_10.solverstate",
             "snap_iter_10.resume.json", "snap.lock", "snap_iter_best.caffemodel", "train.log"]
    for name in names:
        (tmp_path / name).write_bytes(b"x" * 1000)
    said = []
    reproduce._remove_earlier_snapshots(job, 10, said.append)  # 2 < 10 as numbers, not as text
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted(names[2:])
    assert said == ["msfnet seed 1: removed 2 files of earlier snapshots (0.0 GB; --keep-snapshots keeps them)"]


def test_the_constant_baseline_is_the_median_training_disparity_scored_as_the_rows(tiny_set, tmp_path):
    from msfnet_caffe.data.datasets import SyntheticStereo

    settings = Settings("cpu", tmp_path, ["msfnet"], {"msfnet": 1}, str(tiny_set))
    baseline = reproduce._constant_baseline(settings, lambda text: None)
    truths = [SyntheticStereo(tiny_set, split=split).get(index)["disparity"].numpy()[0]
              for split, count in (("TRAIN", 4), ("TEST", 2)) for index in range(count)]
    median = np.median(np.concatenate([truth[::2, ::2].ravel() for truth in truths[:4]]))
    assert baseline["disparity"] == pytest.approx(median, abs=1e-4)
    errors = [np.abs(truth - baseline["disparity"]) for truth in truths[4:]]  # every pixel of a synthetic frame
    assert baseline["epe"] == pytest.approx(np.mean([error.mean() for error in errors]), rel=1e-5)
    assert baseline["bad3"] == pytest.approx(np.mean([(error > 3).mean() * 100 for error in errors]), rel=1e-5)
    assert reproduce._constant_baseline(settings, None) == baseline  # computed once, then read


def test_keep_snapshots_reaches_the_reproduction_and_each_device_process(tmp_path, monkeypatch):
    asked = {}
    monkeypatch.setattr(reproduce, "reproduce", lambda **kwargs: asked.update(kwargs) or [])
    assert main(["reproduce", "--scale", "cpu", "--out", str(tmp_path), "--keep-snapshots"]) == 0
    assert asked["keep_snapshots"] is True
    assert main(["reproduce", "--scale", "cpu", "--out", str(tmp_path)]) == 0
    assert asked["keep_snapshots"] is False
    settings = Settings("cpu", tmp_path, ["msfnet"], {"msfnet": 1}, "data/synthetic", keep_snapshots=True)
    assert settings.command_line("0", 2)[-1] == "--keep-snapshots" and "keep_snapshots" not in settings.manifest()
    assert settings.command_line(None, 2)[-3:-1] == ["--side-by-side-of", "2"] and "--gpu" not in \
        settings.command_line(None, 2)


def test_processes_side_by_side_share_the_jobs_and_stop_together(tiny_set, uninterrupted, tmp_path):
    out = tmp_path / "out"
    command = ["msfnet_caffe", "reproduce", *TINY, "--root", str(tiny_set), "--out", str(out), "--processes", "2"]
    # SIGTERM to the parent alone, while its first process trains: passed on, each process stops after its
    # snapshot (or before it started a job), and the parent exits as one reproduce stopped by it.
    with Command(command, cwd=tmp_path, new_session=True) as run:
        run.wait_for(r"--processes 2: 2 processes with 1 thread each take the jobs side by side")
        wait_for_file(out / "dispnetc" / "seed1" / "snap_iter_1.solverstate", run)
        run.process.send_signal(signal.SIGTERM)
        assert run.process.wait(timeout=120) == 128 + signal.SIGTERM, run.rest()
        stderr = run.rest()
        time.sleep(0.5)
        with pytest.raises(ProcessLookupError):  # no process of the group is left
            os.killpg(run.process.pid, 0)
    assert "stopped by SIGTERM after its snapshot" in stderr
    assert not (out / "dispnetc" / "seed1" / "result.json").exists()
    with Command(command, cwd=tmp_path) as run:
        stderr = run.rest(timeout=600)
    assert run.process.returncode == 0, stderr
    # Each job trained by one process (the other left it), and the figures as one process's, bit for bit.
    assert stderr.count("dispnetc seed 1: training from iteration") == 1
    assert stderr.count("1stack seed 1: training") == 1
    assert "another reproduce process is running it" in stderr
    assert figures(out) == figures(uninterrupted)
    assert (out / "table.md").is_file()


def test_processes_are_for_the_cpu(tmp_path, capsys):
    line = one_error_line(capsys, ["reproduce", "--scale", "cpu", "--out", str(tmp_path), "--processes", "2",
                                   "--gpu", "0"])
    assert "--processes runs jobs side by side on the CPU" in line and "--gpu 0" in line
    line = one_error_line(capsys, ["reproduce", "--scale", "cpu", "--out", str(tmp_path), "--processes", "0"])
    assert "--processes must be at least 1, got 0" in line


def wait_for_file(path: Path, run: Command, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not path.is_file():
        assert run.process.poll() is None and time.monotonic() < deadline, run.rest()
        time.sleep(0.05)


def one_error_line(capsys, argv: list[str]) -> str:
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("msfnet-caffe: error: "), err
    return err.strip()


def test_a_re_run_with_other_arguments_is_refused_naming_the_difference(uninterrupted, tiny_set, capsys):
    argv = ["reproduce", *TINY, "--root", str(tiny_set), "--out", str(uninterrupted)]
    line = one_error_line(capsys, [*argv[:argv.index("--iterations")], "--iterations", "5",
                                   *argv[argv.index("--iterations") + 2:]])
    assert "this folder holds a reproduction asked with other arguments (iterations 4 there, 5 now; " in line
    line = one_error_line(capsys, [*argv, "--seeds", "2"])
    assert "seeds {'dispnetc': 1, '1stack': 1} there, {'dispnetc': 2, '1stack': 2} now" in line


def test_a_folder_made_with_another_schedule_is_refused(uninterrupted, tiny_set, capsys, tmp_path):
    # The schedule is the program's, not an argument: a version with another one must not mix its jobs in.
    out = tmp_path / "out"
    shutil.copytree(uninterrupted, out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schedule"]["max_iter"] == 4 and manifest["schedule"]["base_lr"] == 0.0005
    manifest["schedule"]["stepvalues"] = [2]
    (out / "manifest.json").write_text(json.dumps(manifest))
    line = one_error_line(capsys, ["reproduce", *TINY, "--root", str(tiny_set), "--out", str(out)])
    assert "schedule {" in line and "'stepvalues': [2]" in line


def test_missing_inputs_are_one_line_before_any_training(tmp_path, capsys):
    out = tmp_path / "out"
    line = one_error_line(capsys, ["reproduce", "--scale", "paper", "--out", str(out), "--root",
                                   str(tmp_path / "FlyingThings3D")])
    assert "FlyingThings3D: no Scene Flow (FlyingThings3D) folder here" in line
    (tmp_path / "FlyingThings3D").mkdir()
    line = one_error_line(capsys, ["reproduce", "--scale", "paper", "--out", str(out), "--root",
                                   str(tmp_path / "FlyingThings3D"), "--train-list", str(tmp_path / "none.txt")])
    assert "none.txt" in line and "crl-filter" in line
    line = one_error_line(capsys, ["reproduce", "--scale", "cpu", "--out", str(out), "--rows", "msfnet,4stacks"])
    assert "--rows: 4stacks" in line
    assert not out.exists()  # nothing written before the checks pass


def test_paper_scale_jobs_use_the_solvers_of_prototxt_with_three_fields_changed(tmp_path):
    settings = Settings("paper", tmp_path / "out", list(ROWS), parse_seeds("1,msfnet=2", list(ROWS)),
                        str(tmp_path / "FT3D"), train_list="lists/train.txt", test_list="lists/test.txt")
    assert [(job.row.name, job.seed) for job in settings.jobs()][-2:] == [("dispnetc", 1), ("msfnet", 2)]
    for job in settings.jobs():
        solver = parse_file(_write_job_files(settings, job))
        original = parse_file(REPO / "prototxt" / job.row.solver)
        changed = {"net", "snapshot_prefix", "random_seed"}
        assert {f.name: f.value for f in solver if f.name not in changed} == \
            {f.name: f.value for f in original if f.name not in changed}, job.row.solver
        assert (solver["net"], solver["snapshot_prefix"], solver["random_seed"]) == (
            str(job.folder / "train.prototxt"), str(job.folder / "snap"), job.seed)
        train = (job.folder / "train.prototxt").read_text()
        assert f'root: "{tmp_path / "FT3D"}"' in train and 'list_file: "lists/train.txt"' in train
        assert 'list_file: "lists/test.txt"' in train and f"seed: {job.seed}" in train


def test_the_cpu_schedule_scaled_to_few_iterations_keeps_its_steps_increasing():
    assert reproduce._cpu_schedule(None) == reproduce.CPU_SCHEDULE
    for iterations in range(1, 40):
        steps = reproduce._cpu_schedule(iterations)["stepvalues"]
        assert list(steps) == sorted(set(steps)) and all(0 < step < iterations for step in steps), (iterations, steps)
    assert reproduce._cpu_schedule(4)["stepvalues"] == (1,)  # 1500 and 2500 of 6000 both scale to 1


def test_seeds_per_row():
    rows = ["msfnet", "dispnetc"]
    assert parse_seeds("1", rows) == {"msfnet": 1, "dispnetc": 1}
    assert parse_seeds("2,msfnet=3", rows) == {"msfnet": 3, "dispnetc": 2}
    for bad in ("0", "msfnet=x", "nope=2"):
        with pytest.raises(Exception, match="--seeds"):
            parse_seeds(bad, rows)


def test_the_table_says_which_orderings_hold_and_by_how_many_seed_deviations(tmp_path):
    settings = Settings("cpu", tmp_path, ["msfnet", "no_guidance", "dispnetc"],
                        {"msfnet": 3, "no_guidance": 1, "dispnetc": 1}, "data/synthetic")

    def result(row, seed, bad3, epe):
        return {"row": row, "seed": seed, "iterations": 2500, "training_seconds": 1.0, "bad3": bad3, "epe": epe,
                "pairs": 40, "machine": "m1; load average 0.5" if seed == 1 else "m2", "finished": "t"}

    results = [result("msfnet", 1, 9.0, 1.5), result("msfnet", 2, 10.0, 1.6), result("msfnet", 3, 11.0, 1.7),
               result("no_guidance", 1, 12.0, 1.4), result("dispnetc", 1, 8.0, 1.9)]
    rows_csv, table = summarise(results, settings)
    assert rows_csv.count("\n") == 6
    assert "| MSFNet | Tables 2-5 | 5.05 | 1.58 | 10.00 ± 1.00 | 1.600 ± 0.100 | 3 of 3 | 2500 |" in table
    assert "> 3 px 1.00 %, EPE 0.100 px" in table
    claims = {line.split(" | ")[1].split(":")[0]: line for line in table.splitlines() if line.startswith("| Table ")}
    assert "holds (+2, +2.0 seed sd) | does not hold (-0.2, -2.0 seed sd)" in claims[CLAIMS[0].words]
    assert "does not hold (-2, -2.0 seed sd) | holds (+0.3, +3.0 seed sd)" in claims["DispNetC above MSFNet"]
    assert len(claims) == 2  # only the claims whose rows were run
    assert table.endswith("Machines, as each run measured its own at its start:\n"
                          "- msfnet seed 1, no_guidance seed 1, dispnetc seed 1: m1; load average 0.5\n"
                          "- msfnet seed 2, msfnet seed 3: m2\n")


def test_the_training_time_counts_only_the_iterations_that_led_to_the_final_snapshot(tmp_path, monkeypatch):
    job = reproduce.Job(ROWS["1stack"], 1, tmp_path)
    clock = [0.0]
    monkeypatch.setattr(reproduce.time, "monotonic", lambda: clock[0])

    class Solver:
        iter = 0

    def run(resumed_from, iterations, snapshot_every=2, seconds_each=10.0):
        progress = reproduce._Progress(lambda line: None, job, 1, 1, 4, [], resumed_from)
        solver = Solver()
        solver.iter = resumed_from or 0
        for _ in range(iterations):
            clock[0] += seconds_each
            solver.iter += 1
            if solver.iter % snapshot_every == 0:
                Path(f"{job.prefix}_iter_{solver.iter}.solverstate").touch()
            progress(solver)
        progress.finish()

    def timing():
        return json.loads((tmp_path / "timing.json").read_text())

    # A stale timing.json of a run whose snapshots are gone does not count: training from the start starts at 0.
    (tmp_path / "timing.json").write_text(json.dumps({"training_seconds": 1e6}))
    run(None, 3)  # iterations 1-3 (the first one warms up uncounted); snapshot 2 at 10 s; killed after 3, at 20 s
    assert timing() == {"training_seconds": 20.0, "at_snapshot": {"2": 10.0}}
    # Resumed from snapshot 2: iteration 3's lost 10 s are not counted, only what led to snapshot 4.
    run(2, 2)
    assert timing() == {"training_seconds": 20.0, "at_snapshot": {"2": 10.0, "4": 20.0}}
    assert reproduce._training_seconds(job, 4) == 20.0


def test_the_eta_takes_a_later_job_as_long_as_its_rows_finished_seeds(tmp_path, monkeypatch):
    settings = Settings("cpu", tmp_path, ["msfnet", "dispnetc"], {"msfnet": 2, "dispnetc": 2}, "data/synthetic")
    for name, seconds in (("msfnet", 300.0), ("dispnetc", 100.0)):
        folder = tmp_path / name / "seed1"
        folder.mkdir(parents=True)
        (folder / reproduce.RESULT).write_text(json.dumps({"training_seconds": seconds, "iterations": 100}))
    measured = reproduce._seconds_per_iteration(settings.jobs())
    assert measured == {"msfnet": 3.0, "dispnetc": 1.0}

    clock, lines = [0.0], []
    monkeypatch.setattr(reproduce.time, "monotonic", lambda: clock[0])
    # This job (seed 2 of a row not measured: 10 s per iteration), then one of each measured row and one not measured.
    job = reproduce.Job(ROWS["1stack"], 2, tmp_path / "1stack")
    job.folder.mkdir()
    later = [(100, measured["msfnet"]), (100, measured["dispnetc"]), (100, None)]
    progress = reproduce._Progress(lines.append, job, 1, 4, 100, later, None, interval=0.0)

    class Solver:
        iter = 0

    solver = Solver()
    for _ in range(11):
        progress(solver)
        clock[0] += 10.0
        solver.iter += 1
    # 90 iterations left here at 10 s (900 s), then 300 + 100 + 1000 s: 2300 s in all.
    assert lines[-1].endswith("10.00 s per iteration; this job's ETA 0:15:00, the reproduction's 0:38:20")
    # One of two processes side by side: the later jobs' 1400 s are shared, 900 + 700 s.
    progress = reproduce._Progress(lines.append, job, 1, 4, 100, later, None, interval=0.0, side_by_side=2)
    solver.iter = 0
    for _ in range(11):
        progress(solver)
        clock[0] += 10.0
        solver.iter += 1
    assert lines[-1].endswith("this job's ETA 0:15:00, the reproduction's 0:26:40")
