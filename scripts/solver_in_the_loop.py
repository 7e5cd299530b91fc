#!/usr/bin/env python
"""Solver-in-the-loop training of a learned correction (docs/gradients.md): a small network
that adds an acceleration to every fluid particle of a simulation that lacks a piece of physics,
trained by differentiating through the solver's steps, so that the corrected simulation follows
a reference one.

The reference is a viscous dam break (``dam_break_2d``, laminar viscosity ``nu_true``); the
simulation to correct is the same scene without viscosity. The correction is an MLP of
per-particle features (the velocity, the SPH Laplacian of the velocity, the density ratio) that
returns an acceleration; it is a force of the scene (``acceleration(ctx)``), so the pressure
solve of every step sees it. Each training iteration starts from a random reference state, runs
``--window`` steps with the correction, and takes the mean squared position and velocity error
against the reference there; Adam updates the network. The gradient runs back through every
step with the adjoint pressure solves, and once more with the solves' iterations unrolled, for
the time and memory the adjoint saves.

    python scripts/solver_in_the_loop.py                 # about 1.5 min here
    python scripts/solver_in_the_loop.py --iterations 100 --modes adjoint
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import torch

from torchsph import Gravity, Simulation, SolverConfig, make_scene
from torchsph.forces.viscosity import LaminarViscosity
from torchsph.gradients import SavedBytes, detach


class LearnedCorrection(torch.nn.Module):
    """An acceleration ``a_i = MLP(v_i / U, L(v)_i / A, rho_i / rho0 - 1) * A`` for every fluid
    particle, ``L`` the SPH Laplacian of the velocity (Morris et al. 1997, the viscosity term
    with ``nu = 1``), ``U`` and ``A`` the velocity and Laplacian scales of the flow. A force of
    the scene: the simulation calls :meth:`acceleration` once a step."""

    def __init__(self, dim: int, velocity_scale: float, laplacian_scale: float, hidden: int = 16):
        super().__init__()
        self.laplacian = LaminarViscosity(1.0)
        self.velocity_scale, self.laplacian_scale = velocity_scale, laplacian_scale
        self.net = torch.nn.Sequential(torch.nn.Linear(2 * dim + 1, hidden), torch.nn.Tanh(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, dim))
        torch.nn.init.zeros_(self.net[-1].weight)  # starts as no correction at all
        torch.nn.init.zeros_(self.net[-1].bias)

    def features(self, ctx) -> torch.Tensor:
        st = ctx.state
        lap = self.laplacian.acceleration(ctx)
        return torch.cat([st.vel / self.velocity_scale, lap / self.laplacian_scale,
                          (ctx.rho / ctx.rho0 - 1).unsqueeze(1)], dim=1)

    def acceleration(self, ctx) -> torch.Tensor:
        return self.net(self.features(ctx).to(self.net[0].weight.dtype)) * self.laplacian_scale


def _scene(spacing, nu):
    scene = make_scene("dam_break_2d", spacing=spacing, width=0.6, height=0.6, tank_length=1.6, tank_height=1.0)
    scene.forces = [Gravity([0.0, -9.81])] + ([LaminarViscosity(nu)] if nu else [])
    return scene


def _solver(gradient):
    return SolverConfig(gradient=gradient, tol_di=1e-10, solver_di="cg", max_iter=500)


def reference(args):
    """The viscous run's fluid positions and velocities at every step ``[T + 1, n, d]``."""
    sim = Simulation(_scene(args.spacing, args.nu_true), source="DI", dt=args.dt, dtype=torch.float64,
                     solver=_solver("adjoint"))
    f = sim.state.fluid
    pos, vel = [sim.state.pos[f]], [sim.state.vel[f]]
    for _ in range(args.steps):
        sim.step()
        pos.append(sim.state.pos[f])
        vel.append(sim.state.vel[f])
    return torch.stack(pos), torch.stack(vel)


