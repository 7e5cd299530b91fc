#!/usr/bin/env python
"""Time and peak memory of a backward pass through many steps, against the forward run
(docs/performance.md, "Gradients"): a dam break, the gradient of a weighting of the final fluid
positions with respect to the initial velocities, without checkpoints and with
``rollout(..., checkpoint_every=K)``. Each configuration runs in a fresh process; memory is the
most it holds allocated while it steps and back-propagates (glibc's ``mallinfo2``, sampled
every millisecond) less what it holds once the simulation is set up and warmed up (Linux).

    python scripts/bench_gradients.py                       # 200 steps, K = none, 10, 50
    python scripts/bench_gradients.py --steps 400 --every none,20 --spacing 0.05
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import subprocess
import sys
import time


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                      "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mallinfo2():
    """glibc's ``mallinfo2`` (glibc 2.33 or later), or None where there is none."""
    try:
        fn = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _MallInfo2
    return fn


MALLINFO2 = _mallinfo2()


def _heap_mib() -> float:
    """The bytes this process holds allocated now (glibc's mallinfo2: the heap's blocks in use
    and the mmapped ones), MiB: torch's CPU tensors are allocated there, and unlike the
    resident memory this drops when they are freed."""
    m = MALLINFO2()
    return (m.uordblks + m.hblkhd) / 2**20


class _PeakHeap:
    """The most memory this process held allocated while the ``with`` block runs, sampled every
    millisecond by a thread."""

    def __enter__(self):
        import threading

        self.peak, self._stop = _heap_mib(), threading.Event()

        def watch():
            while not self._stop.wait(0.001):
                self.peak = max(self.peak, _heap_mib())

        self._thread = threading.Thread(target=watch, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _heap_mib())


def one(spacing: float, steps: int, every, source: str, mode: str) -> dict:
    """One configuration in this process: ``mode`` "forward" (no graph) or "backward"."""
    import torch

    from torchsph import Simulation, SolverConfig, make_scene
    from torchsph.gradients import detach, rollout

    torch.manual_seed(0)
    sim = Simulation(make_scene("dam_break_2d", spacing=spacing), source=source, dt=0.002, dtype=torch.float64,
                     solver=SolverConfig(tol_di=1e-8, tol_vd=1e-8, tol_ps=1e-8, solver="cg", max_iter=500))
    f = sim.state.fluid
    weight = torch.randn(sim.state.pos.shape, dtype=torch.float64) * f.unsqueeze(1)
    # warm up, out of the timing and the memory: first-call costs, and for checkpoints the
    # first torch.utils.checkpoint call of a process, which imports torch._dynamo (seconds, and
    # tens of MiB, once)
    v = sim.state.vel.clone().requires_grad_(True)
    sim.state = sim.state.replace(vel=v)
    (rollout(sim, 1, checkpoint_every=every).pos * weight).sum().backward()
    detach(sim)
    base = _heap_mib()
    with _PeakHeap() as peak:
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
                peak_mib=peak.peak - base)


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
    if MALLINFO2 is None:
        ap.error("this benchmark reads the allocated memory with glibc's mallinfo2 (Linux, glibc 2.33 or later), "
                 "which this system lacks")
    if not (math.isfinite(args.spacing) and args.spacing > 0 and args.steps >= 1):
        ap.error(f"--spacing must be a finite number > 0 and --steps >= 1, got {args.spacing} and {args.steps}")
    from torchsph.pressure import SOURCE_TERMS

    if args.source not in SOURCE_TERMS:
        ap.error(f"unknown --source {args.source!r}; choose from {', '.join(sorted(SOURCE_TERMS))}")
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
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            sys.exit(f"{' '.join(cmd[2:5])} failed:\n{out.stderr[-3000:]}")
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
