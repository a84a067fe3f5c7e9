"""``msfnet-caffe demo``: the training-time projection (a Solver callback) and, on a demo made fast (a tiny
net on a tiny synthetic set in place of MSFNet), the announcement, the projection line, the evaluation's
progress bar and the results table, none of them mixed with another."""
from __future__ import annotations

import io
import json
import re
import signal
from types import SimpleNamespace

import pytest
from subprocess_helpers import Command
from test_evaluate import TerminalStream, render_terminal
from test_infer import TINY_DEPLOY

import msfnet_caffe.cli.demo as demo
from msfnet_caffe.data import SyntheticStereo
from msfnet_caffe.data.synthetic import generate
from msfnet_caffe.cli.demo import TrainingProjection

pytestmark = pytest.mark.usefixtures("one_thread")


class FakeClock:
    """``perf_counter`` that moves only when told to."""

    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_projection_is_the_measured_rate_times_the_iterations_once():
    clock, said = FakeClock(), []
    projection = TrainingProjection(200, said.append, after=5, clock=clock)
    for iteration in range(1, 12):  # called after each iteration, as the Solver's callbacks are
        clock.now += 9.0 if iteration == 1 else 2.0  # a slow first iteration, then 2 s each
        projection(SimpleNamespace(iter=iteration))
        assert len(said) == (1 if iteration >= 6 else 0)
    assert said == ["measured 2.00 s per iteration (iterations 2 to 6): training 200 iterations takes about "
                    "0:06:40 (0:06:28 to go; snapshots and test passes come on top)"]
    # A resumed run counts from where it started; a run that ends before the projection says nothing.
    said.clear()
    resumed = TrainingProjection(200, said.append, after=2, clock=clock)
    for iteration in (101, 102, 103):
        clock.now += 3.0
        resumed(SimpleNamespace(iter=iteration))
    assert said == ["measured 3.00 s per iteration (iterations 102 to 103): training 100 iterations takes about "
                    "0:05:00 (0:04:51 to go; snapshots and test passes come on top)"]
    short = TrainingProjection(4, said.append, after=5, clock=clock)
    for iteration in range(1, 5):
        short(SimpleNamespace(iter=iteration))
    assert len(said) == 1


# The tiny deploy net of test_infer trained as the demo trains MSFNet: its Input layers become a StereoData
# layer over the synthetic set, and its prediction gets an L1 loss. Same layer names: the snapshot loads into it.
TINY_TRAIN = TINY_DEPLOY.replace(
    '''layer { name: "image_left" type: "Input" top: "image_left" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
layer { name: "image_right" type: "Input" top: "image_right" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
''', '''layer { name: "data" type: "StereoData" top: "image_left" top: "image_right" top: "disp_gt"
  stereo_data_param { dataset: SYNTHETIC root: "data/synthetic" split: TRAIN batch_size: 1 crop_height: 64
                      crop_width: 64 shuffle: true num_workers: 0 } }
''') + '''layer { name: "loss" type: "L1Loss" bottom: "disp" bottom: "disp_gt" top: "loss"
        l1_loss_param { normalize_by_num_entries: true } }
'''
TINY_DATA = {"train": 4, "test": 3, "height": 64, "width": 256, "seed": 0, "max_disparity": 40}
TINY_SOLVER = '''net: "tiny_train.prototxt"
type: "Adam"
base_lr: 0.001
momentum: 0.9
momentum2: 0.999
lr_policy: "fixed"
max_iter: 9
display: 0
snapshot_prefix: "snapshots/tiny"
solver_mode: CPU
random_seed: 0
'''


@pytest.fixture
def fast_demo(tmp_path, monkeypatch):
    """The demo's files replaced by the tiny ones in a fresh folder, which becomes the current directory."""
    assert "StereoData" in TINY_TRAIN and "Input" not in TINY_TRAIN
    monkeypatch.chdir(tmp_path)  # the demo's paths are relative to the current directory, as Caffe's
    monkeypatch.setattr(demo, "DATA_ARGUMENTS", TINY_DATA)
    generate(tmp_path / "data" / "synthetic", **TINY_DATA, workers=1)
    (tmp_path / "tiny_train.prototxt").write_text(TINY_TRAIN)
    (tmp_path / "tiny_deploy.prototxt").write_text(TINY_DEPLOY)
    (tmp_path / "tiny_solver.prototxt").write_text(TINY_SOLVER)
    monkeypatch.setattr(demo, "SOLVER", "tiny_solver.prototxt")
    monkeypatch.setattr(demo, "DEPLOY", "tiny_deploy.prototxt")
    return tmp_path


