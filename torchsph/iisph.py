"""The IISPH pressure operator of one step (ALGORITHM.md, steps 3-4), matrix-free.

Built once per step from the neighbour pairs with a fluid receiver, the densities and ``dt``:
everything that does not depend on the pressure (``m_j gradW_ij``, its per-particle sum and the
Jacobi diagonal ``a_ii``) is computed here, so one operator application is two scatter passes:
one for the pressure acceleration, one for its density change.
"""

from __future__ import annotations

from typing import Optional

import torch

from .neighbors import Neighbors
from .ops import PairCSR, scatter_sum


class IISPHOperator:
    """``(A p)_i = dt^2 sum_j m_j (a^p_i - a^p_j) . gradW_ij`` and its diagonal ``a_ii``.

    Args:
        nbrs: pairs whose receiver ``i`` is a fluid particle (senders fluid or boundary).
        mass: ``m`` of fluid and ``Psi_b`` of boundary particles ``[N]``.
        rho: densities ``[N]`` (only fluid rows are read).
        gradW: ``gradW_ij`` per pair ``[E, d]``.
        fluid: fluid mask ``[N]``.
        dt: the time step.
        layout: ``"csr"`` (default): the kernel gradients are stored once per step as one CSR
            sparse matrix per axis (:class:`torchsph.ops.PairCSR`) and each application is a
            few sparse matrix-vector products (bandwidth bound, about 4x faster on CPU);
            ``"scatter"``: gather and ``index_add_`` over the pairs, the plain reference path.
            Both give the same result (tested); ``"csr"`` needs the pairs sorted by receiver,
            as ``find_neighbors`` returns them.
        csr: the step's :class:`torchsph.ops.PairCSR` to share (built here if not given).
    """

    LAYOUTS = ("csr", "scatter")

    def __init__(self, nbrs: Neighbors, mass, rho, gradW, fluid, dt: float, layout: str = "csr",
                 csr: Optional[PairCSR] = None):
        if layout not in self.LAYOUTS:
            raise ValueError(f"unknown operator layout {layout!r}; valid layouts are: {', '.join(self.LAYOUTS)}")
        self.i, self.j, self.n = nbrs.i, nbrs.j, nbrs.num_nodes
        self.dt = float(dt)
        self.fluid = fluid
        self.mass = mass
        self.layout = layout
        fl = fluid.to(rho.dtype)
        self.inv_rho2 = fl / (rho * rho)  # 1 / rho_i^2 on fluid rows, 0 on boundary rows
        g2_pair = (gradW * gradW).sum(1)
        if layout == "csr":
            # per axis a: G_a[i, j] = gradW_ij[a]; every sum over c_ij = m_j gradW_ij is G_a @ (m x)
            self.csr = csr if csr is not None else PairCSR(nbrs)
            self._G = self.csr.axis_matrices(gradW)
            self.C = torch.stack([PairCSR.mul(g, mass) for g in self._G], dim=1)  # C_i = sum_j m_j gradW_ij
            g2 = self.csr.sum(g2_pair, mass * fl)
        else:
            self.c = mass[self.j].unsqueeze(1) * gradW  # c_ij = m_j gradW_ij  [E, d]
            self.C = scatter_sum(self.c, self.i, self.n)
            g2 = scatter_sum(mass[self.j] * fl[self.j] * g2_pair, self.i, self.n)
        # a_ii = dt^2 [ d_ii . C_i - sum_{j fluid} m_j d_ji . gradW_ij ],
        # d_ii = -C_i / rho_i^2, d_ji = m_i / rho_i^2 gradW_ij (the p_i part of a^p_j);
        # g2_i = sum_{j fluid} m_j |gradW_ij|^2
        self.diag = -(self.dt**2) * self.inv_rho2 * ((self.C * self.C).sum(1) + mass * g2)

    def _sum_c_P(self, P):
        """``sum_j c_ij P_j`` ``[N, d]``."""
        if self.layout == "csr":
            mP = self.mass * P
            return torch.stack([PairCSR.mul(g, mP) for g in self._G], dim=1)
        return scatter_sum(self.c * P[self.j].unsqueeze(1), self.i, self.n)

    def _sum_c_dot_v(self, v):
        """``sum_j c_ij . v_j`` ``[N]``."""
        if self.layout == "csr":
            mv = self.mass.unsqueeze(1) * v
            out = PairCSR.mul(self._G[0], mv[:, 0])
            for a in range(1, len(self._G)):
                out = out + PairCSR.mul(self._G[a], mv[:, a])
            return out
        return scatter_sum((self.c * v[self.j]).sum(1), self.i, self.n)

    def acceleration(self, p: torch.Tensor) -> torch.Tensor:
        """``a^p_i = -sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2) gradW_ij`` ``[N, d]`` (0 on boundary rows)."""
        P = p * self.inv_rho2  # boundary particles carry no pressure
        return -(P.unsqueeze(1) * self.C + self._sum_c_P(P))

    def density_rate(self, v: torch.Tensor) -> torch.Tensor:
        """``sum_j m_j (v_i - v_j) . gradW_ij`` ``[N]`` (boundary velocities as given)."""
        return (self.C * v).sum(1) - self._sum_c_dot_v(v.contiguous())

    def apply(self, p: torch.Tensor) -> torch.Tensor:
        """``A p``: the density change in one step caused by the pressure accelerations of ``p``."""
        return self.dt**2 * self.density_rate(self.acceleration(p))
