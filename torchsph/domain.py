"""The simulation box: bounds and periodic axes, as one value shared by every operator."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch


@dataclass(frozen=True)
class Domain:
    """An axis-aligned box with optionally periodic axes.

    Args:
        lower: lower corner, one entry per axis (metres).
        upper: upper corner, one entry per axis; must exceed ``lower``.
        periodic: per-axis periodicity (default: no periodic axis). Particles are wrapped
            into ``[lower, upper)`` on periodic axes, and pair vectors take the minimum image.

    Example:
        >>> d = Domain(lower=[0, 0], upper=[1, 1], periodic=[True, False])
        >>> d.displacement(torch.tensor([[0.95, 0.5]]), torch.tensor([[0.05, 0.5]]))
        tensor([[-0.1000,  0.0000]])
    """

    lower: Sequence[float]
    upper: Sequence[float]
    periodic: Sequence[bool] = field(default=None)

    def __post_init__(self):
        lower = tuple(float(x) for x in self.lower)
        upper = tuple(float(x) for x in self.upper)
        if len(lower) not in (2, 3) or len(upper) != len(lower):
            raise ValueError(
                f"Domain lower and upper must both have 2 or 3 entries, got {len(lower)} and {len(upper)}"
            )
        if not all(u > lo for lo, u in zip(lower, upper)):
            raise ValueError(f"Domain upper {upper} must exceed lower {lower} on every axis")
        if not all(abs(x) < float("inf") for x in lower + upper):
            raise ValueError("Domain bounds must be finite")
        periodic = (False,) * len(lower) if self.periodic is None else tuple(bool(p) for p in self.periodic)
        if len(periodic) != len(lower):
            raise ValueError(f"Domain periodic must have {len(lower)} entries, got {len(periodic)}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "periodic", periodic)

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def size(self) -> tuple:
        """Edge lengths ``upper - lower``."""
        return tuple(u - lo for lo, u in zip(self.lower, self.upper))

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    def _tensors(self, like: torch.Tensor):
        lower = torch.tensor(self.lower, dtype=like.dtype, device=like.device)
        size = torch.tensor(self.size, dtype=like.dtype, device=like.device)
        mask = torch.tensor(self.periodic, dtype=torch.bool, device=like.device)
        return lower, size, mask

    def displacement(self, x_i: torch.Tensor, x_j: torch.Tensor) -> torch.Tensor:
        """``x_i - x_j`` with the minimum image on periodic axes; shapes ``[..., d]``."""
        r = x_i - x_j
        if not self.any_periodic:
            return r
        _, size, mask = self._tensors(r)
        return torch.where(mask, r - size * torch.round(r / size), r)

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """Map positions into ``[lower, upper)`` on periodic axes (others unchanged)."""
        if not self.any_periodic:
            return x
        lower, size, mask = self._tensors(x)
        wrapped = lower + torch.remainder(x - lower, size)
        # remainder can round up to exactly `size` for tiny negative offsets
        wrapped = torch.where(wrapped >= lower + size, wrapped - size, wrapped)
        return torch.where(mask, wrapped, x)

    def outside(self, x: torch.Tensor) -> torch.Tensor:
        """Boolean ``[N]``: particles outside the box on a non-periodic axis."""
        like = dict(dtype=x.dtype, device=x.device)
        return outside_box(x, torch.tensor(self.lower, **like), torch.tensor(self.upper, **like), self.periodic)


def outside_box(x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, periodic: Sequence[bool]) -> torch.Tensor:
    """Boolean ``[N]``: points ``x [N, d]`` below ``lower`` or above ``upper`` (``[d]`` or per point
    ``[N, d]``) on an axis that is not periodic."""
    out = (x < lower) | (x > upper)
    if any(periodic):
        out = out & ~torch.tensor(tuple(periodic), dtype=torch.bool, device=x.device)
    return out.any(dim=-1)


def cell_centred_nodes(lower: Sequence[float], steps: Sequence[float], counts: Sequence[int], *,
                       dtype=torch.float64, device=None) -> torch.Tensor:
    """The cell-centred lattice of a box: node ``k`` at ``lower + steps * (k + 1/2)`` per axis,
    ``counts`` nodes per axis, row-major ``[prod(counts), d]`` (the scenes' fluid lattice and
    the remeshing lattice)."""
    axes = [lo + s * (torch.arange(int(n), dtype=dtype, device=device) + 0.5) for lo, s, n in zip(lower, steps, counts)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(axes))
