"""The three pressure-Poisson source terms (paper section 3) as small objects on one solver.

Each source term turns the step's predicted velocity ``v*`` into ``v(t+dt)`` and ``x(t+dt)``
through :meth:`StepProblem.solve`, the one relaxed-Jacobi solve of the step's IISPH operator:

* ``DI`` (eq. 11): ``s_i = rho0 - rho*_i``, the predicted density error.
* ``VD`` (eq. 7): ``s_i = rho_i - rho*_i``, the density change the divergence of ``v*`` causes.
* ``VD+PS`` (eqs. 12-17, 19): a VD solve for a divergence-free ``v'``, then a DI-type solve used
  only to shift the positions, and the resampling of ``v'`` at the shifted positions.

``rho*_i = rho_i + dt sum_j m_j (v*_i - v*_j) . gradW_ij`` (ALGORITHM.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple

import torch

from ._checks import check_choice
from .jacobi import SolveInfo

SOURCE_TERMS: Dict[str, type] = {}


def register_source_term(name: str):
    def deco(cls):
        SOURCE_TERMS[name] = cls
        cls.name = name
        return cls

    return deco


def get_source_term(name: str) -> "SourceTerm":
    check_choice("source term", name, SOURCE_TERMS)
    return SOURCE_TERMS[name]()


@dataclass
class Update:
    """What a source term returns for the fluid: new positions, velocities and the pressure."""

    pos: torch.Tensor  # [N, d] x(t+dt) (fluid rows; boundary rows unchanged)
    vel: torch.Tensor  # [N, d] v(t+dt)
    p: torch.Tensor  # [N] the pressure that moved the fluid (VD+PS: the VD pressure p*)
    infos: Dict[str, SolveInfo] = field(default_factory=dict)


class SourceTerm:
    name = "abstract"
    solves: Tuple[str, ...] = ()  # names of the solves it runs, in order

    def advance(self, problem) -> Update:
        raise NotImplementedError


class _SingleSolve(SourceTerm):
    """One solve with source ``rhs(problem, v*)``, then ``v = v* + dt a^p(p)``, ``x = x + dt v``
    (symplectic Euler); DI and VD differ only in the source."""

    @staticmethod
    def rhs(problem, v: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def advance(self, problem) -> Update:
        (name,) = self.solves
        p, info = problem.solve(name, self.rhs(problem, problem.v_star))
        vel = problem.v_star + problem.dt * problem.op.acceleration(p)
        pos = problem.pos + problem.dt * vel * problem.fluid_col
        return Update(pos=pos, vel=vel, p=p, infos={name: info})


@register_source_term("DI")
class DensityInvariance(_SingleSolve):
    """Density invariance (eq. 11): drive the predicted density to ``rho0``."""

    solves = ("DI",)

    @staticmethod
    def rhs(problem, v):
        return problem.rho0 - problem.predicted_density(v)


@register_source_term("VD")
class VelocityDivergence(_SingleSolve):
    """Velocity divergence (eq. 7): make ``v(t+dt)`` divergence-free."""

    solves = ("VD",)

    @staticmethod
    def rhs(problem, v):
        return problem.rho - problem.predicted_density(v)


@register_source_term("VD+PS")
class VelocityDivergenceParticleShift(SourceTerm):
    """VD+PS (Algorithm 1): VD solve, then a DI solve whose pressure only shifts positions, and
    the resampling of the divergence-free velocity at the shifted positions (eqs. 17, 19)."""

    solves = ("VD", "PS")

    def __init__(self):
        self.vd = VelocityDivergence()

    def advance(self, problem) -> Update:
        vd = self.vd.advance(problem)  # v' and x** = x + dt v'
        v_prime, x_star2 = vd.vel, vd.pos
        # a DI source for v': rho** on the current neighbourhood
        p_shift, info = problem.solve("PS", DensityInvariance.rhs(problem, v_prime))
        shift = problem.dt**2 * problem.op.acceleration(p_shift) * problem.fluid_col  # positions only
        grad_v = problem.velocity_gradient(v_prime)  # eq. 19, neighbourhood of x(t)
        vel = v_prime + torch.bmm(grad_v, shift.unsqueeze(2)).squeeze(2)  # eq. 17
        infos = dict(vd.infos)
        infos["PS"] = info
        return Update(pos=x_star2 + shift, vel=vel, p=vd.p, infos=infos)
