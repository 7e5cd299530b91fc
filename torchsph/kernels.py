"""SPH smoothing kernels with compact support ``2h``.

``h`` is the smoothing length; the scenes use ``h`` = particle spacing, so the support radius
is two spacings. A kernel is an object with ``W(r)``, ``dW(r)`` (the radial derivative) and
``grad(r_ij, r)`` (the gradient with respect to ``x_i``, pointing along ``r_ij = x_i - x_j``
times ``dW``). New kernels are added with :func:`register_kernel` and are then picked up by
:func:`get_kernel` and by the kernel tests, which parametrize over :data:`KERNELS`.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Type

import torch

from . import _native
from ._checks import check_dim, check_positive
from ._registry import Registry

KERNELS = Registry("kernel")


def register_kernel(name: str) -> Callable[[Type["Kernel"]], Type["Kernel"]]:
    """Class decorator: make a kernel available to :func:`get_kernel` under ``name``."""
    return KERNELS.register(name)


def get_kernel(name: str, dim: int, h: float) -> "Kernel":
    """Kernel ``name`` for dimension ``dim`` and smoothing length ``h`` (support ``2h``)."""
    return KERNELS.lookup(name)(dim, h)


class Kernel:
    """Base class: radial kernel ``W(r) = sigma_d / h^d * f(r / h)`` on support ``2h``."""

    name = "abstract"
    support_factor = 2.0

    def __init__(self, dim: int, h: float):
        self.dim = check_dim(dim)
        self.h = check_positive("smoothing length h", h)
        self.support = self.support_factor * self.h
        self.norm = self.sigma(self.dim) / self.h**self.dim

    @staticmethod
    def sigma(dim: int) -> float:
        raise NotImplementedError

    def _f(self, q: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _df(self, q: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def W(self, r: torch.Tensor) -> torch.Tensor:
        """Kernel value at distance ``r`` (any shape); 0 at and beyond the support."""
        return self.norm * self._f(r / self.h)

    def W0(self) -> float:
        """``W(0)``, the self contribution."""
        return float(self.norm * self._f(torch.zeros((), dtype=torch.float64)))

    def dW(self, r: torch.Tensor) -> torch.Tensor:
        """Radial derivative ``dW/dr`` at distance ``r``."""
        return (self.norm / self.h) * self._df(r / self.h)

    def dW_over_r(self, r: torch.Tensor) -> torch.Tensor:
        """``W'(r) / r``, the factor of ``r_ij`` in the gradient; finite at ``r = 0`` (where the
        gradient is 0, as ``r_ij`` is). Kernels override it with a closed form that needs no
        division by ``r``; this generic form is their test oracle."""
        safe = torch.where(r > 0, r, torch.ones_like(r))
        return torch.where(r > 0, self.dW(r) / safe, torch.zeros_like(r))

    def grad(self, r_ij: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """``grad_i W(|x_i - x_j|)`` for pair vectors ``r_ij [E, d]`` and distances ``r [E]``.

        Zero for coincident points (``r = 0``) instead of NaN.
        """
        return r_ij * self.dW_over_r(r).unsqueeze(-1)

    # the kernel's loop in csrc/kernels.c, if it has one; read from the class itself, so a subclass
    # that changes the formulas runs in torch unless it names a loop of its own
    compiled_kind: Optional[int] = None

    def values_and_gradients(self, r_ij: torch.Tensor, r: torch.Tensor, compiled: bool = True):
        """``(W(r) [E], grad(r_ij, r) [E, d])`` of a pair list. For a kernel with a compiled
        loop (``compiled_kind``), on the CPU, in float32 or float64 and without an autograd
        graph to keep, one compiled pass over the pairs computes both (equal to the torch
        methods up to rounding, tested); otherwise, or with ``compiled=False`` or
        the compiled loops off (:func:`torchsph._native.use_compiled`), the torch methods."""
        out = self._compiled(r_ij, r) if compiled and _native.use_compiled() else None
        return out if out is not None else (self.W(r), self.grad(r_ij, r))

    def _compiled(self, r_ij: torch.Tensor, r: torch.Tensor):
        d = r_ij.shape[1] if r_ij.dim() == 2 else 0
        # the class's own loop: a subclass that changes the kernel does not inherit its parent's
        kind = type(self).__dict__.get("compiled_kind")
        if (kind is None or r_ij.device.type != "cpu" or d not in (2, 3) or r.shape != r_ij.shape[:1]
                or r_ij.dtype not in (torch.float32, torch.float64) or r.dtype != r_ij.dtype
                or (torch.is_grad_enabled() and (r_ij.requires_grad or r.requires_grad))):
            return None
        lib = _native.load()
        if lib is None:
            return None
        fn = getattr(lib, f"tsph_kernel_{'f32' if r_ij.dtype == torch.float32 else 'f64'}_{d}")
        r_ij, r = r_ij.contiguous(), r.contiguous()
        W, grad = torch.empty_like(r), torch.empty_like(r_ij)
        _native.run_split(fn, (r_ij.data_ptr(), r.data_ptr(), kind, self.h, self.norm,
                               W.data_ptr(), grad.data_ptr()), r.shape[0])
        return W, grad

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim}, h={self.h:g})"


@register_kernel("cubic_spline")
class CubicSpline(Kernel):
    """Cubic B-spline (M4) kernel, support ``2h`` (Monaghan 1992; Monaghan & Lattanzio 1985)."""

    compiled_kind = 0

    @staticmethod
    def sigma(dim: int) -> float:
        return {2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[dim]

    def _f(self, q):
        inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
        outer = 0.25 * (2.0 - q).clamp(min=0.0) ** 3
        return torch.where(q < 1.0, inner, outer)

    def _df(self, q):
        inner = -3.0 * q + 2.25 * q**2
        outer = -0.75 * (2.0 - q).clamp(min=0.0) ** 2
        return torch.where(q < 1.0, inner, outer)

    def dW_over_r(self, r):
        # W'/r = norm / h^2 * (f'(q) / q): -3 + 2.25 q inside, -0.75 (2 - q)^2 / q outside
        # (q >= 1 there, so the division is safe where it is used); fewer passes than dW / r
        q = r * (1.0 / self.h)
        c = self.norm / self.h**2
        inner = q.mul(2.25 * c).sub_(3.0 * c)
        outer = (2.0 - q).clamp_(min=0.0).square_().mul_(-0.75 * c).div_(q.clamp(min=1.0))
        return torch.where(q < 1.0, inner, outer)


@register_kernel("wendland_c2")
class WendlandC2(Kernel):
    """Wendland C2 kernel, support ``2h`` (Wendland 1995; Dehnen & Aly 2012)."""

    compiled_kind = 1

    @staticmethod
    def sigma(dim: int) -> float:
        return {2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}[dim]

    def _f(self, q):
        t = (1.0 - 0.5 * q).clamp(min=0.0)
        return t**4 * (2.0 * q + 1.0)

    def _df(self, q):
        t = (1.0 - 0.5 * q).clamp(min=0.0)
        return -5.0 * q * t**3

    def dW_over_r(self, r):
        # W'/r = norm / h^2 * (-5 t^3), t = (1 - q/2)_+: no division at all
        t = (r * (-0.5 / self.h)).add_(1.0).clamp_(min=0.0)
        return t.pow_(3).mul_(-5.0 * self.norm / self.h**2)
