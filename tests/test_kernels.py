import math

import pytest
import torch

from torchsph import KERNELS, get_kernel
from torchsph.kernels import Kernel

KERNEL_NAMES = sorted(KERNELS)
# |sum_j h^d W_ij - 1| on a lattice of spacing h (support 2h); Wendland C2 needs a wider
# support for a small lattice error (Dehnen & Aly 2012).
LATTICE_ERROR = {"cubic_spline": 1e-3, "wendland_c2": 4e-2}


def radial_integral(kernel, n=200_001):
    """Integral of W over R^d by the radial quadrature int W(r) S_d r^(d-1) dr (trapezoid)."""
    r = torch.linspace(0.0, kernel.support, n, dtype=torch.float64)
    shell = 2 * math.pi * r if kernel.dim == 2 else 4 * math.pi * r**2
    return torch.trapezoid(kernel.W(r) * shell, r).item()


def lattice_sums(kernel, spacing):
    """Sum of W and gradW over a full lattice around the origin (origin excluded from gradW)."""
    k = int(math.ceil(kernel.support / spacing)) + 1
    axes = [torch.arange(-k, k + 1, dtype=torch.float64) * spacing] * kernel.dim
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, kernel.dim)
    r = x.norm(dim=1)
    return kernel.W(r).sum().item(), kernel.grad(x, r).sum(0)


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
def test_normalised(name, dim):
    kernel = get_kernel(name, dim, h=0.37)
    assert radial_integral(kernel) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_sums(name, dim):
    """Sum_j V W_ij ~ 1 (within the kernel's known lattice error) and sum_j gradW_ij = 0."""
    h = 0.1
    kernel = get_kernel(name, dim, h)
    w_sum, grad_sum = lattice_sums(kernel, spacing=h)
    assert w_sum * h**dim == pytest.approx(1.0, abs=LATTICE_ERROR.get(name, 1e-2))
    assert grad_sum.abs().max().item() < 1e-9 * kernel.norm / h


def test_cubic_spline_known_lattice_error():
    """The cubic spline on a lattice of spacing h: +0.086 % in 2D, -0.003 % in 3D (ALGORITHM.md)."""
    for dim, expected in [(2, 8.6e-4), (3, -3e-5)]:
        h = 1.0
        w_sum, _ = lattice_sums(get_kernel("cubic_spline", dim, h), spacing=h)
        assert w_sum - 1.0 == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_matches_finite_differences(name, dim):
    kernel = get_kernel(name, dim, h=0.5)
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(200, dim, generator=g, dtype=torch.float64) - 0.5) * 2.2  # some beyond support
    x = x[x.norm(dim=1) > 1e-3]
    grad = kernel.grad(x, x.norm(dim=1))
    eps = 1e-6
    for a in range(dim):
        e = torch.zeros(dim, dtype=torch.float64)
        e[a] = eps
        fd = (kernel.W((x + e).norm(dim=1)) - kernel.W((x - e).norm(dim=1))) / (2 * eps)
        torch.testing.assert_close(grad[:, a], fd, atol=1e-6 * kernel.norm, rtol=1e-5)


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_closed_form_gradient_factor_equals_dW_over_r(name, dim, dtype):
    """A kernel's own W'(r)/r against the generic dW(r) / r, over and beyond the support, and
    a zero gradient for coincident points."""
    kernel = get_kernel(name, dim, h=0.3)
    r = torch.linspace(1e-4, 2.5 * 0.3, 2001, dtype=dtype)
    torch.testing.assert_close(kernel.dW_over_r(r), Kernel.dW_over_r(kernel, r))
    assert bool((kernel.dW_over_r(r)[r >= kernel.support] == 0).all())
    zero = kernel.grad(torch.zeros(3, dim, dtype=dtype), torch.zeros(3, dtype=dtype))
    assert bool((zero == 0).all()) and bool(torch.isfinite(kernel.dW_over_r(torch.zeros(1, dtype=dtype))).all())


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_values_and_gradients_equal_the_torch_methods(name, dim, dtype):
    """values_and_gradients: the compiled pass (csrc/kernels.c) of the kernels that have one
    gives W and grad W of the torch methods up to rounding, on pairs inside, at and beyond the
    support and at r = 0, split over threads; where it cannot run (an autograd graph, no loop)
    the torch methods run. The kernel registry drives it: a kernel without a loop runs in torch."""
    from torchsph import _native

    kernel = get_kernel(name, dim, h=0.3)
    g = torch.Generator().manual_seed(1)
    n = 120_000  # over the size at which the pairs split over threads
    r_ij = (torch.rand(n, dim, generator=g, dtype=torch.float64) * 2 - 1).to(dtype) * 0.5
    r_ij[:3] = 0.0  # coincident points
    r_ij[3] = 0.0
    r_ij[3, 0] = kernel.support  # on the support's edge
    r = r_ij.norm(dim=1)
    W, grad = kernel.values_and_gradients(r_ij, r)
    if name == "cubic_spline":  # the same operations in the same order: the same bits
        assert torch.equal(W, kernel.W(r)) and torch.equal(grad, kernel.grad(r_ij, r))
    eps = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(W, kernel.W(r), rtol=eps, atol=eps * float(kernel.W(r).abs().max()))
    ref = kernel.grad(r_ij, r)
    torch.testing.assert_close(grad, ref, rtol=eps, atol=eps * float(ref.abs().max()))
    assert bool((grad[:3] == 0).all()) and float(W[3]) == 0 and bool((grad[3] == 0).all())
    if kernel.compiled_kind is not None and _native.load() is not None:
        assert kernel._compiled(r_ij, r) is not None  # the compiled pass is what ran
    leaf = r_ij.clone().requires_grad_(True)
    _, g_graph = kernel.values_and_gradients(leaf, leaf.norm(dim=1))
    assert g_graph.grad_fn is not None  # a graph to keep: the torch methods

    class Changed(type(kernel)):  # a kernel derived from this one, with formulas of its own
        def _f(self, q):
            return 2 * super()._f(q)

    changed = Changed(dim, 0.3)
    assert changed._compiled(r_ij, r) is None  # not the parent's loop
    torch.testing.assert_close(changed.values_and_gradients(r_ij, r)[0], 2 * kernel.W(r))


@pytest.mark.parametrize("name", KERNEL_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
def test_compact_support_and_shape(name, dim):
    kernel = get_kernel(name, dim, h=0.2)
    r = torch.linspace(0, 3 * kernel.support, 1001, dtype=torch.float64)
    w, dw = kernel.W(r), kernel.dW(r)
    outside = r >= kernel.support
    assert (w[outside] == 0).all() and (dw[outside] == 0).all()
    assert (w[~outside] > 0).all()
    assert (dw[~outside][1:] < 0).all()  # monotone decreasing inside
    assert kernel.W0() == pytest.approx(w[0].item())
    # zero gradient (not NaN) at coincident points
    assert kernel.grad(torch.zeros(1, dim), torch.zeros(1)).abs().sum() == 0


def test_unknown_kernel_lists_valid_names():
    with pytest.raises(ValueError, match="unknown kernel 'gauss'.*'cubic_spline'"):
        get_kernel("gauss", 2, 0.1)


@pytest.mark.parametrize("h", [0.0, -1.0, float("nan")])
def test_bad_smoothing_length(h):
    with pytest.raises(ValueError, match="smoothing length h must be"):
        get_kernel("cubic_spline", 2, h)


def test_bad_dimension():
    with pytest.raises(ValueError, match="dimension must be 2 or 3"):
        get_kernel("cubic_spline", 1, 0.1)
