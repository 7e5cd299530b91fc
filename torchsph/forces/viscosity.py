"""Viscosity: the physical laminar term (Morris et al. 1997, or Monaghan 2005) and XSPH smoothing.

Both are one pass over the step's pair list (``ctx.sums.reduce`` of a per-pair vector).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .._checks import check_choice, check_number, parameter, parameter_value
from . import register_force

WALL_CONDITIONS = ("no-slip", "free-slip")
STABILITY = 0.125  # explicit viscous limit dt <= 0.125 h^2 / nu (Morris et al. 1997, eq. 31)


def _sender_volume(ctx, walls: bool) -> torch.Tensor:
    """``m_j / rho_j`` per particle: a fluid particle's volume, or ``Psi_b / rho0 = V_b`` for a
    wall particle (0 for walls when ``walls`` is false)."""
    st = ctx.state
    vol = st.mass / ctx.rho  # ctx.rho is rho0 on wall rows
    return vol if walls else vol * st.fluid.to(vol.dtype)


FORMS = ("morris", "monaghan")


@register_force("viscosity")
@dataclass(frozen=True)
class LaminarViscosity:
    """Laminar viscosity with kinematic viscosity ``nu`` (m^2/s), in one of two SPH forms:

    * ``"morris"`` (default; Morris, Fox & Zhu 1997, eq. 29 for constant ``nu``), the Laplacian
      of each velocity component::

          a_i = 2 nu sum_j (m_j / rho_j) v_ij (x_ij . gradW_ij) / (|x_ij|^2 + 0.01 h^2)

    * ``"monaghan"`` (Monaghan 2005, eq. 6.5; SPlisHSPlasH's "Standard" viscosity)::

          a_i = 2 (d + 2) nu sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) gradW_ij

    with ``v_ij = v_i - v_j``, ``x_ij = x_i - x_j`` and ``h`` the smoothing length. Both
    approximate ``nu laplacian(v)`` for a divergence-free field. With this package's kernel
    support (2 spacings, ~12 neighbours in 2D) the Morris form is within 0.4 % of it on a lattice,
    while the Monaghan form's lattice sums are anisotropic (34 % low for ``u_x(y)``, 12 % high
    for ``u_x(x)``; ``tests/test_forces.py``), so Morris is the default. Pair terms are
    antisymmetric for equal volumes ``m_j / rho_j``: momentum is conserved up to the density
    spread. ``walls``: ``"no-slip"`` (wall particles, with their velocity, moving walls
    included, enter the sum with their volume ``V_b = Psi_b / rho0``) or ``"free-slip"`` (they
    do not). Explicit: stable for ``dt <= 0.125 h^2 / nu`` (:meth:`max_dt`).
    """

    nu: float  # or a 0-d tensor that requires grad, to differentiate with respect to it
    walls: str = "no-slip"
    form: str = "morris"

    def __post_init__(self):
        object.__setattr__(self, "nu", parameter("viscosity nu", self.nu))
        if not parameter_value(self.nu) >= 0:
            raise ValueError(f"viscosity nu must be >= 0 m^2/s, got {self.nu!r}")
        check_choice("wall condition", self.walls, WALL_CONDITIONS)
        check_choice("viscosity form", self.form, FORMS)

    def max_dt(self, kernel) -> Optional[float]:
        """The explicit stability limit ``0.125 h^2 / nu`` (None for ``nu = 0``)."""
        nu = parameter_value(self.nu)
        return STABILITY * kernel.h**2 / nu if nu > 0 else None

    def acceleration(self, ctx) -> torch.Tensor:
        st, nb = ctx.state, ctx.nbrs
        vol = _sender_volume(ctx, self.walls == "no-slip").index_select(0, nb.j)
        denom = nb.distance * nb.distance + 0.01 * ctx.kernel.h**2
        if self.form == "morris":  # linear in v: sum_j w_ij (v_i - v_j) = -difference(w, v)
            w = vol * (nb.r_ij * ctx.gradW).sum(1) / denom
            return -2 * self.nu * ctx.sums.difference(w, st.vel)
        v_ij = st.vel.index_select(0, nb.i) - st.vel.index_select(0, nb.j)
        w = vol * (v_ij * nb.r_ij).sum(1) / denom
        return 2 * (st.dim + 2) * self.nu * ctx.sums.reduce(w.unsqueeze(1) * ctx.gradW)


@register_force("xsph")
@dataclass(frozen=True)
class XSPH:
    """XSPH velocity smoothing (Monaghan 1989), the artificial viscosity of graphics codes: over
    one step it moves each velocity towards its neighbours' by ``factor``::

        a_i = (factor / dt) sum_{j fluid} (m_j / rho_ij) (v_j - v_i) W_ij,   rho_ij = (rho_i + rho_j) / 2

    The pair terms ``m_i m_j / rho_ij (v_j - v_i) W_ij`` are antisymmetric, so the fluid's
    momentum is conserved exactly. ``factor`` is dimensionless (typically 0.01-0.5).
    """

    factor: float

    def __post_init__(self):
        object.__setattr__(self, "factor", check_number("XSPH factor", self.factor))
        if not 0 <= self.factor <= 1:
            raise ValueError(f"XSPH factor must lie in [0, 1], got {self.factor!r}")

    def acceleration(self, ctx) -> torch.Tensor:
        st, nb = ctx.state, ctx.nbrs
        fl = st.fluid.to(st.pos.dtype)
        rho_i, rho_j = ctx.rho.index_select(0, nb.i), ctx.rho.index_select(0, nb.j)
        w = (st.mass * fl).index_select(0, nb.j) * ctx.sums.kernel_values(ctx.kernel) / (0.5 * (rho_i + rho_j))
        return (self.factor / ctx.dt) * ctx.sums.difference(w, st.vel)