BAR = re.compile(r"\[(\d)/3\] +\d+% \|[#.]{24}\| \S+ pair/s ETA \S+ TEST/A/0000/000\d$")
PROJECTION = re.compile(r"\[demo\] measured (\d+\.\d\d) s per iteration \(iterations 2 to 6\): training 9 iterations "
                        r"takes about \d:\d\d:\d\d \(\d:\d\d:\d\d to go; snapshots and test passes come on top\)$")
TABLE = ["method (3 held-out synthetic pairs)", "MSFNet trained", "MSFNet untrained", "StereoSGBM"]


def test_fast_demo_announces_projects_and_shows_the_evaluation_progress(fast_demo):
    stream = io.StringIO()  # no terminal: the progress shows as plain lines
    results = demo.run_demo(pairs=3, stream=stream, progress=True)
    assert set(results) == {"MSFNet trained", "MSFNet untrained", "StereoSGBM"}
    lines = stream.getvalue().splitlines()
    machine = next(line for line in lines if line.startswith("[demo] this machine: "))
    assert re.search(r", (AVX-512|AVX2|AVX|SSE4\.2|baseline) \(kernels: \w+\), .*float32 matmul \d+ GFLOP/s", machine)
    assert any(line.startswith("[demo] the whole demo takes about 5 min on an AVX2 AMD EPYC with a 190 GFLOP/s "
                               "matmul; the time per iteration measured here") for line in lines)
    assert sum(bool(PROJECTION.match(line)) for line in lines) == 1, lines
    bars = [index for index, line in enumerate(lines) if BAR.match(line)]
    assert bars and lines[bars[-1]].startswith("[3/3] 100% ")
    table = next(index for index, line in enumerate(lines) if line.startswith(TABLE[0]))
    assert bars[-1] < table  # the bar is done before the table is printed
    assert [line.split("  ")[0] for line in lines[table:table + 4]] == TABLE
    assert all(re.fullmatch(r"[\w ]+ +\d+\.\d\d +\d+\.\d\d", line) for line in lines[table + 1:table + 4])


def test_fast_demo_on_a_terminal_keeps_every_line_whole(fast_demo):
    terminal = TerminalStream()
    demo.run_demo(pairs=3, stream=terminal, progress=True)
    screen = render_terminal(terminal.getvalue())
    # In place, the training progress line and the bar each leave their last state only, and every [demo] line,
    # the projection's included, has a line of its own.
    assert sum(bool(PROJECTION.match(line)) for line in screen) == 1, screen
    assert sum(line.startswith("[iter ") for line in screen) == 1
    assert [line for line in screen if BAR.match(line)] == [next(line for line in screen if BAR.match(line))]
    assert next(line for line in screen if BAR.match(line)).startswith("[3/3] 100% ")
    assert all(line.startswith(("[demo] ", "[iter ", "[3/3] ", *TABLE)) for line in screen), screen


# The fast demo as a real command: the demo's files are set in a small launcher, then ``msfnet-caffe demo`` runs.
LAUNCHER = '''import sys
import msfnet_caffe.cli.demo as demo
from msfnet_caffe.cli.command_line import main
demo.SOLVER, demo.DEPLOY = "tiny_solver.prototxt", "tiny_deploy.prototxt"
demo.DATA_ARGUMENTS = {data!r}
sys.exit(main(["demo"]))
'''


def test_sigterm_during_the_demo_s_training_snapshots_and_ends_it(fast_demo):
    (fast_demo / "tiny_solver.prototxt").write_text(TINY_SOLVER.replace("max_iter: 9", "max_iter: 1000000"))
    (fast_demo / "launch_demo.py").write_text(LAUNCHER.format(data=TINY_DATA))
    with Command(["launch_demo"], cwd=fast_demo) as run:
        run.wait_for(r"^\[demo\] measured \d+\.\d\d s per iteration")
        run.process.send_signal(signal.SIGTERM)
        stop = int(run.wait_for(r"^\[demo\] training stopped by SIGTERM at iteration (\d+); snapshot "
                                r"snapshots/tiny_iter_\d+\.caffemodel; the evaluation is skipped")[1])
        output = run.rest(timeout=60)
        assert run.process.returncode == 128 + signal.SIGTERM
    assert stop >= 6 and TABLE[0] not in output and "Traceback" not in output
    for suffix in ("caffemodel", "solverstate", "resume.json"):
        assert (fast_demo / "snapshots" / f"tiny_iter_{stop}.{suffix}").is_file()


