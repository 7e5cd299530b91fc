"""SPH operators on a neighbour list: the functional face of :mod:`torchsph.pairs`.

Each function builds (or takes, ``sums=``) the :class:`~torchsph.pairs.PairSums` of the pair
list and calls the one implementation the solver runs; ``backend`` picks ``"scatter"`` (the
default here) or ``"csr"``. Conventions (``docs/conventions.md``): pair ``e`` has receiver
``i = nbrs.i[e]`` and sender ``j = nbrs.j[e]``, ``r_ij = x_i - x_j``, every sum lands on ``i``.
The weight of a neighbour is ``mass[j]``: the mass of a fluid particle or the pseudo-mass
``Psi_b = rho0 V_b`` of a boundary particle (Akinci et al. 2012). Boundary particles carry
``p = 0`` and, for static walls, ``v = 0``, which turns the general pair terms into the boundary
terms without a special case. Operators know nothing about batching: pairs never cross scenes.
"""

from __future__ import annotations

from typing import Optional

import torch

from .kernels import Kernel
from .neighbors import Neighbors
from .pairs import PairCSR, PairSums, scatter_sum

__all__ = [
    "PairCSR", "PairSums", "boundary_volume", "density", "density_rate", "divergence", "kernel_gradients",
    "kernel_values", "pressure_acceleration", "scatter_sum", "scene_mean", "velocity_gradient",
]


def _sums(nbrs, mass, gradW, backend, sums) -> PairSums:
    return sums if sums is not None else PairSums(nbrs, mass, gradW, backend=backend)


def _check(nbrs: Neighbors, kernel: Optional[Kernel] = None, gradW=None, **per_particle) -> None:
    """One-line errors for inputs that would give wrong numbers or a torch error from inside:
    a kernel of another dimension than the positions, or with a support beyond the search radius
    (a truncated sum); per-particle values that are not tensors, have another length than the
    neighbour list's particles, or another floating dtype than its positions (no silent
    promotion: docs/conventions.md)."""
    if not isinstance(nbrs, Neighbors):
        raise TypeError(f"expected a Neighbors (torchsph.find_neighbors), got {type(nbrs).__name__}")
    d, dtype = nbrs.r_ij.shape[1], nbrs.r_ij.dtype
    if kernel is not None:
        if kernel.dim != d:
            raise ValueError(f"the kernel is {kernel.dim}D but the neighbour list's positions are {d}D; "
                             f"use get_kernel(name, dim={d}, h=...)")
        if kernel.support > nbrs.radius * (1 + 1e-12):
            raise ValueError(f"the kernel's support ({kernel.support:g}) exceeds the neighbour search radius "
                             f"({nbrs.radius:g}), so pairs inside the support are missing; search with "
                             f"radius=kernel.support")
    if gradW is not None:
        if not isinstance(gradW, torch.Tensor) or gradW.shape != nbrs.r_ij.shape:
            raise ValueError(f"gradW must be the kernel gradients per pair, shape {list(nbrs.r_ij.shape)} "
                             f"(ops.kernel_gradients(nbrs, kernel)), got "
                             f"{list(gradW.shape) if isinstance(gradW, torch.Tensor) else type(gradW).__name__}")
    for name, value in per_particle.items():
        if value is None:
            continue
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch tensor with one entry per particle ({nbrs.num_nodes}), got "
                            f"{type(value).__name__}; e.g. torch.full(({nbrs.num_nodes},), value, dtype={dtype})")
        if value.dim() == 0 or value.shape[0] != nbrs.num_nodes:
            raise ValueError(f"{name} has shape {list(value.shape)}, but the neighbour list has {nbrs.num_nodes} "
                             f"particles: give one entry per particle")
        if not value.is_floating_point() and name != "weight":
            raise ValueError(f"{name} is {str(value.dtype).replace('torch.', '')}; it must be floating like the "
                             f"positions: {name}.to({dtype})")
        if value.is_floating_point() and value.dtype != dtype:
            raise ValueError(f"{name} is {str(value.dtype).replace('torch.', '')} but the positions are "
                             f"{str(dtype).replace('torch.', '')}; convert one of them (e.g. {name}.to({dtype}))")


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
    _check(nbrs, kernel)
    return kernel.W(nbrs.distance)


