"""Particle sampling of simple shapes: lattices in boxes and one-layer box walls."""

from __future__ import annotations

from typing import Sequence

import torch

from ._checks import check_positive


def lattice(lower: Sequence[float], upper: Sequence[float], spacing: float, *, dtype=torch.float64, device=None):
    """Cell-centred square/cubic lattice filling the box ``[lower, upper]``: ``[N, d]``.

    Points sit at ``lower + spacing * (k + 1/2)`` for every ``k`` with the point inside the box,
    so a box of side ``n * spacing`` holds exactly ``n`` points per axis and tiles seamlessly
    with its neighbours (the sampling an SPH fluid block needs).
    """
    spacing = check_positive("spacing", spacing)
    if len(lower) != len(upper) or len(lower) not in (2, 3):
        raise ValueError(f"lower and upper must both have 2 or 3 entries, got {list(lower)} and {list(upper)}")
    axes = []
    for lo, hi in zip(lower, upper):
        if hi < lo:
            raise ValueError(f"upper {list(upper)} must not be below lower {list(lower)}")
        count = int(round((hi - lo) / spacing + 1e-9))
        count = count if lo + spacing * (count - 0.5) <= hi + 1e-9 * spacing else count - 1
        axes.append(lo + spacing * (torch.arange(max(count, 0), dtype=dtype, device=device) + 0.5))
    if any(a.numel() == 0 for a in axes):
        return torch.empty((0, len(lower)), dtype=dtype, device=device)
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(lower))