def test_sigterm_to_a_demo_with_data_workers_ends_it(fast_demo):
    # The signal reaches the demo alone (as `kill PID` sends it); its workers ignore SIGTERM (it is the owner's
    # to act on), so the demo must stop them itself: left to the exit handlers, multiprocessing's terminate-and-join
    # of its children never returned.
    (fast_demo / "tiny_train.prototxt").write_text(TINY_TRAIN.replace("num_workers: 0", "num_workers: 1"))
    (fast_demo / "tiny_solver.prototxt").write_text(TINY_SOLVER.replace("max_iter: 9", "max_iter: 1000000"))
    # The workers' fork server imports the main module: the launcher runs the demo under a main guard.
    launcher = LAUNCHER.format(data=TINY_DATA).replace('sys.exit(main(["demo"]))',
                                                        'if __name__ == "__main__":\n    sys.exit(main(["demo", "--evaluate-every", "3"]))')
    (fast_demo / "launch_demo.py").write_text(launcher)
    with Command(["launch_demo"], cwd=fast_demo) as run:
        run.wait_for(r"^\[demo\] measured \d+\.\d\d s per iteration")
        run.process.send_signal(signal.SIGTERM)
        run.wait_for(r"^\[demo\] training stopped by SIGTERM at iteration \d+")
        output = run.rest(timeout=60)
        assert run.process.returncode == 128 + signal.SIGTERM
    assert "Traceback" not in output


def test_a_set_made_with_other_arguments_is_regenerated_with_the_demo_s(fast_demo, monkeypatch):
    stream = io.StringIO()
    wanted = {**TINY_DATA, "max_disparity": 24, "test": 2}
    monkeypatch.setattr(demo, "DATA_ARGUMENTS", wanted)
    demo._ensure_data(stream)
    said = stream.getvalue()
    assert ("data/synthetic holds a synthetic set made with other arguments (test 3 (the demo's: 2), max_disparity "
            "40 (the demo's: 24)): regenerating it") in said
    manifest = json.loads((fast_demo / "data" / "synthetic" / "synthetic.json").read_text())
    assert demo._data_arguments_of(manifest) == wanted
    test_set = SyntheticStereo("data/synthetic", split="TEST", targets=("disparity",))
    assert len(test_set) == 2
    assert max(float(test_set[i]["disparity"].max()) for i in range(2)) <= 24
    stream = io.StringIO()
    demo._ensure_data(stream)  # now it is the demo's
    assert stream.getvalue() == "[demo] using the synthetic set in data/synthetic\n"


def test_learning_curve_evaluates_every_k_iterations_and_keeps_its_time_out_of_training(tmp_path):
    clock, said, evaluated = FakeClock(), [], []

    def evaluate(solver):
        evaluated.append(solver.iter)
        clock.now += 50.0  # an evaluation takes 50 s: not training time
        return 10.0 / solver.iter, 100.0 / solver.iter

    curve = demo.LearningCurve(2, evaluate, tmp_path / "curve.csv", said.append, clock=clock)
    curve.record(0, 20.0, 100.0)
    curve.start()
    for iteration in range(1, 6):
        clock.now += 3.0  # an iteration takes 3 s
        curve(SimpleNamespace(iter=iteration))
    assert evaluated == [2, 4]
    assert curve.rows == [(0, 0.0, 20.0, 100.0), (2, 6.0, 5.0, 50.0), (4, 12.0, 2.5, 25.0)]
    assert curve.training_seconds() == 15.0
    assert said[1] == "held-out pairs at iteration 2: EPE 5.00 px, > 3 px 50.00 %"
    assert (tmp_path / "curve.csv").read_text().splitlines() == [
        "iteration,training_seconds,epe,bad3", "0,0.0,20.0,100.0", "2,6.0,5.0,50.0", "4,12.0,2.5,25.0"]
    with pytest.raises(ValueError, match="every must be at least 1"):
        demo.LearningCurve(0, evaluate, tmp_path / "x.csv", said.append)


