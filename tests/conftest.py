"""Shared fixtures of the tests."""
from __future__ import annotations

import os

import pytest
import torch

import msfnet_caffe.ops as ops

ISA_ENV = "MSFNET_CAFFE_CPU_ISA"


def supported_isas() -> list[str]:
    """The kernel variants (instruction sets) this CPU can run; generic always."""
    previous = os.environ.get(ISA_ENV)
    found = []
    try:
        for isa in ("generic", "avx2", "avx512"):
            os.environ[ISA_ENV] = isa
            if ops.cpu_isa() == isa:
                found.append(isa)
    finally:
        if previous is None:
            os.environ.pop(ISA_ENV, None)
        else:
            os.environ[ISA_ENV] = previous
    return found


SUPPORTED_ISAS = supported_isas()


@pytest.fixture(params=SUPPORTED_ISAS)
def isa(request, monkeypatch):
    """Runs the test once per kernel variant the CPU supports."""
    monkeypatch.setenv(ISA_ENV, request.param)
    assert ops.cpu_isa() == request.param
    return request.param


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(20181114)


@pytest.fixture
def threads():
    """Restores torch's thread count after a test that changes it."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny nets on one thread, for a whole module: on a busy 2-core machine OpenMP's second thread only adds
    contention (calls up to 50x slower). The thread count is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
