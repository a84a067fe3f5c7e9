"""One training run per snapshot prefix (msfnet_caffe.solver.snapshot_lock), within one process; the runs of
separate processes are tests/test_train_faults.py's."""
from __future__ import annotations

import logging
import os

import pytest

from msfnet_caffe.solver import SnapshotPrefixInUse, SnapshotPrefixLock, remove_stale_temporaries


def test_a_held_prefix_is_refused_naming_its_holder_and_free_once_released(tmp_path):
    prefix = str(tmp_path / "run")
    with SnapshotPrefixLock(prefix) as first:
        assert first.held
        with pytest.raises(SnapshotPrefixInUse) as info:
            SnapshotPrefixLock(prefix).acquire()
        assert f"another training run writes snapshot prefix '{prefix}' (pid {os.getpid()} on " in str(info.value)
        assert str(info.value).startswith(f"{prefix}.lock: ")
        with SnapshotPrefixLock(str(tmp_path / "other")):  # another prefix is free
            pass
    with SnapshotPrefixLock(prefix) as again:
        assert again.held


def test_a_folder_without_write_access_is_not_guarded_and_says_so(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="msfnet_caffe"):
        lock = SnapshotPrefixLock(str(tmp_path / "missing" / "run")).acquire()
    assert not lock.held
    assert "this run does not guard snapshot prefix" in caplog.text


def test_only_the_prefix_s_temporary_files_are_removed(tmp_path):
    names = [".run_iter_4.caffemodel.abc.tmp", ".run_iter_10.solverstate.d_e.tmp", ".runner_iter_4.caffemodel.x.tmp",
             ".run_iter_4.caffemodel", "run_iter_4.caffemodel"]
    for name in names:
        (tmp_path / name).write_bytes(b"x")
    removed = remove_stale_temporaries(str(tmp_path / "run"))
    assert sorted(path.name for path in removed) == [".run_iter_10.solverstate.d_e.tmp",
                                                     ".run_iter_4.caffemodel.abc.tmp"]
    assert sorted(os.listdir(tmp_path)) == [".run_iter_4.caffemodel", ".runner_iter_4.caffemodel.x.tmp",
                                            "run_iter_4.caffemodel"]
