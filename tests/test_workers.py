"""Worker processes (msfnet_caffe.runtime.workers): a worker that fails at import, raises or dies ends the job with one
error carrying its own error, within seconds; workers import the package their owner runs, whatever the current
directory holds; the data loaders' workers report the same way."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from subprocess_helpers import default_signals, wait_until_gone

from msfnet_caffe.data.synthetic import generate
from msfnet_caffe.runtime.workers import Deferred, WorkerError, parallel_map

REPO = Path(__file__).resolve().parent.parent

# A module that imports in the test process but not in a worker (as the source tree's package without a built
# extension, imported by a worker instead of the installed one).
BROKEN_IN_WORKERS = '''
import multiprocessing

from msfnet_caffe.data.datasets import SyntheticStereo

if multiprocessing.parent_process() is not None:
    raise ImportError("cannot import name '_C' from partially initialized module (simulated)")


def double(value):
    return 2 * value


class SyntheticHere(SyntheticStereo):
    pass
'''

JOBS = '''
import os


def fail(value):
    raise KeyError(f"no sample {value}")


def die(value):
    os._exit(3)
'''


@pytest.fixture
def modules(tmp_path, monkeypatch):
    (tmp_path / "broken_in_workers.py").write_text(BROKEN_IN_WORKERS)
    (tmp_path / "worker_jobs.py").write_text(JOBS)
    monkeypatch.syspath_prepend(str(tmp_path))  # the workers get this process's sys.path
    return tmp_path


def test_a_worker_that_fails_at_import_ends_the_job_with_its_error(modules):
    start = time.monotonic()
    with pytest.raises(WorkerError) as info:
        list(parallel_map(("broken_in_workers", "double"), range(8), processes=2, job="doubling"))
    assert time.monotonic() - start < 30
    message = str(info.value)
    assert message.startswith("doubling: loading broken_in_workers.double failed in worker process ")
    assert "ImportError: cannot import name '_C' from partially initialized module (simulated)" in message
    assert "\n" not in message and "broken_in_workers.py" in info.value.worker_traceback  # the worker's own


def test_a_worker_s_error_is_raised_as_it_was_raised_and_a_dead_worker_is_reported(modules):
    assert list(parallel_map(("broken_in_workers", "double"), range(5), processes=1, job="here")) == [0, 2, 4, 6, 8]
    with pytest.raises(KeyError, match="no sample 0"):
        list(parallel_map(("worker_jobs", "fail"), range(4), processes=2, job="failing"))
    with pytest.raises(WorkerError, match=r"^dying: a worker process died without reporting an error"):
        list(parallel_map(("worker_jobs", "die"), range(4), processes=2, job="dying"))


def test_deferred_objects_resolve_where_they_are_used():
    deferred = Deferred("os.path", "join", "a")
    assert deferred("b") == "a/b" and repr(deferred) == "Deferred(os.path.join)"
    listing = Deferred.of_object([10, 20, 30])
    assert (listing[1], len(listing)) == (20, 3)
    with pytest.raises(WorkerError, match=r"^loading no_such_module\.f failed in worker process \d+: "
                                          r"ModuleNotFoundError: No module named 'no_such_module'$") as info:
        Deferred("no_such_module", "f")()
    assert info.value.worker_traceback.startswith("Traceback (most recent call last)")


def test_a_data_loader_worker_that_fails_at_import_ends_training_with_its_error(modules, tmp_path):
    import broken_in_workers

    from msfnet_caffe.data.stream import StereoBatches

    generate(tmp_path / "synthetic", train=3, test=1, height=16, width=32, seed=1, workers=1)
    batches = StereoBatches(broken_in_workers.SyntheticHere(str(tmp_path / "synthetic")), 2, num_workers=2,
                            name="StereoData 'data'")
    start = time.monotonic()
    try:
        with pytest.raises(WorkerError) as info:
            batches.next()
    finally:
        batches.close()
    assert time.monotonic() - start < 30
    message = str(info.value)
    assert message.startswith("StereoData 'data': ")
    assert "ImportError: cannot import name '_C' from partially initialized module (simulated)" in message


def test_workers_import_the_owner_s_package_not_the_one_in_the_current_directory(tmp_path):
    # The current directory holds a source tree whose package imports but breaks deeper (no built extension);
    # the owner runs the real package, as the installed `msfnet-caffe` command does from a checkout.
    fake = tmp_path / "checkout"
    (fake / "msfnet_caffe" / "data").mkdir(parents=True)
    (fake / "msfnet_caffe" / "__init__.py").write_text("")
    (fake / "msfnet_caffe" / "data" / "__init__.py").write_text("raise ImportError('the checkout has no _C')\n")
    script = tmp_path / "bin" / "owner.py"
    script.parent.mkdir()
    script.write_text(textwrap.dedent(f"""
        import os, sys
        sys.path.insert(1, {str(REPO)!r})  # the package this process runs (after the script's own folder)
        import msfnet_caffe
        from msfnet_caffe.runtime.workers import parallel_map
        assert os.path.dirname(msfnet_caffe.__file__) == {str(REPO / "msfnet_caffe")!r}, msfnet_caffe.__file__
        if __name__ == "__main__":
            pids = [os.getpid()] * 4
            print(list(parallel_map(("msfnet_caffe.runtime.workers", "_alive"), pids, processes=2, job="probe")))
    """))
    result = subprocess.run([sys.executable, str(script)], cwd=fake, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[True, True, True, True]"


def test_an_owner_that_exits_with_a_data_loader_open_does_not_wait_for_its_workers(tmp_path):
    # An error that ends a run before the loader's close() leaves the workers running at interpreter exit, where
    # multiprocessing stops daemonic children with SIGTERM (which the workers ignore) and joins them.
    generate(tmp_path / "synthetic", train=3, test=1, height=16, width=32, seed=1, workers=1)
    script = tmp_path / "owner.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        from msfnet_caffe.data.datasets import SyntheticStereo
        from msfnet_caffe.data.stream import StereoBatches

        if __name__ == "__main__":
            batches = StereoBatches(SyntheticStereo({str(tmp_path / "synthetic")!r}), 1, num_workers=2)
            batches.next()
            batches.cycle = batches  # only the collector at exit would free it
            print(*(worker.pid for worker in batches._iterator._workers), flush=True)
            sys.exit(3)
    """))
    start = time.monotonic()
    result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120, preexec_fn=default_signals)
    assert result.returncode == 3, result.stderr
    assert time.monotonic() - start < 60
    workers = {int(pid) for pid in result.stdout.split()}
    assert len(workers) == 2
    assert not wait_until_gone(workers, timeout=5)
