"""Input checks shared by the public functions.

Every check raises ``ValueError`` with a message that names the argument, what was wrong and
how to fix it. ``assert`` is never used for user input.
"""

from __future__ import annotations

import math
from typing import Iterable, Optional

import torch


def check_choice(kind: str, name: str, valid: Iterable[str]) -> None:
    """Raise if ``name`` is not one of ``valid`` (a registry lookup)."""
    valid = sorted(valid)
    if name not in valid:
        plural = kind[:-1] + "ies" if kind.endswith("y") else kind + "s"
        raise ValueError(f"unknown {kind} {name!r}; valid {plural} are: {', '.join(map(repr, valid))}")


def check_number(name: str, value) -> float:
    """``value`` as a float; a one-line error naming ``name`` unless it is a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def check_positive(name: str, value: float) -> float:
    """Raise unless ``value`` is a finite number > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def check_dim(dim: int, what: str = "dimension") -> int:
    """Raise unless ``dim`` is 2 or 3 (``what`` names it in the message)."""
    if dim not in (2, 3):
        raise ValueError(f"{what} must be 2 or 3, got {dim!r}")
    return int(dim)


def check_positions(pos: torch.Tensor, name: str = "pos") -> torch.Tensor:
    """Positions must be a floating tensor ``[N, d]`` with d in {2, 3} and finite entries."""
    if not isinstance(pos, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape [N, d], got {type(pos).__name__}")
    if pos.dim() != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(
            f"{name} must have shape [N, d] with d = 2 or 3, got {tuple(pos.shape)}; "
            "reshape a single point to [1, d]"
        )
    if not pos.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor (float32 or float64), got {pos.dtype}")
    if pos.numel() and not bool(torch.isfinite(pos).all()):
        bad = (~torch.isfinite(pos)).any(dim=1).nonzero()[:5, 0].tolist()
        raise ValueError(f"{name} contains NaN or Inf (first rows: {bad}); remove or fix those particles")
    return pos


def check_field(t: torch.Tensor, name: str, n: int, trailing: tuple = ()) -> torch.Tensor:
    """A per-particle field with leading size ``n`` and the given trailing shape."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    want = (n, *trailing)
    if tuple(t.shape) != want:
        raise ValueError(f"{name} must have shape {list(want)}, got {list(t.shape)}")
    return t


def check_batch(batch: Optional[torch.Tensor], n: int, device: torch.device) -> Optional[torch.Tensor]:
    """A PyG-style batch vector: integer ``[N]``, sorted, non-negative, on the positions' device."""
    if batch is None:
        return None
    if not isinstance(batch, torch.Tensor):
        raise ValueError(f"batch must be a torch.Tensor of shape [N], got {type(batch).__name__}")
    if batch.dim() != 1 or batch.shape[0] != n:
        raise ValueError(f"batch must have shape [{n}] (one scene index per particle), got {list(batch.shape)}")
    if batch.dtype.is_floating_point or batch.dtype == torch.bool:
        raise ValueError(f"batch must be an integer tensor, got {batch.dtype}")
    if batch.device != device:
        raise ValueError(f"batch is on {batch.device} but pos is on {device}; move both to one device")
    if n:
        if int(batch[0]) < 0:
            raise ValueError("batch must hold scene indices >= 0")
        if n > 1 and not bool((batch[1:] >= batch[:-1]).all()):
            raise ValueError(
                "batch must be sorted (particles of one scene contiguous, scenes in order); "
                "sort the particles with torch.argsort(batch, stable=True)"
            )
    return batch.long()


def check_device(device) -> "torch.device":
    """A torch device this machine has, or a one-line error naming the ones it has."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"unknown device {device!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but this torch has no CUDA device; use the cpu device (--device cpu)")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {device!r} asked for, but there are {torch.cuda.device_count()} CUDA devices")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r} is not supported; use cpu or cuda")
    return dev


def parameter_value(x) -> float:
    """A :func:`parameter`'s number (a tensor that requires grad, detached)."""
    return float(x.detach()) if hasattr(x, "detach") else float(x)


def parameter(name: str, value):
    """A force's scalar parameter: a tensor that requires grad is kept as it is (autograd then
    reaches it: docs/gradients.md), after the same check of its value; anything else is
    :func:`check_number`'s float."""
    import torch

    if isinstance(value, torch.Tensor) and value.requires_grad:
        if value.numel() != 1:
            raise ValueError(f"{name} must be a single number, got a tensor of shape {list(value.shape)}")
        check_number(name, float(value.detach()))
        return value.reshape(())
    return check_number(name, value)

