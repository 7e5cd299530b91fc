#!/usr/bin/env python
"""Identify a fluid's viscosity from a trajectory by gradient descent through the simulation
(docs/gradients.md): start-up Poiseuille flow between two plates (``poiseuille_2d``), the
target recorded at ``nu_true``, the fit started from ``nu_start``. The loss is the mean squared
velocity difference at every recorded step; its gradient with respect to ``log nu`` comes from
the adjoint pressure solves, and the same fit is repeated with the iterations unrolled, for the
time and memory the adjoint saves.

    python scripts/fit_viscosity.py                  # about a minute here
    python scripts/fit_viscosity.py --iterations 30 --steps 40
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import torch

from torchsph import Simulation, SolverConfig, make_scene
from torchsph.forces.viscosity import LaminarViscosity


def trajectory(nu, steps, dt, spacing, gradient):
    scene = make_scene("poiseuille_2d", spacing=spacing, viscosity=float(nu.detach()) if torch.is_tensor(nu) else nu,
                       dt=dt)
    scene.forces = [f if not isinstance(f, LaminarViscosity) else LaminarViscosity(nu, walls=f.walls, form=f.form)
                    for f in scene.forces]
    sim = Simulation(scene, source="DI", dtype=torch.float64, solver=SolverConfig(gradient=gradient, tol_di=1e-6))
    out = []
    for _ in range(steps):
        sim.step()
        out.append(sim.state.vel[sim.state.fluid])
    return torch.stack(out)


def fit(args, gradient):
    with torch.no_grad():
        target = trajectory(args.nu_true, args.steps, args.dt, args.spacing, gradient)
    log_nu = torch.tensor(math.log(args.nu_start), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([log_nu], lr=args.lr)
    history = []
    t0 = time.perf_counter()
    for it in range(args.iterations):
        opt.zero_grad()
        traj = trajectory(log_nu.exp(), args.steps, args.dt, args.spacing, gradient)
        loss = ((traj - target) ** 2).mean() / (target**2).mean()
        loss.backward()
        opt.step()
        history.append((it, loss.item() if not loss.requires_grad else loss.detach().item(), float(log_nu.detach().exp())))
        print(f"  [{gradient}] iteration {it:3d}: loss {float(loss):.3e}, nu {history[-1][2]:.5f}", flush=True)
    wall = time.perf_counter() - t0
    return history, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nu-true", type=float, default=0.1)
    ap.add_argument("--nu-start", type=float, default=0.03)
    ap.add_argument("--steps", type=int, default=30, help="steps of each trajectory")
    ap.add_argument("--dt", type=float, default=0.002)
    ap.add_argument("--spacing", type=float, default=0.1)
    ap.add_argument("--iterations", type=int, default=25)
    ap.add_argument("--lr", type=float, default=0.15)
    ap.add_argument("--modes", default="adjoint,unroll")
    args = ap.parse_args(argv)
    rows = []
    for gradient in args.modes.split(","):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        history, wall = fit(args, gradient)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        rows.append((gradient, history[-1][2], abs(history[-1][2] / args.nu_true - 1), history[-1][1], wall,
                     wall / args.iterations, (peak - before) / 1024))
    print(f"\nnu_true {args.nu_true}, start {args.nu_start}, {args.steps} steps of {args.dt} s, spacing {args.spacing}, "
          f"{args.iterations} Adam iterations\n")
    print("| gradient | nu found | error | final loss | wall (s) | s / iteration | peak RSS growth (MiB) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.5f} | {100 * r[2]:.2f} % | {r[3]:.2e} | {r[4]:.1f} | {r[5]:.2f} | {r[6]:.0f} |")


if __name__ == "__main__":
    main()
