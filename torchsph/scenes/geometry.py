"""Particle sampling of simple shapes: lattices in boxes and one-layer box walls."""

from __future__ import annotations

from typing import Sequence

import torch

from .._checks import check_positive
from ..domain import cell_centred_nodes


def lattice(lower: Sequence[float], upper: Sequence[float], spacing: float, *, dtype=torch.float64, device=None):
    """Cell-centred square/cubic lattice filling the box ``[lower, upper]``: ``[N, d]``.

    Points sit at ``lower + spacing * (k + 1/2)`` for every ``k`` with the point inside the box,
    so a box of side ``n * spacing`` holds exactly ``n`` points per axis and tiles seamlessly
    with its neighbours (the sampling an SPH fluid block needs).
    """
    spacing = check_positive("spacing", spacing)
    if len(lower) != len(upper) or len(lower) not in (2, 3):
        raise ValueError(f"lower and upper must both have 2 or 3 entries, got {list(lower)} and {list(upper)}")
    counts = []
    for lo, hi in zip(lower, upper):
        if hi < lo:
            raise ValueError(f"upper {list(upper)} must not be below lower {list(lower)}")
        count = int(round((hi - lo) / spacing + 1e-9))
        counts.append(max(count if lo + spacing * (count - 0.5) <= hi + 1e-9 * spacing else count - 1, 0))
    if any(c == 0 for c in counts):
        return torch.empty((0, len(lower)), dtype=dtype, device=device)
    return cell_centred_nodes(lower, [spacing] * len(lower), counts, dtype=dtype, device=device)


def box_walls(lower: Sequence[float], upper: Sequence[float], spacing: float, *, open_faces=(), dtype=torch.float64):
    """One layer of boundary particles on the faces of the box ``[lower, upper]``: ``[M, d]``.

    Each face is a grid of ``round(L / spacing) + 1`` points per direction (edges and corners
    appear once). ``open_faces`` lists faces to leave out as ``(axis, side)`` with side 0 for
    the lower and 1 for the upper face, e.g. ``[(1, 1)]`` for an open top with y up. The
    resulting sampling is irregular at edges and corners; the boundary volumes of Akinci et
    al. (2012) account for that.
    """
    spacing = check_positive("spacing", spacing)
    d = len(lower)
    counts = [max(1, int(round((hi - lo) / spacing))) for lo, hi in zip(lower, upper)]
    keys = []
    for axis in range(d):
        for side in (0, 1):
            if (axis, side) in set(map(tuple, open_faces)):
                continue
            ranges = [torch.arange(c + 1) for c in counts]
            ranges[axis] = torch.tensor([0 if side == 0 else counts[axis]])
            grid = torch.stack(torch.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, d)
            keys.append(grid)
    if not keys:
        return torch.empty((0, d), dtype=dtype)
    idx = torch.unique(torch.cat(keys), dim=0)
    lo = torch.tensor(lower, dtype=dtype)
    step = torch.tensor([(hi - l0) / c for l0, hi, c in zip(lower, upper, counts)], dtype=dtype)
    return lo + idx.to(dtype) * step


def block(origin: Sequence[float], counts: Sequence[int], spacing: float, *, dtype=torch.float64):
    """A lattice block of ``counts`` points per axis at ``origin + spacing * k``: ``[N, d]``."""
    spacing = check_positive("spacing", spacing)
    axes = [origin[a] + spacing * torch.arange(int(c), dtype=dtype) for a, c in enumerate(counts)]
    if any(int(c) <= 0 for c in counts):
        return torch.empty((0, len(counts)), dtype=dtype)
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(counts))


def lattice_kernel_sum(kernel) -> float:
    """``sum_j W(|x_i - x_j|)`` over an infinite square/cubic lattice of spacing ``kernel.h``
    (incl. j = i): the mass ``rho0 / sum`` makes a lattice interior exactly ``rho0``."""
    k = int(kernel.support / kernel.h) + 1
    axes = [torch.arange(-k, k + 1, dtype=torch.float64) * kernel.h] * kernel.dim
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, kernel.dim)
    return float(kernel.W(x.norm(dim=1)).sum())


def rest_wall_gap(kernel, lo: float = 1.0, hi: float = 1.4) -> float:
    """The fluid-to-wall gap (in spacings) at which the first fluid layer beside a flat one-layer
    wall (Akinci volumes) has exactly the interior lattice density; found by bisection.

    About 1.113 in 2D and 1.098 in 3D for the cubic spline: the first layer starts 0.7 % too
    dense in 2D at the customary 1.1 and 7 % at 1.0.
    """
    d, h = kernel.dim, kernel.h
    reach = int(kernel.support / h) + 2
    ax = torch.arange(-reach, reach + 1, dtype=torch.float64) * h
    wall = torch.stack(torch.meshgrid(*[ax] * (d - 1), indexing="ij"), -1).reshape(-1, d - 1)
    wall = torch.cat([wall, torch.zeros(wall.shape[0], 1, dtype=torch.float64)], 1)
    volume = 1.0 / float(kernel.W(wall.norm(dim=1)).sum())
    lattice_sum = lattice_kernel_sum(kernel)
    layers = torch.arange(0, reach + 1, dtype=torch.float64) * h

    def excess(gap):
        fluid = torch.stack(torch.meshgrid(*([ax] * (d - 1) + [gap * h + layers]), indexing="ij"), -1).reshape(-1, d)
        x = torch.zeros(d, dtype=torch.float64)
        x[-1] = gap * h
        rho = float(kernel.W((fluid - x).norm(dim=1)).sum()) / lattice_sum
        return rho + volume * float(kernel.W((wall - x).norm(dim=1)).sum()) - 1.0

    if excess(lo) * excess(hi) > 0:
        raise ValueError(f"no rest-density wall gap in [{lo}, {hi}] spacings for {kernel!r}")
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)
