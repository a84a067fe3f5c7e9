"""Out of memory during the work is one line, whichever allocator is in use: a real ``msfnet-caffe infer`` under
an address-space limit (RLIMIT_AS, as ``prlimit --as``) on a 3000 x 4000 pair, with the project's caching
allocator and with torch's default one; and the recognition of the allocators' messages."""
from __future__ import annotations

import resource
import subprocess
import sys

import cv2
import numpy as np
import pytest
from subprocess_helpers import default_signals

from msfnet_caffe.errors import OutOfMemoryError, allocation_failure

# A deploy net whose first layer's top is 64 channels at full resolution: 3.1 GB for a 3000 x 4000 pair.
WIDE = """name: "wide"
layer { name: "left" type: "Input" top: "left" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
layer { name: "right" type: "Input" top: "right" input_param { shape { dim: 1 dim: 3 dim: 64 dim: 64 } } }
layer { name: "wide" type: "Convolution" bottom: "left" top: "features"
        convolution_param { num_output: 64 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.01 } } }
layer { name: "disp" type: "Convolution" bottom: "features" top: "disp"
        convolution_param { num_output: 1 kernel_size: 3 pad: 1 weight_filler { type: "gaussian" std: 0.01 } } }
layer { name: "ignore" type: "Silence" bottom: "right" }
"""
LIMIT = 3 * 2 ** 30  # the address space: torch and the images fit, the wide layer's 3.1 GB top does not


@pytest.fixture(scope="module")
def large_pair(tmp_path_factory):
    folder = tmp_path_factory.mktemp("large")
    image = np.random.default_rng(0).integers(0, 256, (3000, 4000, 3), dtype=np.uint8)
    for name in ("left.png", "right.png"):
        cv2.imwrite(str(folder / name), image)
    (folder / "wide.prototxt").write_text(WIDE)
    return folder


@pytest.mark.parametrize("allocator", ["cache", "default"])
def test_an_allocation_that_fails_in_a_layer_is_one_line(large_pair, tmp_path, allocator):
    def limited():
        default_signals()
        resource.setrlimit(resource.RLIMIT_AS, (LIMIT, LIMIT))

    command = [sys.executable, "-m", "msfnet_caffe", "infer", "--model", str(large_pair / "wide.prototxt"),
               "--weights", str(tmp_path / "w.caffemodel"), str(large_pair / "left.png"),
               str(large_pair / "right.png"), "--out", str(tmp_path / "out")]
    from msfnet_caffe.net import Net
    from msfnet_caffe.net_io import save

    save(Net(WIDE, "TEST", seed=0), tmp_path / "w.caffemodel")
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, preexec_fn=limited,
                            env={"MSFNET_CAFFE_MALLOC": allocator, "OMP_NUM_THREADS": "1",
                                 # The failure in the layer is what is tested: the check before the work, which
                                 # would stop a pair too large for the machine's free memory, is off.
                                 "MSFNET_CAFFE_MEMORY_CHECK": "off",
                                 **{k: v for k, v in __import__("os").environ.items() if k != "MSFNET_CAFFE_MALLOC"}})
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("msfnet-caffe: error: out of memory in layer 'wide' (Convolution) at input "
                           "1×3×3008×4032: needed "), line
    assert "run it on smaller inputs, or where more memory is free" in line


def test_the_allocators_messages_are_recognised():
    default = RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: not enough memory: you "
                           "tried to allocate 3104440320 bytes.")
    cached = RuntimeError("msfnet_caffe caching CPU allocator: cannot map 1577058304 bytes (Cannot allocate memory)")
    cuda = RuntimeError("CUDA out of memory. Tried to allocate 1.20 GiB")
    assert [allocation_failure(e) for e in (default, cached, cuda, MemoryError())] == [3104440320, 1577058304, 0, 0]
    assert allocation_failure(RuntimeError("shape mismatch")) is None
    assert allocation_failure(KeyError("not enough memory")) is None
    assert allocation_failure(OutOfMemoryError("out of memory in layer 'x'")) is None  # already one line
