"""``--gpu``: the one device option of ``train``, ``test`` and ``infer`` (caffe's ``-gpu`` flag).

:func:`select_device` reads it: None (the option not given) → the caller's default (the solver's ``solver_mode:
GPU`` / ``device_id`` for ``train``, see :func:`msfnet_caffe.solver.select_device`; else the CPU); ``cpu``;
``all`` (every CUDA device); ``N`` or ``N,M`` (CUDA device ids). One process runs on one device: several ids
(or ``all`` with several devices) need one process per device, which only training has (launched by torchrun).
Every problem is a :class:`DeviceError`.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from msfnet_caffe.errors import UsageError

if TYPE_CHECKING:
    from msfnet_caffe.solver.distributed import LaunchEnvironment

__all__ = ["DeviceError", "select_device"]


class DeviceError(UsageError):
    """A device that cannot be used: not CUDA-capable here, an unknown id, a list that does not fit."""


def select_device(gpu: str | None, *, default: tuple[str, Sequence[int]] | None = None,
                  launch: LaunchEnvironment | None = None, task: str = "training") -> torch.device:
    """The device ``--gpu`` names (see the module docstring).

    ``default``: what None means, as ``(origin, ids)`` (``origin`` names the setting in error messages, e.g. the
    solver file's ``solver_mode`` line); None: the CPU. Under torchrun (``launch``: this process's
    :class:`~msfnet_caffe.solver.distributed.LaunchEnvironment`), rank ``local_rank`` of the node uses
    ``cuda:local_rank`` for ``all`` and for the default, and entry ``local_rank`` of an id list, which must then
    hold one id per local rank. ``task`` (``training``, ``testing``, ...) words the error for several devices."""
    if gpu is None:
        if default is None:
            return torch.device("cpu")
        origin, ids = default[0], list(default[1]) if launch is None else [launch.local_rank]
    elif gpu.strip().lower() == "cpu":
        return torch.device("cpu")
    elif gpu.strip().lower() == "all":
        origin = "--gpu all"
        if launch is not None:
            ids = [launch.local_rank]
        else:
            ids = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    else:
        origin = f"--gpu {gpu}"
        try:
            ids = [int(part) for part in gpu.split(",")]
        except ValueError:
            raise DeviceError(f"{origin}: expected 'cpu', 'all' or device ids such as '0' or '0,1'") from None
        if launch is not None:
            if len(ids) != launch.local_world_size:
                raise DeviceError(f"{origin}: under torchrun each of the {launch.local_world_size} processes of "
                                  f"this node takes one id of the list, which has {len(ids)}")
            ids = [ids[launch.local_rank]]
    if not torch.cuda.is_available():
        raise DeviceError(f"{origin} asks for CUDA, but CUDA is not available (torch {torch.__version__}, "
                          f"{'built without CUDA' if torch.version.cuda is None else 'no CUDA device visible'}); "
                          f"use --gpu cpu")
    if len(ids) != 1:
        if task == "training":
            raise DeviceError(f"{origin}: training on {len(ids)} GPUs in one process is not implemented: data "
                              f"parallelism runs one process per GPU, launched by torchrun (torchrun "
                              f"--nproc_per_node {len(ids)} -m msfnet_caffe train ... --gpu {gpu or 'all'})")
        raise DeviceError(f"{origin}: {task} runs on one device; give one CUDA device id")
    if not 0 <= ids[0] < torch.cuda.device_count():
        raise DeviceError(f"{origin}: there is no CUDA device {ids[0]} ({torch.cuda.device_count()} visible)")
    return torch.device("cuda", ids[0])