def corrected(args, correction, gradient):
    scene = _scene(args.spacing, 0.0)
    if correction is not None:
        scene.forces = scene.forces + [correction]
    return Simulation(scene, source="DI", dt=args.dt, dtype=torch.float64, solver=_solver(gradient))


def run_from(sim, ref_pos, ref_vel, start, steps, dt):
    """``steps`` steps of ``sim`` from the reference state at step ``start``; the fluid's final
    positions and velocities."""
    st = detach(sim).state  # a new window: nothing of the last one's graph carries over
    rows = (st.fluid.nonzero().squeeze(1),)
    sim.state = st.replace(pos=st.pos.index_put(rows, ref_pos[start]), vel=st.vel.index_put(rows, ref_vel[start]))
    f = st.fluid
    sim.t, sim.step_count = start * dt, start
    for _ in range(steps):
        sim.step()
    return sim.state.pos[f], sim.state.vel[f]


def window_loss(pos, vel, ref_pos, ref_vel, end, args):
    """Mean squared position error over the spacing squared, plus the velocity error over
    ``(spacing / window time)`` squared: both O(1) where the run is a spacing off."""
    vel_scale = args.spacing / (args.window * args.dt)
    return ((pos - ref_pos[end]) ** 2).mean() / args.spacing**2 + ((vel - ref_vel[end]) ** 2).mean() / vel_scale**2


def rollout_error(args, correction, ref_pos):
    """RMS position error (in spacings) of a full run from the start, without a graph."""
    sim = corrected(args, correction, "adjoint")
    f = sim.state.fluid
    with torch.no_grad():
        for _ in range(args.steps):
            sim.step()
        return float(((sim.state.pos[f] - ref_pos[-1]) ** 2).sum(1).mean().sqrt()) / args.spacing


class _Recorded:
    """A force that hands on ``weight`` times ``force``'s acceleration and keeps the
    acceleration itself on its fluid rows, once per step."""

    def __init__(self, force, weight):
        self.force, self.weight, self.seen = force, weight, []

    def acceleration(self, ctx):
        a = self.force.acceleration(ctx)
        self.seen.append(a.detach()[ctx.state.fluid])
        return self.weight * a


def against_the_truth(args, correction):
    """The learned acceleration against the viscous term it stands in for, along the reference
    run (the correction recorded with weight 0, so the run is the reference):
    ``|a_learned - a_viscous| / |a_viscous|`` over every fluid particle and step."""
    scene = _scene(args.spacing, 0.0)
    truth, learned = _Recorded(LaminarViscosity(args.nu_true), 1.0), _Recorded(correction, 0.0)
    scene.forces = scene.forces + [truth, learned]
    sim = Simulation(scene, source="DI", dt=args.dt, dtype=torch.float64, solver=_solver("adjoint"))
    with torch.no_grad():
        for _ in range(args.steps):
            sim.step()
    a_true, a_learned = torch.cat(truth.seen), torch.cat(learned.seen)
    return float((a_learned - a_true).norm() / a_true.norm())


def train(args, gradient, ref_pos, ref_vel, scales):
    torch.manual_seed(args.seed)
    correction = LearnedCorrection(2, *scales).double()
    opt = torch.optim.Adam(correction.parameters(), lr=args.lr)
    sim = corrected(args, correction, gradient)
    starts = torch.randint(0, args.steps - args.window + 1, (args.iterations,), generator=torch.Generator().manual_seed(args.seed + 1))
    history, saved = [], []
    t0 = time.perf_counter()
    for it, s in enumerate(starts.tolist()):
        opt.zero_grad()
        with SavedBytes() as count:
            pos, vel = run_from(sim, ref_pos, ref_vel, s, args.window, args.dt)
            loss = window_loss(pos, vel, ref_pos, ref_vel, s + args.window, args)
        loss.backward()
        opt.step()
        history.append(loss.item())
        saved.append(count.bytes)
        if it % 10 == 0 or it == args.iterations - 1:
            print(f"  [{gradient}] iteration {it:4d}: window loss {history[-1]:.4e}", flush=True)
    wall = time.perf_counter() - t0
    return correction, history, wall, max(saved)


