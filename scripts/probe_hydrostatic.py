#!/usr/bin/env python
"""Pressure probes in a resting tank against hydrostatics (docs/probes.md): a column of probes
at x = W/2 against ``rho0 g (H - y)``, the floor probe (a wall point) against ``rho0 g H``, the
gauge against the depth and the floor's force against the weight, for DI and VD+PS with each
boundary model, after 1 s of settling (means over its last 0.5 s).

    python scripts/probe_hydrostatic.py          # about a minute here
    python scripts/probe_hydrostatic.py --spacing 0.1 --t-end 0.1   # a smoke test
"""

from __future__ import annotations

import numpy as np

from torchsph import Simulation, make_scene
from torchsph.probes import Probes

G, RHO0, DEPTH, WIDTH, SPACING = 9.81, 1000.0, 1.0, 0.5, 0.025
LEVELS = [0.1, 0.3, 0.5, 0.7, 0.9]


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=SPACING)
    ap.add_argument("--t-end", type=float, default=1.0, help="settling time (s); the means are over its second half")
    args = ap.parse_args(argv)
    spacing, t_end = args.spacing, args.t_end
    print(f"hydrostatic tank {WIDTH} m wide, {DEPTH} m deep, spacing {spacing} m; means over t = {t_end / 2:g}-{t_end:g} s\n")
    print("| source | walls | " + " | ".join(f"p / rho g (H - y) at y = {y}H" for y in LEVELS)
          + " | floor probe / rho g H | gauge - H (spacings) | floor force / weight | result |")
    print("|---|---|" + "---|" * (len(LEVELS) + 4))
    for source in ("DI", "VD+PS"):
        for walls in ("akinci", "mirror"):
            scene = make_scene("hydrostatic", depth=DEPTH, width=WIDTH, spacing=spacing)
            bottom = float(scene.fluid_pos[:, 1].min()) - 0.5 * spacing  # the fluid's lower face
            probes = [dict(name=f"p{k}", quantity="pressure", at=[WIDTH / 2, bottom + y * DEPTH])
                      for k, y in enumerate(LEVELS)]
            probes += [dict(name="floor", quantity="pressure", at=[WIDTH / 2, 0.0]),
                       dict(name="gauge", quantity="height", at=WIDTH / 2),
                       dict(name="F", quantity="force", at=[[-1.0, -1.0], [WIDTH + 1.0, 0.001]])]
            sim = Simulation(scene, source=source, boundary_model=walls)
            obs = Probes(probes, every=5)
            sim.add_observer(obs)
            try:
                sim.run(t_end)
                status = "ran"
            except ValueError as exc:
                status = f"stopped at t = {sim.t:.2f} s ({str(exc).split(';')[0][:60]})"
            rows = np.array([r for r in obs.rows if r[0] >= t_end / 2]) if sim.t >= t_end else np.array(obs.rows[-1:])
            mean = rows.mean(0)
            weight = float(sim.state.mass[sim.state.fluid].sum()) * G
            ratios = [mean[1 + k] / (RHO0 * G * (1 - y) * DEPTH) for k, y in enumerate(LEVELS)]
            floor = mean[1 + len(LEVELS)] / (RHO0 * G * DEPTH)
            gauge = (mean[2 + len(LEVELS)] - (bottom + DEPTH)) / spacing
            force = -mean[4 + len(LEVELS)] / weight
            print(f"| {source} | {walls} | " + " | ".join(f"{r:.3f}" for r in ratios)
                  + f" | {floor:.3f} | {gauge:+.2f} | {force:.4f} | {status} |", flush=True)


if __name__ == "__main__":
    main()
