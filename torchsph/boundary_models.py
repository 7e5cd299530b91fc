"""Boundary models: what a wall sample contributes to the pressure terms of the fluid next to it.

Walls are sampled by boundary particles with the Akinci et al. (2012) pseudo-mass
``Psi_b = rho0 V_b`` (``torchsph.boundary.wall_pseudo_masses``); they enter the density and the
density rate of the fluid as any neighbour does (``sum_j m_j W_ij`` with ``m_b = Psi_b``). A
boundary model says what pressure ``p_b`` a wall sample carries in the symmetric pressure
acceleration

    a^p_i = -sum_{j fluid} m_j (p_i / rho_i^2 + p_j / rho_j^2) gradW_ij
            -sum_{b wall}  Psi_b (p_i / rho_i^2 + p_b / rho_b^2) gradW_ib

and so what the walls add to the IISPH operator and its diagonal. A model is one class here
with a registry line; :class:`torchsph.Simulation` takes its name (``boundary_model=``).

* ``"akinci"``: ``p_b = 0``, the wall term ``-Psi_b (p_i / rho_i^2) gradW_ib`` (Akinci et al.
  2012, as SPlisHSPlasH's IISPH and DFSPH use it). The fluid next to a wall must carry about
  twice the pressure the wall's load needs, since only half of the symmetric term acts.
* ``"mirror"``: pressure mirroring, ``p_b = p_i`` and ``rho_b = rho_i`` for each fluid
  neighbour ``i`` (Band et al. 2018 compare it with their extrapolation): the wall term is
  ``-2 Psi_b (p_i / rho_i^2) gradW_ib``, so the wall carries the pressure of the fluid against it
  and the fluid's pressure is continuous up to the wall.

A model gives

* :meth:`BoundaryModel.wall_coefficient`: ``c_i [N, d]`` such that the walls add
  ``-(p_i / rho_i^2) c_i`` to ``a^p_i`` beyond the ``p_b = 0`` term the pair sums make (``None``:
  nothing). The operator adds it to the acceleration and ``c_i . C_i`` to its diagonal. Linear
  in ``p_i`` alone, it keeps every solver's passes;
* :meth:`BoundaryModel.wall_pressure`: the pressure each wall sample carries ``[N]`` (0 on the
  fluid rows), for wall loads and pressure probes.
"""

from __future__ import annotations

from typing import Optional

import torch

from ._registry import Registry
from .pairs import PairSums, scatter_sum

BOUNDARY_MODELS = Registry("boundary model")
register_boundary_model = BOUNDARY_MODELS.register


def get_boundary_model(name: str) -> "BoundaryModel":
    return BOUNDARY_MODELS.lookup(name)()


class BoundaryModel:
    """The interface (module docstring); the base class is the ``p_b = 0`` model."""

    # the wall sample's share of a fluid-wall pair's pressure term, ``P_b = mirror * P_i``: 0
    # where walls carry no pressure, 1 where they mirror the fluid's (what the force on a wall
    # region sums, torchsph.probes)
    mirror: float = 0.0

    name = "abstract"

    def wall_coefficient(self, sums: PairSums, boundary: torch.Tensor) -> Optional[torch.Tensor]:
        """``c_i [N, d]``: the walls add ``-(p_i / rho_i^2) c_i`` to ``a^p_i``; ``None``: nothing."""
        return None

    def wall_pressure(self, sums: PairSums, kernel, p: torch.Tensor, boundary: torch.Tensor) -> torch.Tensor:
        """The pressure each wall sample carries ``[N]`` (0 on the fluid rows)."""
        return torch.zeros_like(p)


@register_boundary_model("akinci")
class Akinci2012(BoundaryModel):
    """``p_b = 0``: the wall term of the pair sums as they are (Akinci et al. 2012)."""


@register_boundary_model("mirror")
class PressureMirroring(BoundaryModel):
    """``p_b = p_i``, ``rho_b = rho_i``: the wall term doubles, ``c_i = sum_b Psi_b gradW_ib``."""

    mirror = 1.0

    def wall_coefficient(self, sums, boundary):
        return sums.grad_sum(boundary.to(sums.mass.dtype))

    def wall_pressure(self, sums, kernel, p, boundary):
        # each wall sample carries the pressures mirrored onto it: their kernel-weighted mean
        # over the fluid particles it touches (the pairs run from fluid receivers to senders)
        nbrs = sums.nbrs
        w = sums.kernel_values(kernel)
        to_wall = boundary[nbrs.j]
        w = torch.where(to_wall, w, torch.zeros_like(w))
        n = p.shape[0]
        num = scatter_sum(w * p[nbrs.i], nbrs.j, n)
        den = scatter_sum(w, nbrs.j, n)
        return torch.where(boundary & (den > 0), num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(p))
