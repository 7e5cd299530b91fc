#!/usr/bin/env python
"""Check the gradient of a run on a scene of your own against central finite differences
(docs/gradients.md): the directional derivative of a random weighting of the final fluid
positions and velocities, along a random direction of the initial velocities (or positions),
by autograd and by central differences at several steps; and the time and memory of the
backward pass against the forward run.

    python scripts/check_gradients.py dam_break_2d --spacing 0.1 --steps 5
    python scripts/check_gradients.py my_scene.yaml --source DI --wrt pos --gradient unroll
"""

from __future__ import annotations

import argparse
import time

import torch

from torchsph import Simulation, SolverConfig, load_scene, make_scene
from torchsph.gradients import finite_difference_check


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="a scene name or a scene file")
    ap.add_argument("--spacing", type=float, help="particle spacing (m); default the scene's")
    ap.add_argument("--source", default="VD+PS")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--dt", type=float, default=0.002)
    ap.add_argument("--wrt", default="vel", choices=["vel", "pos"])
    ap.add_argument("--gradient", default="adjoint", choices=["adjoint", "unroll"])
    ap.add_argument("--tol", type=float, default=1e-10, help="tolerance of every solve (tight: the adjoint is "
                                                              "the derivative of the converged solution)")
    args = ap.parse_args(argv)
    params = {} if args.spacing is None else {"spacing": args.spacing}
    scene = (load_scene(args.scene, params) if args.scene.endswith((".yaml", ".yml", ".json"))
             else make_scene(args.scene, **params))
    solver = SolverConfig(tol_di=args.tol, tol_vd=args.tol, tol_ps=args.tol, max_iter=1000, solver="cg",
                          gradient=args.gradient)

    def build():
        return Simulation(scene, source=args.source, dt=args.dt, solver=solver, dtype=torch.float64)

    base = build()
    f = base.state.fluid
    g = torch.Generator().manual_seed(0)
    wp, wv = (torch.randn(base.state.pos.shape, generator=g, dtype=torch.float64) for _ in range(2))
    direction = torch.randn(base.state.pos.shape, generator=g, dtype=torch.float64) * f.unsqueeze(1)
    if args.wrt == "pos":
        direction *= 0.01 * scene.spacing

    def loss(x):
        sim = build()
        sim.state = sim.state.replace(**{args.wrt: x})
        for _ in range(args.steps):
            sim.step()
        return (sim.state.pos[f] * wp[f]).sum() + (sim.state.vel[f] * wv[f]).sum()

    x0 = getattr(base.state, args.wrt).detach().clone()
    t0 = time.perf_counter()
    with torch.no_grad():
        loss(x0)
    forward = time.perf_counter() - t0
    x = x0.clone().requires_grad_(True)
    t0 = time.perf_counter()
    value = loss(x)
    taped = time.perf_counter() - t0
    t0 = time.perf_counter()
    value.backward()
    backward = time.perf_counter() - t0
    out = finite_difference_check(loss, x0, direction=direction, eps=(1e-5, 1e-6, 1e-7, 1e-8))
    print(f"{scene.describe()}; {args.source}, {args.steps} steps of {args.dt} s, d/d{args.wrt}, gradient "
          f"{args.gradient}")
    print(f"autograd {out['autograd']:.10e}")
    for e, fd in out["finite_difference"].items():
        print(f"central difference, step {e:g}: {fd:.10e}  (relative difference {out['relative_error'][e]:.1e})")
    print(f"time: forward without a graph {forward:.2f} s, with the graph {taped:.2f} s, backward {backward:.2f} s")
    best = min(out["relative_error"].values())
    print("agree" if best < 1e-4 else "DISAGREE: look for a clamp switching near the start (docs/gradients.md)")
    return 0 if best < 1e-4 else 1


if __name__ == "__main__":
    raise SystemExit(main())
