"""The IISPH pressure operator of one step (ALGORITHM.md, steps 3-4), matrix-free.

Built once per step from the neighbour pairs with a fluid receiver, the densities and ``dt``:
everything that does not depend on the pressure (``m_j gradW_ij``, its per-particle sum and the
Jacobi diagonal ``a_ii``) is computed here, so one operator application is two scatter passes:
one for the pressure acceleration, one for its density change.
"""

from __future__ import annotations

import torch

from .neighbors import Neighbors
from .ops import scatter_sum


class IISPHOperator:
    """``(A p)_i = dt^2 sum_j m_j (a^p_i - a^p_j) . gradW_ij`` and its diagonal ``a_ii``.

    Args:
        nbrs: pairs whose receiver ``i`` is a fluid particle (senders fluid or boundary).
        mass: ``m`` of fluid and ``Psi_b`` of boundary particles ``[N]``.
        rho: densities ``[N]`` (only fluid rows are read).
        gradW: ``gradW_ij`` per pair ``[E, d]``.
        fluid: fluid mask ``[N]``.
        dt: the time step.
    """

    def __init__(self, nbrs: Neighbors, mass, rho, gradW, fluid, dt: float):
        self.i, self.j, self.n = nbrs.i, nbrs.j, nbrs.num_nodes
        self.dt = float(dt)
        self.fluid = fluid
        self.c = mass[self.j].unsqueeze(1) * gradW  # c_ij = m_j gradW_ij  [E, d]
        self.C = scatter_sum(self.c, self.i, self.n)  # C_i = sum_j m_j gradW_ij  [N, d]
        fl = fluid.to(rho.dtype)
        self.inv_rho2 = fl / (rho * rho)  # 1 / rho_i^2 on fluid rows, 0 on boundary rows
        # a_ii = dt^2 [ d_ii . C_i - sum_{j fluid} m_j d_ji . gradW_ij ],
        # d_ii = -C_i / rho_i^2, d_ji = m_i / rho_i^2 gradW_ij (the p_i part of a^p_j)
        fluid_j = fluid[self.j].to(rho.dtype)
        g2 = scatter_sum(mass[self.j] * fluid_j * (gradW * gradW).sum(1), self.i, self.n)
        self.diag = -(self.dt**2) * self.inv_rho2 * ((self.C * self.C).sum(1) + mass * g2)

    def acceleration(self, p: torch.Tensor) -> torch.Tensor:
        """``a^p_i = -sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2) gradW_ij`` ``[N, d]`` (0 on boundary rows)."""
        P = p * self.inv_rho2  # boundary particles carry no pressure
        return -(P.unsqueeze(1) * self.C + scatter_sum(self.c * P[self.j].unsqueeze(1), self.i, self.n))

    def density_rate(self, v: torch.Tensor) -> torch.Tensor:
        """``sum_j m_j (v_i - v_j) . gradW_ij`` ``[N]`` (boundary velocities as given)."""
        return (self.C * v).sum(1) - scatter_sum((self.c * v[self.j]).sum(1), self.i, self.n)

    def apply(self, p: torch.Tensor) -> torch.Tensor:
        """``A p``: the density change in one step caused by the pressure accelerations of ``p``."""
        return self.dt**2 * self.density_rate(self.acceleration(p))
