"""The IISPH pressure operator of one step (ALGORITHM.md, steps 3-4), matrix-free.

Built once per step from the neighbour pairs with a fluid receiver, the densities and ``dt``:
everything that does not depend on the pressure (``m_j gradW_ij``, its per-particle sum and the
Jacobi diagonal ``a_ii``) is computed here, so one operator application is two scatter passes:
one for the pressure acceleration, one for its density change.
"""

from __future__ import annotations

import warnings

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
        layout: ``"csr"`` (default): the pair coefficients are stored once per step as CSR
            sparse matrices and each application is a few sparse matrix-vector products
            (bandwidth bound, about 4x faster on CPU); ``"scatter"``: gather and
            ``index_add_`` over the pairs, the plain reference path. Both give the same result
            (tested); ``"csr"`` needs the pairs sorted by receiver, as ``find_neighbors`` returns them.
    """

    LAYOUTS = ("csr", "scatter")

    def __init__(self, nbrs: Neighbors, mass, rho, gradW, fluid, dt: float, layout: str = "csr"):
        if layout not in self.LAYOUTS:
            raise ValueError(f"unknown operator layout {layout!r}; valid layouts are: {', '.join(self.LAYOUTS)}")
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
        self.layout = layout
        if layout == "csr":
            self._build_csr()

    def _build_csr(self):
        i, j, c, n = self.i, self.j, self.c, self.n
        d = c.shape[1]
        if i.numel() > 1 and not bool((i[1:] >= i[:-1]).all()):
            raise ValueError("the csr operator needs pairs sorted by receiver i; use layout='scatter'")
        crow = torch.zeros(n + 1, dtype=torch.long, device=i.device)
        crow[1:] = torch.cumsum(torch.bincount(i, minlength=n), 0)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            # per axis a: (G_a P)_i = sum_j c_ij[a] P_j
            self._G = [
                torch.sparse_csr_tensor(crow, j, c[:, a].contiguous(), size=(n, n), check_invariants=False)
                for a in range(d)
            ]
            # (D v)_i = sum_j c_ij . v_j, v flattened to [N d]
            cols = (j.unsqueeze(1) * d + torch.arange(d, device=j.device)).reshape(-1)
            self._D = torch.sparse_csr_tensor(crow * d, cols, c.reshape(-1), size=(n, n * d), check_invariants=False)

    def _sum_c_P(self, P):
        """``sum_j c_ij P_j`` ``[N, d]``."""
        if self.layout == "csr":
            col = P.unsqueeze(1)
            return torch.cat([torch.sparse.mm(g, col) for g in self._G], dim=1)
        return scatter_sum(self.c * P[self.j].unsqueeze(1), self.i, self.n)

    def _sum_c_dot_v(self, v):
        """``sum_j c_ij . v_j`` ``[N]``."""
        if self.layout == "csr":
            return torch.sparse.mm(self._D, v.reshape(-1, 1)).squeeze(1)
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
