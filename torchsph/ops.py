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

from typing import Optional

import torch

from .kernels import Kernel
from .neighbors import Neighbors


def scatter_sum(src: torch.Tensor, index: torch.Tensor, dim_size: int) -> torch.Tensor:
    """``out[k] = sum of src[e] over e with index[e] == k``; ``out`` has ``dim_size`` rows."""
    out = src.new_zeros((dim_size, *src.shape[1:]))
    return out.index_add_(0, index, src)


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


def density(nbrs: Neighbors, mass: torch.Tensor, kernel: Kernel, W: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``rho_i = m_i W(0) + sum_j m_j W_ij`` ``[N]`` (self term plus fluid and boundary neighbours)."""
    if W is None:
        W = kernel_values(nbrs, kernel)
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
    nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor
) -> torch.Tensor:
    """Velocity gradient (paper eq. 19) ``[N, d, d]``:
    ``(grad v)_i = (1/rho_i) sum_j m_j (v_j - v_i) (outer) gradW_ij``.

    Row ``a`` is velocity component ``a``, column ``b`` the derivative direction ``b``, so
    ``v(x_i + dx) ~ v_i + (grad v)_i @ dx``.
    """
    dv = vel[nbrs.j] - vel[nbrs.i]
    outer = dv.unsqueeze(2) * gradW.unsqueeze(1)
    g = scatter_sum(mass[nbrs.j].view(-1, 1, 1) * outer, nbrs.i, nbrs.num_nodes)
    return g / rho.view(-1, 1, 1)
