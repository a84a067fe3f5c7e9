"""Argument checks of the operators for the backends written in Python (fake
tensors and the reference CUDA kernels). They raise the same exception types,
with the same wording, as the C++ checks in ``csrc/checks.h``."""
from __future__ import annotations

import torch

FLOATING = (torch.float32, torch.float64)


def shape_str(t: torch.Tensor) -> str:
    return "[" + ", ".join(str(s) for s in t.shape) + "]"


def check_nchw(op: str, name: str, t: torch.Tensor) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a tensor, got {type(t).__name__}")
    if t.dim() != 4:
        raise ValueError(f"{op}: {name} must be a 4-D (N, C, H, W) tensor, got shape {shape_str(t)}")


def check_floating(op: str, name: str, t: torch.Tensor) -> None:
    if t.dtype not in FLOATING:
        raise TypeError(f"{op}: {name} must be float32 or float64, got {t.dtype} (shape {shape_str(t)})")


def check_same_kind(op: str, ref_name: str, ref: torch.Tensor, name: str, other: torch.Tensor) -> None:
    if other.dtype != ref.dtype:
        raise TypeError(f"{op}: {name} has dtype {other.dtype} but {ref_name} has dtype {ref.dtype}")
    if other.device != ref.device:
        raise ValueError(f"{op}: {name} is on device {other.device} but {ref_name} is on device {ref.device}")
