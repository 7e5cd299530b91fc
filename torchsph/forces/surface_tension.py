"""Surface tension and adhesion of Akinci et al. (2013), "Versatile surface tension and
adhesion for SPH fluids": a cohesion force between fluid particles, a curvature force from
particle normals, and an adhesion force towards wall particles. ``c`` below is the kernel
support (``2h``).

    n_i = c sum_j (m_j / rho_j) gradW_ij                                   (fluid j)
    a_i = -gamma sum_j K_ij [ m_j C(|x_ij|) x_ij / |x_ij| + (n_i - n_j) ],   K_ij = 2 rho0 / (rho_i + rho_j)
    a_i += -beta sum_b Psi_b A(|x_ib|) x_ib / |x_ib|                        (wall b)

    C(r) = 32 / (pi c^9) * { (c - r)^3 r^3                   c/2 < r <= c
                           { 2 (c - r)^3 r^3 - c^6 / 64      0 < r <= c/2
    A(r) = 0.007 / c^3.25 * (-4 r^2 / c + 6 r - 2 c)^(1/4)   c/2 < r <= c, else 0

The kernels carry the 3D normalisation in 2D too (as SPlisHSPlasH does), so in 2D the masses
``m_j`` and ``Psi_b`` of the cohesion and adhesion sums, per metre of depth there, are taken
over a slab ``depth_2d`` deep (default the spacing): a coefficient then means the same in 2D as
in 3D at every spacing. ``gamma`` and ``beta`` are model coefficients, to be set per scene, not
material constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from .._checks import parameter, parameter_value
from . import register_force


def cohesion_kernel(r: torch.Tensor, c: float) -> torch.Tensor:
    """Akinci et al. (2013) eq. 2: negative (repulsive) near 0, an attractive peak at ``c/2``,
    zero at and beyond ``c``."""
    k = 32.0 / (math.pi * c**9)
    base = (c - r) ** 3 * r**3
    inner = 2 * base - c**6 / 64.0
    out = torch.where(2 * r > c, base, inner)
    return torch.where((r > 0) & (r <= c), k * out, torch.zeros_like(r))


def adhesion_kernel(r: torch.Tensor, c: float) -> torch.Tensor:
    """Akinci et al. (2013) eq. 7: non-zero on ``c/2 < r <= c`` only."""
    inside = (2 * r > c) & (r <= c)
    arg = torch.where(inside, -4 * r * r / c + 6 * r - 2 * c, torch.zeros_like(r)).clamp(min=0.0)
    return torch.where(inside, 0.007 / c**3.25 * arg**0.25, torch.zeros_like(r))


def normals(ctx) -> torch.Tensor:
    """Akinci's particle normals ``n_i = c sum_{j fluid} (m_j / rho_j) gradW_ij`` ``[N, d]``: the
    gradient of the fluid's colour field, ~0 in the bulk, pointing into the fluid at its surface."""
    st = ctx.state
    inv_rho = st.fluid.to(ctx.rho.dtype) / ctx.rho
    return ctx.kernel.support * ctx.sums.grad_sum(inv_rho)


def _depth(force) -> None:
    """Check ``force.depth_2d``: None (the spacing) or a positive length."""
    d = force.depth_2d
    if d is None:
        return
    if not (isinstance(d, (int, float)) and not isinstance(d, bool) and 0 < float(d) < float("inf")):
        raise ValueError(f"{force.name} depth_2d must be a positive length (m), got {d!r}")
    object.__setattr__(force, "depth_2d", float(d))


def _mass_depth(force, ctx) -> float:
    """The depth a sender's mass is taken over: 1 in 3D; in 2D ``depth_2d``, default the spacing."""
    if ctx.state.dim != 2:
        return 1.0
    return ctx.kernel.h if force.depth_2d is None else force.depth_2d


def _coefficient(force, name: str) -> None:
    """Check a coefficient: a number >= 0, or a 0-d tensor that requires grad (kept, so that
    autograd reaches it: docs/gradients.md)."""
    value = parameter(f"{force.name} {name}", getattr(force, name))
    if not parameter_value(value) >= 0:
        raise ValueError(f"{force.name} {name} must be >= 0, got {getattr(force, name)!r}")
    object.__setattr__(force, name, value)


@register_force("surface_tension")
@dataclass(frozen=True)
class SurfaceTension:
    """Akinci et al. (2013) cohesion and curvature forces with coefficient ``gamma``.

    ``depth_2d`` (m, 2D only): the depth over which a 2D particle's mass, in kg per metre, is
    taken in the cohesion term, whose kernel carries the 3D normalisation. The default (None)
    is the particle spacing, a slab one spacing deep: then ``gamma`` means the same in 2D as in
    3D and does not change with the spacing. ``depth_2d = 1`` takes the mass as it is, as
    SPlisHSPlasH does in 2D, and the cohesion then pulls with ``1 / h`` times its 3D
    acceleration. The curvature term has no mass in it and needs no such factor.
    """

    gamma: float  # or a 0-d tensor that requires grad
    depth_2d: Optional[float] = None

    def __post_init__(self):
        _coefficient(self, "gamma")
        _depth(self)

    def acceleration(self, ctx) -> torch.Tensor:
        st, nb = ctx.state, ctx.nbrs
        n = normals(ctx)
        fl = st.fluid.to(st.pos.dtype).index_select(0, nb.j)
        r = nb.distance
        unit = nb.r_ij / r.clamp(min=1e-12 * ctx.kernel.h).unsqueeze(1)
        K = fl * 2 * ctx.rho0 / (ctx.rho.index_select(0, nb.i) + ctx.rho.index_select(0, nb.j))
        depth = _mass_depth(self, ctx)
        m_j = st.mass.index_select(0, nb.j)
        cohesion = ctx.sums.reduce((K * depth * m_j * cohesion_kernel(r, ctx.kernel.support)).unsqueeze(1)
                                   * unit)
        # the curvature term sum_j K_ij (n_i - n_j) is linear in n: -difference(K, n)
        return -self.gamma * (cohesion - ctx.sums.difference(K, n))


@register_force("adhesion")
@dataclass(frozen=True)
class Adhesion:
    """Akinci et al. (2013) adhesion of fluid to wall particles with coefficient ``beta``;
    ``depth_2d`` as for :class:`SurfaceTension` (the wall's pseudo-mass in 2D is per metre of
    depth too)."""

    beta: float  # or a 0-d tensor that requires grad
    depth_2d: Optional[float] = None

    def __post_init__(self):
        _coefficient(self, "beta")
        _depth(self)

    def acceleration(self, ctx) -> torch.Tensor:
        st, nb = ctx.state, ctx.nbrs
        wall = st.boundary.to(st.pos.dtype).index_select(0, nb.j)
        r = nb.distance
        unit = nb.r_ij / r.clamp(min=1e-12 * ctx.kernel.h).unsqueeze(1)
        w = wall * _mass_depth(self, ctx) * st.mass.index_select(0, nb.j) * adhesion_kernel(r, ctx.kernel.support)
        return -self.beta * ctx.sums.reduce(w.unsqueeze(1) * unit)