def plot(results: dict, path: str) -> None:
    """The window loss per iteration of each run in ``results`` ({label: the --json output}),
    as a PNG (matplotlib, the 'figures' extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for label, res in results.items():
        for mode, row in res["rows"].items():
            ax.semilogy(row["history"], lw=1, ls="-" if mode == "adjoint" else ":", label=f"{label}, {mode}")
    ax.set_xlabel("training iteration")
    ax.set_ylabel("window loss")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--nu-true", type=float, default=0.05, help="the reference's viscosity (m^2/s)")
    ap.add_argument("--spacing", type=float, default=0.1)
    ap.add_argument("--dt", type=float, default=0.002)
    ap.add_argument("--steps", type=int, default=100, help="steps of the reference run")
    ap.add_argument("--window", type=int, default=5, help="steps differentiated through per iteration")
    ap.add_argument("--iterations", type=int, default=200, help="training iterations (Adam)")
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="adjoint,unroll", help="gradient modes to train with, in turn")
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--plot", help="also plot the loss curves to this PNG (needs matplotlib)")
    args = ap.parse_args(argv)
    for name in ("spacing", "dt", "nu_true", "lr"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            ap.error(f"--{name.replace('_', '-')} must be a positive number, got {getattr(args, name)}")
    for name in ("steps", "window", "iterations"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.window > args.steps:
        ap.error(f"--window {args.window} is longer than the reference run (--steps {args.steps})")
    modes = args.modes.split(",")
    if any(m not in ("adjoint", "unroll") for m in modes):
        ap.error(f"--modes takes adjoint and/or unroll, got {args.modes!r}")

    t0 = time.perf_counter()
    ref_pos, ref_vel = reference(args)
    ref_s = time.perf_counter() - t0
    # the flow's scales, for the network's inputs: its largest speed, and the largest
    # Laplacian term the reference's viscosity would see at that speed over a spacing
    velocity_scale = float(ref_vel.norm(dim=-1).max())
    scales = (velocity_scale, velocity_scale / args.spacing**2)
    baseline = rollout_error(args, None, ref_pos)
    print(f"reference: {ref_pos.shape[1]} fluid particles, {args.steps} steps of {args.dt} s ({ref_s:.1f} s); "
          f"the uncorrected run ends {baseline:.3f} spacings (rms) from it")
    rows = {}
    for mode in modes:
        correction, history, wall, saved = train(args, mode, ref_pos, ref_vel, scales)
        error = rollout_error(args, correction, ref_pos)
        first, last = sum(history[:10]) / len(history[:10]), sum(history[-10:]) / len(history[-10:])
        rows[mode] = dict(loss_first10=first, loss_last10=last, rollout_error=error, wall_s=wall,
                          acceleration_error=against_the_truth(args, correction),
                          s_per_iteration=wall / len(history), graph_mib=saved / 2**20, history=history)
    print(f"\n{ref_pos.shape[1]} fluid particles, nu_true {args.nu_true}, {args.iterations} Adam iterations of "
          f"{args.window}-step windows, lr {args.lr}\n")
    print("| gradient | window loss, first 10 | last 10 | full run: rms position error (spacings) | "
          "uncorrected | learned vs viscous acceleration | wall (s) | s / iteration | graph of one iteration (MiB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mode, r in rows.items():
        print(f"| {mode} | {r['loss_first10']:.3e} | {r['loss_last10']:.3e} | {r['rollout_error']:.4f} | "
              f"{baseline:.4f} | {100 * r['acceleration_error']:.1f} % | {r['wall_s']:.1f} | "
              f"{r['s_per_iteration']:.3f} | {r['graph_mib']:.1f} |")
    result = dict(args=vars(args), baseline=baseline, rows=rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    if args.plot:
        plot({f"spacing {args.spacing}": result}, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
