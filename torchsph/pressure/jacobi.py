"""Relaxed Jacobi for ``A p = s``, matrix-free, batched over scenes. Knows nothing about SPH.

The caller gives ``apply_A(p)``, the diagonal of ``A``, the right-hand side and a start value.
Convergence is checked per scene (``batch``): a scene whose error is below the tolerance after
at least ``min_iter`` iterations stops iterating (its pressures are frozen) while the others go
on. The only host-device synchronisation per iteration is that convergence check.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Optional

import torch

from ..pairs import scatter_sum

ACCELERATIONS = ("jacobi", "chebyshev")
RHO_MAX = 0.9995  # the largest estimated spectral radius used (an estimate of 1 would not extrapolate safely)


@dataclass(frozen=True)
class JacobiSettings:
    """Settings of one solve."""

    tol: float  # stop when the scene's mean |residual| / scale is at most this
    omega: float = 0.5  # relaxation factor
    min_iter: int = 2  # iterations always run
    max_iter: int = 100  # iterations at most (a scene that hits it is reported unconverged)
    norm: str = "mean"  # "mean" or "max" of |residual| / scale over the scene's rows
    # "jacobi" (the plain relaxed iteration) or "chebyshev" (the Chebyshev semi-iteration around
    # it, Golub & Varga 1961, in the form of Wang 2015): after ``chebyshev_delay`` plain
    # iterations, each update extrapolates from the one before the last with the weights
    # w = 2 / (2 - rho^2), then w = 4 / (4 - rho^2 w); rho, the spectral radius of the
    # relaxed Jacobi iteration, is ``chebyshev_rho``, or (0) estimated per scene from the
    # residual's decay over the delay
    accel: str = "jacobi"
    chebyshev_rho: float = 0.0
    chebyshev_delay: int = 8

    def __post_init__(self):
        if self.norm not in ("mean", "max"):
            raise ValueError(f"unknown residual norm {self.norm!r}; valid norms are: 'max', 'mean'")
        if self.accel not in ACCELERATIONS:
            raise ValueError(f"unknown solver acceleration {self.accel!r}; valid ones are: "
                             f"{', '.join(map(repr, ACCELERATIONS))}")
        if not (0 <= self.chebyshev_rho < 1):
            raise ValueError(f"chebyshev_rho must lie in [0, 1) (0: estimated), got {self.chebyshev_rho!r}")
        if not (isinstance(self.chebyshev_delay, int) and 2 <= self.chebyshev_delay <= 1000):
            raise ValueError(f"chebyshev_delay must be an integer in [2, 1000], got {self.chebyshev_delay!r}")
        if not (self.tol > 0):
            raise ValueError(f"solver tolerance must be > 0, got {self.tol!r}")
        if not (0 < self.omega <= 1):
            raise ValueError(f"relaxation omega must be in (0, 1], got {self.omega!r}")
        if not (0 <= self.min_iter <= self.max_iter):
            raise ValueError(
                f"need 0 <= min_iter <= max_iter, got min_iter={self.min_iter}, max_iter={self.max_iter}"
            )


@dataclass
class SolveInfo:
    """Per-scene outcome of one solve (tensors ``[B]``)."""

    iterations: torch.Tensor  # [B] int: Jacobi updates made
    residual: torch.Tensor  # [B]: final mean |r| / scale of the returned p
    converged: torch.Tensor  # [B] bool
    history: Optional[List[torch.Tensor]] = None  # residual [B] before each iteration, if recorded
    initial: Optional[torch.Tensor] = None  # [B]: the residual of the start value


def relaxed_jacobi(
    apply_A: Callable[[torch.Tensor], torch.Tensor],
    diag: torch.Tensor,
    rhs: torch.Tensor,
    p0: torch.Tensor,
    settings: JacobiSettings,
    *,
    mask: torch.Tensor,
    batch: torch.Tensor,
    num_scenes: int,
    scale: float = 1.0,
    clamp: Optional[torch.Tensor] = None,
    record_history: bool = False,
    sweep: Optional[Callable] = None,
):
    """Solve ``A p = rhs`` on the rows in ``mask`` with ``p <- p + omega (rhs - A p) / diag``.

    Args:
        apply_A: ``p [N] -> (A p) [N]``.
        diag: the diagonal of ``A`` ``[N]``; rows with ``|diag| ~ 0`` (no neighbours) keep p = 0.
        rhs, p0: right-hand side and start value ``[N]``.
        mask: rows that are unknowns ``[N]`` (other rows stay 0).
        batch, num_scenes: scene of each row, for the per-scene convergence test.
        scale: the residual is measured as ``mean (or max, settings.norm) over mask of |r_i| / scale``.
        clamp: rows ``[N]`` constrained to ``p >= 0`` (free surface). A clamped row at ``p = 0``
            whose residual asks for a negative value (``r_i > 0``) counts as converged (0).
        sweep: optionally, one plain iteration in a single call, for operators that can fuse it
            into their own passes: ``sweep(p, rhs, inv, valid, clamp, batch, num_scenes,
            use_max, extrapolate)`` returns ``(p', e)``, where ``p'`` is the clamped update
            ``p + inv (rhs - A p)`` on the ``valid`` rows (``p`` elsewhere), ``inv = omega /
            diag``, and ``e [B]`` each scene's sum (``use_max``: max) of the ``|r_i|`` this
            function counts; or ``None``, and the iteration runs in torch. It must give this
            function's results (tested). With ``accel="chebyshev"`` it takes a last argument,
            ``(p_before, w [B])`` or ``None``: with it, ``p'`` is the Chebyshev step
            ``w (p + inv r - p_before) + p_before``, then clamped. Up to the first extrapolation
            the weights depend on the residual just measured, so there the extrapolation and the
            clamp follow in torch on the sweep's clamped ``p'``: the same as extrapolating the
            unclamped one, since the weights are >= 1 and the iterate before is >= 0 on the
            clamp rows.
    Returns:
        ``(p, SolveInfo)``.
    """
    amax = diag.abs().max() if diag.numel() else diag.new_zeros(())
    valid = mask & (diag.abs() > 1e-9 * amax)
    inv = torch.where(valid, settings.omega / torch.where(valid, diag, torch.ones_like(diag)), torch.zeros_like(diag))
    p = torch.where(valid, p0, torch.zeros_like(p0))
    if clamp is not None:
        p = torch.where(clamp, p.clamp(min=0.0), p)
    count = scatter_sum(mask.to(p.dtype), batch, num_scenes).clamp(min=1.0) * scale
    active = torch.ones(num_scenes, dtype=torch.bool, device=p.device)
    iterations = torch.zeros(num_scenes, dtype=torch.long, device=p.device)
    history = [] if record_history else None
    initial = None
    chebyshev = settings.accel == "chebyshev"
    if chebyshev:
        p_before = p  # the iterate before the last one
        weight = torch.ones(num_scenes, dtype=p.dtype, device=p.device)
        rho = torch.full((num_scenes,), settings.chebyshev_rho, dtype=p.dtype, device=p.device)
        err_delay = None
    use_max = settings.norm == "max"
    lower = None  # the clamp as one maximum (0 on the clamp rows, -inf elsewhere), made at first use
    delay = settings.chebyshev_delay
    sweeps = 0  # updates made, in every scene still iterating
    while True:
        # after the first extrapolation the Chebyshev weight of this update is known before its
        # residual: the sweep extrapolates too (before that, and in torch, _chebyshev does)
        steady = chebyshev and sweeps > delay
        w_next = 4.0 / (4.0 - rho * rho * weight) if steady else None
        fused = None
        if sweep is not None:
            fused = sweep(p, rhs, inv, valid, clamp, batch, num_scenes, use_max,
                          (p_before, w_next) if steady else None)
        if fused is not None:
            p_hat, err = fused
            err = err.to(p.dtype) / (scale if use_max else count)
        else:
            r = rhs - apply_A(p)
            err_i = torch.where(valid, r.abs(), torch.zeros_like(r))
            if clamp is not None:
                err_i = torch.where(clamp & (p <= 0) & (r > 0), torch.zeros_like(err_i), err_i)
            if use_max:
                err = err_i.new_zeros(num_scenes).scatter_reduce(0, batch, err_i, "amax") / scale
            else:
                err = scatter_sum(err_i, batch, num_scenes) / count
        if initial is None:
            initial = err
        if record_history:
            history.append(err)
        done = ((err <= settings.tol) & (iterations >= settings.min_iter)) | (iterations >= settings.max_iter)
        active = active & ~done
        still = int(active.sum())  # the one sync per iteration
        if still == 0:
            break
        if fused is not None and (not chebyshev or steady):  # the sweep's p' is the next iterate
            if steady:
                p_before, weight = p, w_next
            p = p_hat if still == num_scenes else torch.where(active[batch], p_hat, p)  # p_hat: p off the unknowns
            iterations += active.long()
            sweeps += 1
            continue
        p_new = p + inv * r if fused is None else p_hat
        if chebyshev:
            p_new, p_before, weight, rho, err_delay = _chebyshev(
                p_new, p, p_before, weight, rho, err, err_delay, sweeps, settings, batch)
        if clamp is not None:  # the clamp rows at p >= 0 (the fused plain sweep clamps in its own pass)
            if lower is None:
                lower = torch.where(clamp, torch.zeros_like(p), torch.full_like(p, -torch.inf))
            p_new = torch.maximum(p_new, lower)
        if fused is None:
            p = torch.where(active[batch] & valid, p_new, p)
        else:  # the sweep left p on the rows that are not unknowns (0, and 0 extrapolated)
            p = p_new if still == num_scenes else torch.where(active[batch], p_new, p)
        iterations += active.long()
        sweeps += 1
    return p, SolveInfo(iterations, err, err <= settings.tol, history, initial)


def _chebyshev(p_hat, p, p_before, weight, rho, err, err_delay, k: int, settings, batch):
    """One Chebyshev extrapolation of the Jacobi update ``p_hat``: ``p_next = w (p_hat -
    p_before) + p_before`` with each scene's weight ``w``. ``k`` is the number of updates made
    so far, the same in every scene still iterating (a scene that stopped keeps its rows, so
    its weight does not matter), which keeps the schedule on the host. Returns the new iterate
    and the state ``(p_before, weight, rho, err_delay)``."""
    delay = settings.chebyshev_delay
    if settings.chebyshev_rho == 0:  # estimate rho per scene from the residual's decay over the delay
        if k == delay // 2:
            err_delay = err
        if k == delay:
            ratio = err / err_delay.clamp_min(torch.finfo(err.dtype).tiny)
            # a residual that did not fall over the delay (or was 0) tells nothing: plain Jacobi (rho 0)
            ratio = torch.where(torch.isfinite(ratio) & (ratio < 1.0), ratio, torch.zeros_like(ratio))
            rho = (ratio ** (1.0 / max(delay - delay // 2, 1))).clamp(max=RHO_MAX)
    if k < delay:
        return p_hat, p, weight, rho, err_delay
    weight = 2.0 / (2.0 - rho * rho) if k == delay else 4.0 / (4.0 - rho * rho * weight)
    w = weight if weight.numel() == 1 else weight[batch]  # one scene: broadcast, no gather
    return w * (p_hat - p_before) + p_before, p, weight, rho, err_delay