def kernel_gradients(nbrs: Neighbors, kernel: Kernel) -> torch.Tensor:
    """``gradW_ij = grad_i W(|x_i - x_j|)`` per pair ``[E, d]`` (antisymmetric in i, j)."""
    _check(nbrs, kernel)
    return kernel.grad(nbrs.r_ij, nbrs.distance)


def density(nbrs: Neighbors, mass: torch.Tensor, kernel: Kernel, *, backend: str = "scatter",
            sums: Optional[PairSums] = None) -> torch.Tensor:
    """``rho_i = m_i W(0) + sum_j m_j W_ij`` ``[N]`` (self term plus fluid and boundary neighbours)."""
    _check(nbrs, kernel, mass=mass)
    return _sums(nbrs, mass, None, backend, sums).density(kernel)


def boundary_volume(nbrs: Neighbors, kernel: Kernel) -> torch.Tensor:
    """Akinci et al. (2012) boundary volume ``V_b = 1 / sum_k W_bk`` (k over boundary particles,
    incl. b): the density of unit masses, inverted. ``nbrs``: the walls among themselves."""
    _check(nbrs, kernel)
    ones = torch.ones(nbrs.num_nodes, dtype=nbrs.distance.dtype, device=nbrs.distance.device)
    return 1.0 / PairSums(nbrs, ones, backend="scatter").density(kernel)


def pressure_acceleration(nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, p: torch.Tensor,
                          gradW: torch.Tensor, *, backend: str = "scatter",
                          sums: Optional[PairSums] = None) -> torch.Tensor:
    """Symmetric pressure acceleration ``[N, d]``:
    ``a_i = -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) gradW_ij``.

    With ``p_b = 0`` on boundary particles the boundary part is ``-Psi_b p_i / rho_i^2 gradW_ib``
    (Akinci et al. 2012). For fluid pairs the pair forces ``m_i a_i`` are antisymmetric, so the
    total momentum change is zero.
    """
    _check(nbrs, None, gradW, mass=mass, rho=rho, p=p)
    return _sums(nbrs, mass, gradW, backend, sums).pressure_acceleration(p * (1.0 / (rho * rho)))


def density_rate(nbrs: Neighbors, mass: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor, *,
                 backend: str = "scatter", sums: Optional[PairSums] = None) -> torch.Tensor:
    """Continuity equation ``drho_i/dt = sum_j m_j (v_i - v_j) . gradW_ij`` ``[N]``: moving with
    ``vel`` for a step ``dt`` changes the density by ``dt * density_rate`` (the predicted density)."""
    _check(nbrs, None, gradW, mass=mass, vel=vel)
    return _sums(nbrs, mass, gradW, backend, sums).density_rate(vel)


def divergence(nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, vel: torch.Tensor, gradW: torch.Tensor, *,
               backend: str = "scatter", sums: Optional[PairSums] = None) -> torch.Tensor:
    """Difference-form divergence ``(div v)_i = (1/rho_i) sum_j m_j (v_j - v_i) . gradW_ij`` ``[N]``."""
    _check(nbrs, None, gradW, rho=rho)
    return -density_rate(nbrs, mass, vel, gradW, backend=backend, sums=sums) / rho


def velocity_gradient(nbrs: Neighbors, mass: torch.Tensor, rho: torch.Tensor, vel: torch.Tensor,
                      gradW: torch.Tensor, *, weight: Optional[torch.Tensor] = None, backend: str = "scatter",
                      sums: Optional[PairSums] = None) -> torch.Tensor:
    """Velocity gradient (paper eq. 19) ``[N, d, d]``:
    ``(grad v)_i = (1/rho_i) sum_j m_j w_j (v_j - v_i) (outer) gradW_ij``.

    Row ``a`` is velocity component ``a``, column ``b`` the derivative direction ``b``, so
    ``v(x_i + dx) ~ v_i + (grad v)_i @ dx``. ``weight [N]`` (default 1) selects senders: the
    solver passes the fluid mask, so that the gradient is taken over fluid neighbours only.
    """
    _check(nbrs, None, gradW, mass=mass, rho=rho, vel=vel, weight=weight)
    return _sums(nbrs, mass, gradW, backend, sums).velocity_gradient(vel, rho, weight)
