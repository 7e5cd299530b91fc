#!/usr/bin/env python
"""Time and peak memory of a backward pass through many steps, against the forward run
(docs/performance.md, "Gradients"): a dam break, the gradient of a weighting of the final fluid
positions with respect to the initial velocities, without checkpoints and with
``rollout(..., checkpoint_every=K)``. Each configuration runs in a fresh process, so that its
peak resident memory (``ru_maxrss``) is its own; memory is reported as that peak less the
process's resident memory once the simulation is set up.

    python scripts/bench_gradients.py                       # 200 steps, K = none, 10, 50
    python scripts/bench_gradients.py --steps 400 --every none,20 --spacing 0.05
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _rss_mib() -> float:
    """This process's resident memory now (Linux /proc), MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def one(spacing: float, steps: int, every, source: str, mode: str) -> dict:
    """One configuration in this process: ``mode`` "forward" (no graph) or "backward"."""
    import torch

    from torchsph import Simulation, SolverConfig, make_scene
    from torchsph.gradients import rollout

    torch.manual_seed(0)
    sim = Simulation(make_scene("dam_break_2d", spacing=spacing), source=source, dt=0.002, dtype=torch.float64,
                     solver=SolverConfig(tol_di=1e-8, tol_vd=1e-8, tol_ps=1e-8, solver="cg", max_iter=500))
    f = sim.state.fluid
    weight = torch.randn(sim.state.pos.shape, dtype=torch.float64) * f.unsqueeze(1)
    sim.step()  # warm up: first-call costs out of the timing
    base = _rss_mib()
    t0 = time.perf_counter()
    if mode == "forward":
        with torch.no_grad():
            st = rollout(sim, steps)
        forward, backward = time.perf_counter() - t0, 0.0
    else:
        vel = sim.state.vel.clone().requires_grad_(True)
        sim.state = sim.state.replace(vel=vel)
        st = rollout(sim, steps, checkpoint_every=every)
        loss = (st.pos * weight).sum()
        forward = time.perf_counter() - t0
        t1 = time.perf_counter()
        loss.backward()
        backward = time.perf_counter() - t1
        assert bool(torch.isfinite(vel.grad).all())
    return dict(particles=sim.state.num_particles, fluid=int(f.sum()), forward_s=forward, backward_s=backward,
                peak_mib=_peak_mib() - base)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--spacing", type=float, default=0.05)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--every", default="none,10,50", help="checkpoint intervals to compare (none: no checkpoints)")
    ap.add_argument("--source", default="VD+PS")
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one configuration, print its JSON
    args = ap.parse_args(argv)
    if args.one:
        mode, every = args.one.split(":")
        print(json.dumps(one(args.spacing, args.steps, None if every == "none" else int(every), args.source, mode)))
        return 0
    if not (args.spacing > 0 and args.steps >= 1):
        ap.error("--spacing must be > 0 and --steps >= 1")
    try:
        intervals = [None if e == "none" else int(e) for e in args.every.split(",")]
    except ValueError:
        ap.error(f"--every takes 'none' and positive integers, got {args.every!r}")
    if any(e is not None and e < 1 for e in intervals):
        ap.error(f"--every takes 'none' and positive integers, got {args.every!r}")
    print(f"load: {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    for mode, every in [("forward", None)] + [("backward", e) for e in intervals]:
        cmd = [sys.executable, __file__, "--one", f"{mode}:{every or 'none'}", "--spacing", str(args.spacing),
               "--steps", str(args.steps), "--source", args.source]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r.update(mode=mode, every=every)
        rows.append(r)
        print(f"  {mode} every={every}: {r['forward_s']:.1f} s forward, {r['backward_s']:.1f} s backward, "
              f"peak +{r['peak_mib']:.0f} MiB", flush=True)
    fwd = rows[0]
    print(f"\n{args.source}, dam_break_2d at spacing {args.spacing}: {fwd['particles']} particles "
          f"({fwd['fluid']} fluid), {args.steps} steps, float64\n")
    print("| run | checkpoint every | forward (s) | backward (s) | total / forward without graph | "
          "peak memory above set-up (MiB) | MiB per step per 1000 particles |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        total = (r["forward_s"] + r["backward_s"]) / fwd["forward_s"]
        per = r["peak_mib"] / args.steps / (r["particles"] / 1000)
        print(f"| {'forward, no graph' if r['mode'] == 'forward' else 'forward + backward'} | "
              f"{r['every'] or '-'} | {r['forward_s']:.1f} | {r['backward_s']:.1f} | {total:.2f} | "
              f"{r['peak_mib']:.0f} | {per:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
