"""Statistics of a step, per scene: what :class:`StepInfo` reports and how it is measured.

Computed outside the phases of the step (no timer of the algorithm includes them). Density
statistics are of the step's start (the densities the solve worked on), kinematic ones of its
end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import torch

from .pairs import scatter_sum


@dataclass
class StepInfo:
    """Statistics of one step; per-scene values are lists of length B."""

    step: int
    t: float  # time at the end of the step (s)
    dt: float
    iterations: Dict[str, List[int]]
    residual: Dict[str, List[float]]
    density_error_avg: List[float]  # mean over fluid of max(rho/rho0 - 1, 0) at the step's start
    density_max: List[float]  # max rho/rho0 at the step's start
    volume_ratio: List[float]  # sum m / max(rho, rho0) over N_f m / rho0
    ekin: List[float]  # kinetic energy of the fluid at the step's end (J)
    vmax: List[float]  # largest fluid speed at the step's end (m/s)
    num_fluid: List[int]
    neighbors_mean: List[float] = field(default_factory=list)  # neighbours per fluid particle (self excluded)
    neighbors_max: List[int] = field(default_factory=list)
    ms: Dict[str, float] = field(default_factory=dict)  # wall time per phase, per solve ("solve_VD") and total
    converged: Dict[str, List[bool]] = field(default_factory=dict)  # per solve: tolerance reached (not max_iter)
    history: Optional[Dict[str, List[List[float]]]] = None  # residual per iteration, if recorded
    spacing: float = 0.0  # particle spacing h, for the CFL number vmax dt / h
    retries: int = 0  # times the step was rolled back and retried at half the step (Simulation.step)
    wall_corrections: int = 0  # fluid particles the wall constraint kept out of a wall (whole batch)
    # under-density where it can be judged (density_stats): the mean of max(1 - rho/rho0, 0) over
    # the fluid particles with a full neighbourhood, and the volume counting their expansion
    density_deficit_avg: List[float] = field(default_factory=list)
    volume_ratio_full: List[float] = field(default_factory=list)

    def scene(self, k: int = 0) -> dict:
        """The numbers of scene ``k`` as a flat JSON-ready dict (``stats.jsonl`` lines)."""
        out = dict(step=self.step, t=self.t, dt=self.dt)
        out["iterations"] = {name: v[k] for name, v in self.iterations.items()}
        out["residual"] = {name: v[k] for name, v in self.residual.items()}
        out["converged"] = {name: v[k] for name, v in self.converged.items()}
        for name in ("density_error_avg", "density_max", "volume_ratio", "density_deficit_avg", "volume_ratio_full",
                     "ekin", "vmax", "num_fluid", "neighbors_mean", "neighbors_max"):
            out[name] = getattr(self, name)[k]
        out["cfl"] = self.vmax[k] * self.dt / self.spacing if self.spacing else None
        out["retries"] = self.retries
        out["wall_corrections"] = self.wall_corrections
        out["ms"] = dict(self.ms)
        if self.history is not None:
            out["history"] = {name: [it[k] for it in h] for name, h in self.history.items()}
        return out


# A fluid particle's neighbourhood is full where |sum_j (m_j / rho0) gradW_ij| h, the gradient of
# the rest-volume colour field, is below this: 0 inside a lattice (and in a fluid expanded
# uniformly), 0.07-0.14 next to a wall at its rest gap, 0.45-0.63 on a free surface (2D and 3D).
FULL_NEIGHBORHOOD = 0.25


def full_neighborhood(C, rho0: float, spacing: float, fluid, counts, min_count: int):
    """``[N]`` bool: fluid particles whose neighbourhood is full: the colour gradient from
    ``C_i = sum_j m_j gradW_ij`` (:attr:`torchsph.pairs.PairSums.C`) below
    :data:`FULL_NEIGHBORHOOD`, and at least ``min_count`` neighbours (``counts [N]``; a particle
    alone has ``C = 0`` too)."""
    return fluid & (counts >= min_count) & (C.norm(dim=1) * (spacing / rho0) < FULL_NEIGHBORHOOD)


def density_stats(state, rho, rho0: float, initial_volume, num_scenes: int, full):
    """Per scene ``[B]`` each: the mean density excess ``max(rho/rho0 - 1, 0)``, the max
    ``rho / rho0``, the volume ratio ``sum m / max(rho, rho0) / V0``, and, over ``full`` (the
    particles with a full neighbourhood, :func:`full_neighborhood`), what they miss: the mean
    deficit ``max(1 - rho/rho0, 0)`` over those particles and the volume ratio that counts their
    under-density (``m / rho`` for them, ``m / max(rho, rho0)`` at the free surface), which
    grows where the fluid spreads apart."""
    b, B = state.batch, num_scenes
    fl = state.fluid.to(rho.dtype)
    nf = scatter_sum(fl, b, B).clamp(min=1.0)
    excess = (rho / rho0 - 1.0).clamp(min=0.0) * fl
    err = scatter_sum(excess, b, B) / nf
    dmax = torch.full((B,), -math.inf, dtype=rho.dtype, device=rho.device)
    dmax = dmax.scatter_reduce(0, b, torch.where(state.fluid, rho / rho0, torch.full_like(rho, -math.inf)), "amax")
    vol = scatter_sum(state.mass * fl / rho.clamp(min=rho0), b, B) / initial_volume
    ff = full.to(rho.dtype)
    deficit = scatter_sum((1.0 - rho / rho0).clamp(min=0.0) * ff, b, B) / scatter_sum(ff, b, B).clamp(min=1.0)
    judged = torch.where(full, rho, rho.clamp(min=rho0))
    vol_full = scatter_sum(state.mass * fl / judged, b, B) / initial_volume
    return err, dmax, vol, deficit, vol_full


def neighbor_stats(state, nbrs, num_scenes: int):
    """Per scene: mean and max neighbour count of the fluid particles ``[B]`` each."""
    b, B = state.batch, num_scenes
    counts = nbrs.counts().to(state.pos.dtype)
    fl = state.fluid.to(state.pos.dtype)
    mean = scatter_sum(counts * fl, b, B) / scatter_sum(fl, b, B).clamp(min=1.0)
    cmax = torch.zeros(B, dtype=state.pos.dtype, device=state.pos.device).scatter_reduce(0, b, counts * fl, "amax")
    return mean, cmax


def step_info(state, num_scenes: int, *, step: int, t: float, dt: float, infos, start_stats, ms, spacing,
              history: bool) -> StepInfo:
    """The :class:`StepInfo` of a step: ``state`` at its end, ``start_stats`` the density and
    neighbour statistics of its start, ``infos`` the SolveInfo of each solve."""
    b, B = state.batch, num_scenes
    fl = state.fluid.to(state.pos.dtype)
    speed2 = (state.vel * state.vel).sum(1) * fl
    ekin = scatter_sum(0.5 * state.mass * speed2, b, B)
    vmax = torch.zeros(B, dtype=state.pos.dtype, device=state.pos.device).scatter_reduce(0, b, speed2, "amax").sqrt()
    nf = scatter_sum(fl, b, B)
    err, dmax, vol, deficit, vol_full, nmean, nmax = start_stats
    return StepInfo(
        step=step,
        t=t,
        dt=dt,
        iterations={k: v.iterations.tolist() for k, v in infos.items()},
        residual={k: v.residual.tolist() for k, v in infos.items()},
        converged={k: v.converged.tolist() for k, v in infos.items()},
        density_error_avg=err.tolist(),
        density_max=dmax.tolist(),
        volume_ratio=vol.tolist(),
        density_deficit_avg=deficit.tolist(),
        volume_ratio_full=vol_full.tolist(),
        ekin=ekin.tolist(),
        vmax=vmax.tolist(),
        num_fluid=[int(x) for x in nf.tolist()],
        neighbors_mean=nmean.tolist(),
        neighbors_max=[int(x) for x in nmax.tolist()],
        ms=ms,
        history={k: [h.tolist() for h in v.history] for k, v in infos.items()} if history else None,
        spacing=spacing,
    )


def shape_anisotropy(pos: torch.Tensor, mode: int = 4, signed: bool = False) -> float:
    """How far a body of equal-mass particles is from round, by one angular mode of its mass
    distribution about the centroid: ``|sum_p z_p^m| / sum_p |z_p|^m`` with ``z = x + i y`` in
    2D: 0 for a disc, 3/7 for a uniform square with ``m = 4``, and with ``m = 2`` 0.35 for an
    ellipse of axis ratio 1.44 (1 for all mass on one ray). In 3D, ``m = 4`` only: the cubic
    anisotropy ``|sum (x^4 + y^4 + z^4) / sum r^4 - 3/5| * 5/2`` (0 for a ball, 0.316 for a
    cube). The whole body enters, not just its outline, so a single particle off the surface
    hardly moves it. ``signed`` (2D) gives the real part
    instead of the modulus: ``-3/7`` for a square along the axes, ``+3/7`` for one turned by
    45 degrees, so an oscillation between the two shows as a change of sign.
    """
    if isinstance(mode, bool) or not isinstance(mode, int) or mode < 1:
        raise ValueError(f"shape_anisotropy mode must be a positive integer, got {mode!r}")
    c = pos - pos.mean(0)
    if c.shape[1] == 2:
        z = torch.complex(c[:, 0], c[:, 1])
        moment = (z**mode).sum()
        return float((moment.real if signed else moment.abs()) / (z.abs() ** mode).sum().clamp_min(1e-300))
    if mode != 4 or signed:
        raise ValueError(f"shape_anisotropy in 3D measures the modulus of mode 4 only, got mode {mode}, "
                         f"signed={signed}")
    r4 = (c**2).sum(1) ** 2
    return float(((c**4).sum(1).sum() / r4.sum().clamp_min(1e-300) - 0.6).abs() * 2.5)
