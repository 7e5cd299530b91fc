"""SPH operators as scatter sums over a neighbour list.

Conventions (``docs/conventions.md``): pair ``e`` has receiver ``i = nbrs.i[e]`` and sender
``j = nbrs.j[e]``, ``r_ij = x_i - x_j``, and every pair sum is scattered onto ``i`` with an
explicit output size ``N``. The weight of a neighbour is ``mass[j]``: the mass of a fluid
particle or the pseudo-mass ``Psi_b = rho0 V_b`` of a boundary particle (Akinci et al. 2012), so
fluid and boundary neighbours enter the same sums. Boundary particles carry ``p = 0`` and, for
static walls, ``v = 0``; that turns the general pair terms into the boundary terms of
``ALGORITHM.md`` without any special case. Operators know nothing about batching: pairs never
cross scenes, so a batched evaluation equals the per-scene ones.
"""

from __future__ import annotations

import warnings
from typing import Optional

import torch

from .kernels import Kernel
from .neighbors import Neighbors


def scatter_sum(src: torch.Tensor, index: torch.Tensor, dim_size: int) -> torch.Tensor:
    """``out[k] = sum of src[e] over e with index[e] == k``; ``out`` has ``dim_size`` rows."""
    out = src.new_zeros((dim_size, *src.shape[1:]))
    return out.index_add_(0, index, src)


