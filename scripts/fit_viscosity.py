#!/usr/bin/env python
"""Identify a fluid's viscosity from a trajectory by gradient descent through the simulation
(docs/gradients.md): a small viscous dam break (``dam_break_2d``), the target recorded at
``nu_true``, the fit started from ``nu_start``. The loss is the mean squared velocity difference
at every step; its gradient with respect to ``log nu`` comes from the adjoint pressure solves
(converged to 1e-10 by conjugate gradients), and the same fit is repeated with the iterations
unrolled, for the time and memory the adjoint saves.

    python scripts/fit_viscosity.py                  # about a minute here
    python scripts/fit_viscosity.py --iterations 30 --steps 40
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from torchsph import Simulation, SolverConfig, make_scene
from torchsph.forces.viscosity import LaminarViscosity
from torchsph.gradients import SavedBytes


def trajectory(nu, steps, dt, spacing, gradient):
    scene = make_scene("dam_break_2d", spacing=spacing, viscosity=float(nu.detach()) if torch.is_tensor(nu) else nu)
    scene.forces = [f if not isinstance(f, LaminarViscosity) else LaminarViscosity(nu, walls=f.walls, form=f.form)
                    for f in scene.forces]
    sim = Simulation(scene, source="DI", dt=dt, dtype=torch.float64,
                     solver=SolverConfig(gradient=gradient, tol_di=1e-10, solver_di="cg", max_iter=500))
    out = []
    for _ in range(steps):
        sim.step()
        out.append(sim.state.vel[sim.state.fluid])
    return torch.stack(out)


def fit(args, gradient):
    with torch.no_grad():
        target = trajectory(args.nu_true, args.steps, args.dt, args.spacing, gradient)
    log_nu = torch.tensor(math.log(args.nu_start), dtype=torch.float64, requires_grad=True)
    # a one-parameter fit: L-BFGS with a line search converges in a few evaluations
    opt = torch.optim.LBFGS([log_nu], lr=1.0, max_iter=args.iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-14)
    history = []
    t0 = time.perf_counter()

    with torch.no_grad():  # the loss in units of its value at the start: L-BFGS's first step is then O(1)
        scale = float(((trajectory(args.nu_start, args.steps, args.dt, args.spacing, gradient) - target) ** 2).mean())

    def closure():
        opt.zero_grad()
        traj = trajectory(log_nu.exp(), args.steps, args.dt, args.spacing, gradient)
        loss = ((traj - target) ** 2).mean() / scale
        loss.backward()
        history.append((len(history), loss.item(), float(log_nu.detach().exp())))
        print(f"  [{gradient}] evaluation {len(history) - 1:3d}: loss {history[-1][1]:.3e}, nu {history[-1][2]:.6f}",
              flush=True)
        return loss

    opt.step(closure)
    history.append((len(history), history[-1][1], float(log_nu.detach().exp())))
    with SavedBytes() as saved:  # the bytes autograd keeps for one evaluation's backward pass
        trajectory(log_nu.exp(), args.steps, args.dt, args.spacing, gradient)
    history.append(saved.bytes)
    wall = time.perf_counter() - t0
    return history, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nu-true", type=float, default=0.1)
    ap.add_argument("--nu-start", type=float, default=0.03)
    ap.add_argument("--steps", type=int, default=30, help="steps of each trajectory")
    ap.add_argument("--dt", type=float, default=0.002)
    ap.add_argument("--spacing", type=float, default=0.1)
    ap.add_argument("--iterations", type=int, default=12, help="L-BFGS iterations at most")
    ap.add_argument("--modes", default="adjoint,unroll")
    args = ap.parse_args(argv)
    rows = []
    for gradient in args.modes.split(","):
        history, wall = fit(args, gradient)
        saved = history.pop()
        evaluations = len(history) - 1
        rows.append((gradient, history[-1][2], abs(history[-1][2] / args.nu_true - 1), history[-1][1], wall,
                     wall / evaluations, saved / 2**20, evaluations))
    print(f"\nnu_true {args.nu_true}, start {args.nu_start}, {args.steps} steps of {args.dt} s, spacing {args.spacing}, "
          f"L-BFGS\n")
    print("| gradient | nu found | error | loss (last evaluation) | evaluations | wall (s) | s / evaluation | "
          "graph of one evaluation (MiB) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.6f} | {100 * r[2]:.3f} % | {r[3]:.2e} | {r[7]} | {r[4]:.1f} | {r[5]:.2f} | {r[6]:.1f} |")


if __name__ == "__main__":
    main()
