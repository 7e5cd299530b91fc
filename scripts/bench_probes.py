#!/usr/bin/env python
"""The cost of probes: ms per step with ten probes sampled every step against none, measured
side by side (alternating, medians of repeats) on the 2D dam break and the 3D corner dam
(docs/probes.md).

    python scripts/bench_probes.py            # about two minutes here
    python scripts/bench_probes.py --quick    # coarse scenes, a smoke test
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from torchsph import Simulation, make_scene
from torchsph.probes import Probes


def probes_for(dim):
    if dim == 2:
        pts = [[0.2 + 0.2 * k, 0.1] for k in range(6)]
        return ([dict(name=f"p{k}", quantity="pressure", at=x) for k, x in enumerate(pts)]
                + [dict(name="wall", quantity="pressure", at=[3.22, 0.05]), dict(name="g1", quantity="height", at=0.5),
                   dict(name="g2", quantity="height", at=2.0), dict(name="u", quantity="velocity", at=[0.3, 0.3])])
    pts = [[0.2 + 0.1 * k, 0.1, 0.3] for k in range(6)]
    return ([dict(name=f"p{k}", quantity="pressure", at=x) for k, x in enumerate(pts)]
            + [dict(name="g1", quantity="height", at=[0.4, 0.4]), dict(name="g2", quantity="height", at=[1.5, 0.5]),
               dict(name="u", quantity="velocity", at=[0.3, 0.3, 0.3]), dict(name="rho", quantity="density",
                                                                             at=[0.5, 0.2, 0.5])])


def time_steps(scene, with_probes, steps):
    sim = Simulation(scene, source="VD+PS")
    sim.run(0.02)  # past the first steps' warm-up
    if with_probes:
        sim.add_observer(Probes(probes_for(scene.dim)))
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()  # observers sample after each step
    return (time.perf_counter() - t0) / steps * 1e3


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarse scenes and few steps (a smoke test)")
    args = ap.parse_args(argv)
    cases = ((("dam_break_2d", dict(spacing=0.05), 3), ("corner_dam_3d", dict(spacing=0.2), 2)) if args.quick else
             (("dam_break_2d", dict(spacing=0.01), 15), ("corner_dam_3d", dict(spacing=0.02), 5)))
    print(f"load {os.getloadavg()[0]:.2f}, threads {torch.get_num_threads()}")
    print("| scene | particles | ms/step without | ms/step with 10 probes | ratio |")
    print("|---|---|---|---|---|")
    for name, kw, steps in cases:
        scene = make_scene(name, **kw)
        runs = {False: [], True: []}
        for _ in range(1 if args.quick else 3):
            for flag in (False, True):
                runs[flag].append(time_steps(scene, flag, steps))
        a, b = statistics.median(runs[False]), statistics.median(runs[True])
        print(f"| {name} | {scene.num_fluid + scene.num_boundary} | {a:.1f} | {b:.1f} | {b / a:.3f} |")


if __name__ == "__main__":
    main()