class PairCSR:
    """The pair list as the sparsity pattern of CSR matrices (row ``i``, column ``j``, one entry
    per pair), so that a pair sum ``out_i = sum_j w_ij x_j`` is one sparse matrix product
    ``W @ x``. Built once per step and shared by every sum of the step: the density, the
    pressure operator and the velocity gradient. The products are bandwidth bound (the
    column indices are read once per product; several columns of ``x`` cost about as much as
    one) and several times faster on the CPU than gathering ``x_j`` and ``index_add_``. Needs
    the pairs sorted by receiver, as :func:`torchsph.find_neighbors` returns them.
    """

    def __init__(self, nbrs: Neighbors):
        i, j, n = nbrs.i, nbrs.j, nbrs.num_nodes
        if i.numel() > 1 and not bool((i[1:] >= i[:-1]).all()):
            raise ValueError("PairCSR needs pairs sorted by receiver i (as find_neighbors returns them)")
        # 32-bit indices on the CPU where they fit (MKL takes them; less to read per product);
        # 64-bit elsewhere
        small = max(n, i.numel()) < 2**31 - 1
        itype = torch.int32 if small and i.device.type == "cpu" else torch.long
        crow = torch.zeros(n + 1, dtype=torch.long, device=i.device)
        crow[1:] = torch.cumsum(nbrs.counts(), 0)
        self.crow, self.col, self.n = crow.to(itype), j.to(itype), n
        self._axis_src, self._axis = None, None

    def axis_matrices(self, per_pair: torch.Tensor):
        """One matrix per column of ``per_pair [E, d]`` (e.g. ``gradW_ij``), kept for the
        tensor last asked for, so the operator and the velocity gradient of a step share them."""
        if self._axis_src is not per_pair:
            self._axis = [self.matrix(per_pair[:, a]) for a in range(per_pair.shape[1])]
            self._axis_src = per_pair
        return self._axis

    def matrix(self, w: torch.Tensor) -> torch.Tensor:
        """The sparse ``[N, N]`` matrix with entry ``w[e]`` at ``(i[e], j[e])``."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            return torch.sparse_csr_tensor(self.crow, self.col, w.contiguous(), size=(self.n, self.n),
                                           check_invariants=False)

    @staticmethod
    def mul(matrix: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``matrix @ x`` for ``x`` of shape ``[N]`` or ``[N, k]``."""
        if x.dim() == 1:
            return torch.sparse.mm(matrix, x.unsqueeze(1)).squeeze(1)
        return torch.sparse.mm(matrix, x.contiguous())

    def sum(self, w: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``out_i = sum_j w_ij x_j`` (``x [N]`` or ``[N, k]``)."""
        return self.mul(self.matrix(w), x)


def scene_sum(values: torch.Tensor, batch: torch.Tensor, num_scenes: int) -> torch.Tensor:
    """Per-scene sums ``[B, ...]`` of per-particle ``values [N, ...]``."""
    return scatter_sum(values, batch, num_scenes)


def scene_mean(values: torch.Tensor, batch: torch.Tensor, num_scenes: int, mask: Optional[torch.Tensor] = None):
    """Per-scene means ``[B]`` over the particles where ``mask`` is true (all if None); 0 if none."""
    if mask is None:
        mask = torch.ones_like(batch, dtype=torch.bool)
    w = mask.to(values.dtype)
    total = scatter_sum(values * w, batch, num_scenes)
    count = scatter_sum(w, batch, num_scenes)
    return total / count.clamp(min=1.0)


def kernel_values(nbrs: Neighbors, kernel: Kernel) -> torch.Tensor:
    """``W_ij`` per pair ``[E]``."""
    return kernel.W(nbrs.distance)


def kernel_gradients(nbrs: Neighbors, kernel: Kernel) -> torch.Tensor:
    """``gradW_ij = grad_i W(|x_i - x_j|)`` per pair ``[E, d]`` (antisymmetric in i, j)."""
    return kernel.grad(nbrs.r_ij, nbrs.distance)


def density(nbrs: Neighbors, mass: torch.Tensor, kernel: Kernel, W: Optional[torch.Tensor] = None,
            csr: Optional[PairCSR] = None) -> torch.Tensor:
    """``rho_i = m_i W(0) + sum_j m_j W_ij`` ``[N]`` (self term plus fluid and boundary neighbours).
    With ``csr`` (the step's :class:`PairCSR`) the sum is one sparse product, else a scatter."""
    if W is None:
        W = kernel_values(nbrs, kernel)
    if csr is not None:
        return mass * kernel.W0() + csr.sum(W, mass)
    return mass * kernel.W0() + scatter_sum(mass[nbrs.j] * W, nbrs.i, nbrs.num_nodes)


def boundary_volume(nbrs: Neighbors, kernel: Kernel, num_nodes: Optional[int] = None) -> torch.Tensor:
    """Akinci et al. (2012) boundary volume ``V_b = 1 / sum_k W_bk`` (k over boundary particles, incl. b).

    ``nbrs`` must be the neighbour list of the boundary particles among themselves.
    """
    n = nbrs.num_nodes if num_nodes is None else num_nodes
    ones = torch.ones(len(nbrs), dtype=nbrs.distance.dtype, device=nbrs.distance.device)
    s = kernel.W0() + scatter_sum(ones * kernel_values(nbrs, kernel), nbrs.i, n)
    return 1.0 / s


def pressure_acceleration(
    nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, p: torch.Tensor, gradW: torch.Tensor
) -> torch.Tensor:
    """Symmetric pressure acceleration ``[N, d]``:
    ``a_i = -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) gradW_ij``.

    With ``p_b = 0`` on boundary particles the boundary part is ``-Psi_b p_i / rho_i^2 gradW_ib``
    (Akinci et al. 2012; ALGORITHM.md). For fluid pairs the pair forces ``m_i a_i`` are
    antisymmetric, so the total momentum change is zero.
    """
    P = p / (rho * rho)
    coef = mass[nbrs.j] * (P[nbrs.i] + P[nbrs.j])
    return -scatter_sum(coef.unsqueeze(1) * gradW, nbrs.i, nbrs.num_nodes)


def density_rate(nbrs: Neighbors, mass: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor) -> torch.Tensor:
    """Continuity equation ``drho_i/dt = sum_j m_j (v_i - v_j) . gradW_ij`` ``[N]``.

    Moving with ``vel`` for a step ``dt`` changes the density by ``dt * density_rate``
    (the predicted density of ALGORITHM.md).
    """
    dv = vel[nbrs.i] - vel[nbrs.j]
    return scatter_sum(mass[nbrs.j] * (dv * gradW).sum(1), nbrs.i, nbrs.num_nodes)


def divergence(
    nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor
) -> torch.Tensor:
    """Difference-form divergence ``(div v)_i = (1/rho_i) sum_j m_j (v_j - v_i) . gradW_ij`` ``[N]``."""
    return -density_rate(nbrs, mass, vel, gradW) / rho


def velocity_gradient(
    nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor,
    *, csr: Optional[PairCSR] = None, weight: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Velocity gradient (paper eq. 19) ``[N, d, d]``:
    ``(grad v)_i = (1/rho_i) sum_j m_j w_j (v_j - v_i) (outer) gradW_ij``.

    Row ``a`` is velocity component ``a``, column ``b`` the derivative direction ``b``, so
    ``v(x_i + dx) ~ v_i + (grad v)_i @ dx``. ``weight [N]`` (default 1) selects senders: the
    solver passes the fluid mask, so that the gradient is taken over fluid neighbours only.
    With ``csr`` (the step's :class:`PairCSR`) it is ``d`` sparse products of ``d + 1``
    columns, with ``G_b`` the matrix of ``gradW_ij[b]``:
    ``sum_j G_b[i, j] (m w v_a)_j - v_i[a] sum_j G_b[i, j] (m w)_j``.
    """
    mw = mass if weight is None else mass * weight
    if csr is not None:
        G = csr.axis_matrices(gradW)
        cols = torch.cat([mw.unsqueeze(1) * vel, mw.unsqueeze(1)], dim=1)  # [N, d + 1]
        parts = [PairCSR.mul(Gb, cols) for Gb in G]  # d x [N, d + 1]
        g = torch.stack([q[:, :-1] - vel * q[:, -1:] for q in parts], dim=2)  # [N, a, b]
        return g / rho.view(-1, 1, 1)
    dv = vel[nbrs.j] - vel[nbrs.i]
    outer = dv.unsqueeze(2) * gradW.unsqueeze(1)
    g = scatter_sum(mw[nbrs.j].view(-1, 1, 1) * outer, nbrs.i, nbrs.num_nodes)
    return g / rho.view(-1, 1, 1)
