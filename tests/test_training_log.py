"""Training logs in Caffe's format: parsing (as parse_log.py), CSV, the plot, ``msfnet-caffe plot-log``."""
from __future__ import annotations

import csv
import math

import pytest

from msfnet_caffe.cli.command_line import main
from msfnet_caffe.cli.training_log import parse_log, plot_log, write_csv

# Lines as BVLC Caffe writes them (glog prefix, the solver's spacing), across New Year's Eve, with a test block
# before the first iteration (test_initialization), an old-style loss line and a NaN loss.
CAFFE_LOG = """\
Log file created at: 2026/12/31 23:59:58
I1231 23:59:58.000000 4242 caffe.cpp:218] Using CPUs.
I1231 23:59:58.500000 4242 solver.cpp:330] Iteration 0, Testing net (#0)
I1231 23:59:59.000000 4242 solver.cpp:397]     Test net output #0: epe = 12.5
I1231 23:59:59.000000 4242 solver.cpp:397]     Test net output #1: loss = 25 (* 1 = 25 loss)
I1231 23:59:59.250000 4242 solver.cpp:218] Iteration 0 (0 iter/s, 1.2s/10 iters), loss = 30.25
I1231 23:59:59.250000 4242 solver.cpp:237]     Train net output #0: loss_disp = 20.5 (* 1 = 20.5 loss)
I1231 23:59:59.250000 4242 solver.cpp:237]     Train net output #1: loss_predict_disp6 = 40 (* 0.5 = 20 loss)
I1231 23:59:59.250000 4242 sgd_solver.cpp:105] Iteration 0, lr = 0.0001
I0101 00:00:01.250000 4242 solver.cpp:218] Iteration 10 (5 iter/s, 2s/10 iters), loss = 8.5e-01
I0101 00:00:01.250000 4242 solver.cpp:237]     Train net output #0: loss_disp = 0.5 (* 1 = 0.5 loss)
I0101 00:00:01.250000 4242 solver.cpp:237]     Train net output #1: loss_predict_disp6 = 0.7 (* 0.5 = 0.35 loss)
I0101 00:00:01.250000 4242 sgd_solver.cpp:105] Iteration 10, lr = 5e-05
I0101 00:00:02.000000 4242 solver.cpp:330] Iteration 20, Testing net (#0)
I0101 00:00:03.000000 4242 solver.cpp:397]     Test net output #0: epe = 2.25
I0101 00:00:03.000000 4242 solver.cpp:397]     Test net output #1: loss = 2 (* 1 = 2 loss)
I0101 00:00:03.500000 4242 solver.cpp:218] Iteration 20, loss = nan
I0101 00:00:03.500000 4242 sgd_solver.cpp:105] Iteration 20, lr = 2.5e-05
I0101 00:00:04.000000 4242 solver.cpp:464] Snapshotting to binary proto file x_iter_20.caffemodel
"""


@pytest.fixture
def log_file(tmp_path):
    path = tmp_path / "train.log"
    path.write_text(CAFFE_LOG)
    return path


def test_parse_caffe_log(log_file):
    log = parse_log(log_file)
    assert log.train.columns == ["NumIters", "Seconds", "LearningRate", "loss", "loss_disp", "loss_predict_disp6"]
    assert log.train.column("NumIters") == [0, 10, 20]
    assert log.train.column("LearningRate") == [1e-4, 5e-5, 2.5e-5]
    assert log.train.column("loss")[:2] == [30.25, 0.85] and math.isnan(log.train.column("loss")[2])
    assert log.train.column("loss_disp")[:2] == [20.5, 0.5] and math.isnan(log.train.column("loss_disp")[2])
    assert log.train.column("Seconds") == [1.25, 3.25, 5.5]  # over midnight of New Year's Eve
    assert log.test.columns == ["NumIters", "Seconds", "LearningRate", "epe", "loss"]
    assert log.test.column("NumIters") == [0, 20]
    assert log.test.column("epe") == [12.5, 2.25] and log.test.column("loss") == [25, 2]
    assert math.isnan(log.test.column("LearningRate")[0]) and log.test.column("LearningRate")[1] == 5e-5


def test_parse_log_without_glog_prefix(tmp_path):
    path = tmp_path / "plain.log"
    path.write_text("Iteration 5 (1 iter/s, 5s/5 iters), loss = 2\n    Train net output #0: l = 2 (* 1 = 2 loss)\n"
                    "Iteration 5, lr = 0.01\n")
    log = parse_log(path)
    (row,) = log.train.rows
    assert math.isnan(row.pop("Seconds")) and row == {"NumIters": 5, "LearningRate": 0.01, "loss": 2.0, "l": 2.0}


def test_parse_log_refuses_a_file_without_training_lines(tmp_path):
    path = tmp_path / "other.log"
    path.write_text("hello\nworld\n")
    with pytest.raises(ValueError, match="other.log: no Caffe training lines"):
        parse_log(path)


def test_csv_and_plot(log_file, tmp_path):
    log = parse_log(log_file)
    path = write_csv(log.train, tmp_path / "t.csv")
    rows = list(csv.reader(path.open()))
    assert rows[0] == log.train.columns
    assert rows[1] == ["0", "1.25", "0.0001", "30.25", "20.5", "40.0"]
    assert rows[3][3] == "" and rows[3][4] == ""  # NaN loss, outputs not printed
    png = plot_log(log, tmp_path / "t.png", title="train.log")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_log_command(log_file, tmp_path, capsys):
    assert main(["plot-log", str(log_file)]) == 0
    out = capsys.readouterr().out
    assert f"{tmp_path / 'train.train.csv'}: 3 rows" in out and f"{tmp_path / 'train.png'}" in out
    assert (tmp_path / "train.test.csv").read_text().splitlines()[0] == "NumIters,Seconds,LearningRate,epe,loss"
    assert main(["plot-log", str(log_file), "--out", str(tmp_path / "curves"), "--no-plot"]) == 0
    assert (tmp_path / "curves.train.csv").exists() and not (tmp_path / "curves.png").exists()
    assert main(["plot-log", str(tmp_path / "none.log")]) == 1
    assert "none.log: no such log file" in capsys.readouterr().err
    assert main(["plot-log", str(log_file), "--out", str(tmp_path / "missing" / "x")]) == 1
    assert "no such directory" in capsys.readouterr().err
