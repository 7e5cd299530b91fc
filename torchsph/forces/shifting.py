"""Particle shifting: a position correction that keeps the particle distribution uniform.

Fickian shifting (Lind, Xu, Stansby & Rogers 2012; the diffusion coefficient of Skillen, Lind,
Stansby & Rogers 2013): after the step moves the particles, each fluid particle is moved down
the gradient of the particle concentration ``C_i = sum_j V_j W_ij``::

    dr_i = -A h |v_i| dt grad C_i,      grad C_i = sum_j V_j gradW_ij,   V_j = m_j / rho0

capped at ``max_shift`` spacings, and its velocity is carried to the new place by the first
order Taylor expansion ``v_i += (grad v)_i dr_i`` (the eq. 19 velocity gradient), so the shift
moves the sampling points, not the flow. It counters the tensile instability, the pairing of
particles under negative pressure (Taylor-Green vortex, vortex cores), which the pressure
solve cannot see. At a free surface ``grad C`` points into the fluid, and shifting down it
would spread the surface outwards; particles whose concentration is below ``surface`` are not
shifted. (Lind et al. 2012 shift them along the surface, with a normal from a smoothed
gradient; with the normal from ``grad C`` itself that tangential part is zero.) With the rest volumes ``V_j`` the concentration is
``rho_i / rho0``. Walls enter ``C`` with their volumes ``Psi_b / rho0``, so fluid is not shifted
into them.

Sums run over the step's pair list at the step's start (one pass for ``grad C`` and, with
``correct_velocity``, one for ``grad v``), like every other force.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._checks import check_number
from . import register_force


@register_force("shifting")
@dataclass(frozen=True)
class ParticleShifting:
    """Fickian particle shifting, a position correction (see the module docstring).

    Args:
        coefficient: ``A`` in ``D = A h |v| dt`` (Skillen et al. 2013 use 2; 1-6 is the range
            found stable there).
        max_shift: the largest shift per step, in spacings.
        surface: concentration below which a particle is a free-surface particle and is not
            shifted (0: every particle is shifted, for flows without a free surface).
        correct_velocity: carry the velocity to the shifted position (Taylor expansion).
    """

    coefficient: float = 2.0
    max_shift: float = 0.1
    surface: float = 0.9
    correct_velocity: bool = True

    def __post_init__(self):
        for name in ("coefficient", "max_shift", "surface"):
            object.__setattr__(self, name, check_number(f"shifting {name}", getattr(self, name)))
        if not 0 < self.coefficient <= 10:
            raise ValueError(f"shifting coefficient must lie in (0, 10], got {self.coefficient!r}")
        if not 0 < self.max_shift <= 0.5:
            raise ValueError(f"shifting max_shift must lie in (0, 0.5] spacings, got {self.max_shift!r}")
        if not 0 <= self.surface < 1:
            raise ValueError(f"shifting surface must lie in [0, 1), got {self.surface!r}")
        if not isinstance(self.correct_velocity, bool):
            raise ValueError(f"shifting correct_velocity must be true or false, got {self.correct_velocity!r}")

    def correct(self, ctx, pos: torch.Tensor, vel: torch.Tensor, rows=None):
        """``(pos, vel)`` after the shift, for the positions and velocities at the step's end
        (fluid rows change; wall rows are returned as given). ``rows``, the rows of the scenes
        that use the force, is for the caller to mask with: the shift is local."""
        sums, h = ctx.sums, ctx.kernel.h
        # with rest volumes V_j = m_j / rho0 (walls: Psi_b / rho0) the concentration is rho_i / rho0
        grad_c = sums.C / ctx.rho0  # sum_j m_j gradW_ij / rho0
        speed = vel.norm(dim=1, keepdim=True)
        shift = -self.coefficient * h * ctx.dt * speed * grad_c
        if self.surface > 0:  # free-surface particles (concentration rho / rho0 below it) stay
            shift = torch.where((ctx.rho / ctx.rho0 < self.surface).unsqueeze(1), torch.zeros_like(shift), shift)
        cap = self.max_shift * h  # the kernel's h is the particle spacing
        length = shift.norm(dim=1, keepdim=True)
        shift = shift * (cap / length.clamp_min(cap)) * ctx.fluid_col
        if self.correct_velocity:
            vel = vel + sums.velocity_gradient_along(vel, ctx.rho, shift) * ctx.fluid_col
        return pos + shift, vel