def test_fast_demo_with_a_learning_curve_writes_its_table_and_figure(fast_demo):
    stream = io.StringIO()
    results = demo.run_demo(pairs=2, stream=stream, progress=False, evaluate_every=3)
    rows = (fast_demo / "snapshots" / "tiny_curve.csv").read_text().splitlines()
    assert rows[0] == "iteration,training_seconds,epe,bad3"
    assert [int(row.split(",")[0]) for row in rows[1:]] == [0, 3, 6, 9]
    final = rows[-1].split(",")
    # The curve's last point is the table's trained row: the same weights on the same pairs.
    assert float(final[2]) == pytest.approx(results["MSFNet trained"]["epe"], rel=1e-6)
    assert float(final[3]) == pytest.approx(results["MSFNet trained"]["bad3"], rel=1e-6)
    first = rows[1].split(",")
    assert float(first[2]) == pytest.approx(results["MSFNet untrained"]["epe"], rel=1e-6)
    assert (fast_demo / "snapshots" / "tiny_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[demo] learning curve (held-out EPE and > 3 px against iterations, StereoSGBM as lines) in " \
           "snapshots/tiny_curve.png" in stream.getvalue()


def test_without_matplotlib_the_curve_is_its_table_and_the_demo_says_so(fast_demo, monkeypatch):
    monkeypatch.setattr(demo, "_pyplot", lambda: None)
    stream = io.StringIO()
    demo.run_demo(pairs=1, stream=stream, progress=False, evaluate_every=9)
    rows = (fast_demo / "snapshots" / "tiny_curve.csv").read_text().splitlines()
    assert [int(row.split(",")[0]) for row in rows[1:]] == [0, 9]
    assert not (fast_demo / "snapshots" / "tiny_curve.png").exists()
    said = stream.getvalue()
    assert "[demo] no figure of the learning curve: it needs matplotlib (pip install 'msfnet-caffe[plot]')" in said
    assert "[demo] learning curve (held-out EPE" not in said


def test_a_resumed_learning_curve_keeps_its_rows_up_to_the_snapshot_and_its_training_seconds(tmp_path):
    path = tmp_path / "curve.csv"
    path.write_text("iteration,training_seconds,epe,bad3\n0,0.0,20.0,100.0\n2,6.0,5.0,50.0\n4,12.0,2.5,25.0\n")
    clock, said = FakeClock(), []
    curve = demo.LearningCurve(2, lambda solver: (1.0, 10.0), path, said.append, clock=clock)
    assert curve.resume(3) == 2  # the row of iteration 4 came from weights the resumed run replaces
    assert curve.rows == [(0, 0.0, 20.0, 100.0), (2, 6.0, 5.0, 50.0)]
    curve.start()
    clock.now += 3.0
    curve(SimpleNamespace(iter=4))
    assert curve.rows[-1] == (4, 9.0, 1.0, 10.0)
    assert path.read_text().splitlines()[1:] == ["0,0.0,20.0,100.0", "2,6.0,5.0,50.0", "4,9.0,1.0,10.0"]
    assert demo.LearningCurve(2, None, tmp_path / "none.csv", said.append).resume(3) == 0
    path.write_text("iteration,seconds\n0,0.0\n")
    with pytest.raises(demo.FileError, match=r"curve\.csv: not a learning curve: its header is \['iteration', "
                                             r"'seconds'\], expected iteration,training_seconds,epe,bad3"):
        curve.resume(3)
    path.write_text("iteration,training_seconds,epe,bad3\n0,0.0,20.0,100.0\n2,6.0,five,50.0\n")
    with pytest.raises(demo.FileError, match=r"curve\.csv: line 3: not a row of iteration,training_seconds"):
        curve.resume(3)


def test_a_demo_resumed_from_its_snapshot_continues_its_curve_and_ends_as_the_whole_run(fast_demo):
    whole = demo.run_demo(pairs=2, stream=io.StringIO(), progress=False, evaluate_every=3)
    whole_rows = (fast_demo / "snapshots" / "tiny_curve.csv").read_text().splitlines()
    for path in (fast_demo / "snapshots").iterdir():
        path.unlink()
    demo.run_demo(iterations=6, pairs=2, stream=io.StringIO(), progress=False, evaluate_every=3)
    stream = io.StringIO()
    resumed = demo.run_demo(iterations=9, pairs=2, stream=stream, progress=False, evaluate_every=3,
                            snapshot="snapshots/tiny_iter_6.solverstate")
    said = stream.getvalue()
    assert "[demo] the learning curve goes on from its 3 rows up to iteration 6 in snapshots/tiny_curve.csv" in said
    assert ("[demo] resuming the training of MSFNet on data/synthetic from snapshots/tiny_iter_6.solverstate at "
            "iteration 6, to iteration 9") in said
    rows = (fast_demo / "snapshots" / "tiny_curve.csv").read_text().splitlines()
    assert [int(row.split(",")[0]) for row in rows[1:]] == [0, 3, 6, 9]
    # Resuming is exact: the same scores at every point as the uninterrupted run, and the same final table.
    assert [row.split(",")[2:] for row in rows] == [row.split(",")[2:] for row in whole_rows]
    assert resumed == whole
    with pytest.raises(demo.UsageError, match=r"snapshots/tiny_iter_9\.solverstate is at iteration 9, and the run "
                                              r"ends at iteration 9: give --iterations N with N > 9"):
        demo.run_demo(pairs=1, stream=io.StringIO(), progress=False, snapshot="snapshots/tiny_iter_9.solverstate")
    with pytest.raises(demo.MissingFileError, match="snapshots/none.solverstate"):
        demo.run_demo(pairs=1, stream=io.StringIO(), progress=False, snapshot="snapshots/none.solverstate")


def test_the_learning_curve_s_evaluations_leave_the_training_as_it_would_be_without_them(fast_demo):
    observed = demo.run_demo(pairs=2, stream=io.StringIO(), progress=False, evaluate_every=2)
    plain = demo.run_demo(pairs=2, stream=io.StringIO(), progress=False)
    assert observed["MSFNet trained"] == plain["MSFNet trained"]
