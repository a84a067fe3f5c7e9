"""Files that appear whole or not at all (msfnet_caffe.files.atomic): a group of files is renamed into place only
once every one is written, the one marked last after the others; a failed write leaves none of the group."""
from __future__ import annotations

import errno
import hashlib
import os

import pytest

from msfnet_caffe.files.atomic import FileGroup, file_record, temporary_files


def test_a_group_appears_once_all_its_files_are_written_the_last_one_last(tmp_path, monkeypatch):
    renamed = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda source, target: (renamed.append(os.path.basename(target)),
                                                               real_replace(source, target)))
    with FileGroup() as files:
        state = files.add(tmp_path / "a.solverstate", b"state", rename_last=True)
        model = files.add(tmp_path / "a.caffemodel", [b"wei", b"ghts"])
        files.add(tmp_path / "a.resume.json", b"{}")
        assert sorted(os.listdir(tmp_path)) == sorted(path.name for path in temporary_files(tmp_path / "a.*"))
        assert not (tmp_path / "a.caffemodel").exists()
    assert renamed == ["a.caffemodel", "a.resume.json", "a.solverstate"]
    assert (tmp_path / "a.caffemodel").read_bytes() == b"weights"
    assert (model.size, model.sha256) == (7, hashlib.sha256(b"weights").hexdigest())
    assert file_record(tmp_path / "a.solverstate") == state
    assert temporary_files(tmp_path / "a.*") == []


def test_a_failed_write_leaves_no_file_of_the_group_and_names_its_file(tmp_path):
    (tmp_path / "a.caffemodel").write_bytes(b"earlier")

    def chunks():
        yield b"part"
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as info:
        with FileGroup() as files:
            files.add(tmp_path / "a.caffemodel", b"new weights")
            files.add(tmp_path / "a.solverstate", chunks())
    assert (info.value.errno, info.value.filename) == (errno.ENOSPC, str(tmp_path / "a.solverstate"))
    assert sorted(os.listdir(tmp_path)) == ["a.caffemodel"]
    assert (tmp_path / "a.caffemodel").read_bytes() == b"earlier"


def test_an_error_in_the_block_discards_what_was_written(tmp_path):
    with pytest.raises(KeyError):
        with FileGroup() as files:
            files.add(tmp_path / "a.caffemodel", b"weights")
            raise KeyError("later")
    assert os.listdir(tmp_path) == []
