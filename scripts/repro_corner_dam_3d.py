#!/usr/bin/env python
"""Paper section 5.3 (figs. 9-12): corner breaking dam in 3D, DI against VD+PS.

A cube of water of 3 m^3 in the corner of a closed 3 x 3 x 3 m box, gravity. Writes the
iterations per step (VD and PS stacked for VD+PS, and DI), the pressure computation time per
step, and the totals with the ratio DI / VD+PS (the paper: 1.6, and fewer total iterations for
VD+PS at every step), as PNG figures and JSON. ``--sources`` takes variants with other VD
tolerances (the paper's "0.01" read literally is ``VD+PS@0.01``), the optional dense-particle
VD warm start (suffix ``:dense``), any other solver setting (suffix ``:KEY=VALUE``), and VD for
its volume loss.

    python scripts/repro_corner_dam_3d.py                  # spacing 0.1 (2,744 particles), 2 s
    python scripts/repro_corner_dam_3d.py --fine           # spacing 0.05 (22,000 particles)
    python scripts/repro_corner_dam_3d.py --sources DI,VD+PS,VD+PS@0.01,VD
    python scripts/repro_corner_dam_3d.py --sources DI,VD+PS@0.01,VD+PS@0.01:dense --residual max --name corner_dam_3d_max_dense
    python scripts/repro_corner_dam_3d.py --sources DI,VD+PS@0.01:dense:warm_ps=0.8 --residual max
    python scripts/repro_corner_dam_3d.py --t-end 0.02 --spacing 0.3 --out /tmp/x   # smoke test
"""

from __future__ import annotations

import argparse
import statistics

import _repro

from torchsph import SOURCE_TERMS, Simulation, make_scene
from torchsph._checks import check_choice
from torchsph.pressure import SolverConfig


def parse_variant(name):
    """``"VD+PS@0.01"`` -> ("VD+PS", {"tol_vd": 0.01}). Suffixes after ``:`` add solver
    settings: ``:dense`` is ``warm_vd_dense = 1.0`` (the full VD warm start on compressed
    particles, docs/solver.md), ``:KEY=VALUE`` any other (``VD+PS@0.01:dense:warm_ps=0.8``)."""
    name, *suffixes = name.split(":")
    solver = {}
    for suffix in suffixes:
        solver.update({"warm_vd_dense": 1.0} if suffix == "dense" else _repro.assignments_or_raise([suffix]))
    if "@" in name:
        name, tol = name.split("@", 1)
        try:
            solver["tol_vd"] = float(tol)
        except ValueError:
            raise ValueError(f"the VD tolerance after '@' must be a number, got {tol!r}") from None
    check_choice("source term", name, SOURCE_TERMS)
    return name, solver or None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _repro.add_common(ap, spacing=0.1, fine=0.05, t_end=2.0, physics="paper")
    ap.set_defaults(sources="DI,VD+PS")
    ap.add_argument("--dt", type=float, default=None, help="fixed step (s); default the scene's CFL step")
    ap.add_argument("--residual", default="mean", choices=["mean", "max"],
                    help="residual norm of the stopping test (the paper's 3D comparison uses the max)")
    ap.add_argument("--name", default="corner_dam_3d", help="file name stem of the outputs")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run every variant this many times, in interleaved rounds, and report the median "
                         "pressure time (the iterations repeat exactly; the times spread on a shared machine); "
                         "the per-step series, the figures and the wall times are those of the last round")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    try:  # every variant's settings are checked before the first run
        variants = {name: parse_variant(name) for name in args.sources.split(",")}
        for source, solver in variants.values():
            SolverConfig.from_dict(dict(solver or {}, residual=args.residual))
    except ValueError as exc:
        ap.error(f"--sources: {exc}")
    h = _repro.spacing_of(args)
    results = {"physics": args.physics, "spacing": h, "t_end": args.t_end, "residual": args.residual,
               "repeat": args.repeat, "runs": {}}
    for k, (name, (source, solver)) in enumerate([item for _ in range(args.repeat) for item in variants.items()]):
        solver = dict(solver or {}, residual=args.residual)
        scene = _repro.with_physics(make_scene("corner_dam_3d", spacing=h), args.physics)
        sim = Simulation(scene, source=source, solver=solver, dt=args.dt)
        series = {"t": [], "dt": [], "iterations": {}, "ms_pressure": [], "ms_total": [], "volume_ratio": [],
                  "density_error_avg": []}

        def record(s, info):
            series["t"].append(s.t)
            series["dt"].append(info.dt)
            for solve, its in info.iterations.items():
                series["iterations"].setdefault(solve, []).append(its[0])
            series["ms_pressure"].append(info.ms["pressure"])
            series["ms_total"].append(info.ms["total"])
            series["volume_ratio"].append(info.volume_ratio[0])
            series["density_error_avg"].append(info.density_error_avg[0])

        round_ = f" (round {k // len(variants) + 1}/{args.repeat})" if args.repeat > 1 else ""
        status, wall = _repro.run(sim, args.t_end, record, label=f"corner dam {name}{round_}", quiet=args.quiet)
        its_total = sum(sum(v) for v in series["iterations"].values())
        repeats = results["runs"].get(name, {}).get("pressure_ms_repeats", []) + [sum(series["ms_pressure"])]
        results["runs"][name] = dict(
            series=series, status=status, wall_s=wall, steps=sim.step_count, num_fluid=scene.num_fluid,
            num_boundary=scene.num_boundary, iterations_total=its_total,
            iterations_per_step=its_total / max(sim.step_count, 1),
            pressure_ms_total=statistics.median(repeats), pressure_ms_repeats=repeats,
        )
    runs = results["runs"]
    if "DI" in runs and "VD+PS" in runs:
        results["ratio_pressure_time_DI_over_VDPS"] = runs["DI"]["pressure_ms_total"] / runs["VD+PS"]["pressure_ms_total"]
        results["ratio_iterations_DI_over_VDPS"] = runs["DI"]["iterations_total"] / runs["VD+PS"]["iterations_total"]
    path = _repro.save_json(results, args.out, f"{args.name}.json")

    plt = _repro.pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, run in runs.items():
        s = run["series"]
        if set(s["iterations"]) == {"VD", "PS"}:
            ax.stackplot(s["t"], s["iterations"]["VD"], s["iterations"]["PS"], alpha=0.35 if "@" in name else 0.6,
                         labels=[f"{name}: VD iterations", f"{name}: PS iterations"])
        else:
            for solve, its in s["iterations"].items():
                ax.plot(s["t"], its, lw=0.8, label=f"{name}: {solve} iterations", color=_repro.COLOURS.get(name))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("iterations per step")
    ax.legend(fontsize=7)
    ax.set_title(f"corner breaking dam, spacing {h:g} m, {args.residual} residual", fontsize=9)
    fig.tight_layout()
    fig.savefig(f"{args.out}/{args.name}_iterations.png", dpi=110)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, run in runs.items():
        ax.plot(run["series"]["t"], run["series"]["ms_pressure"], lw=0.8, label=name, color=_repro.COLOURS.get(name))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("pressure computation per step (ms)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{args.out}/{args.name}_pressure_time.png", dpi=110)
    plt.close("all")
    for name, run in runs.items():
        spread = ""
        if len(run["pressure_ms_repeats"]) > 1:
            spread = f" (median of {len(run['pressure_ms_repeats'])}: " + ", ".join(
                f"{t / 1e3:.1f}" for t in run["pressure_ms_repeats"]) + " s)"
        print(f"{name}: {run['steps']} steps, {run['iterations_per_step']:.2f} iterations/step, pressure "
              f"{run['pressure_ms_total'] / 1e3:.1f} s{spread}, volume ratio {run['series']['volume_ratio'][-1]:.4f}, "
              f"mean density error {100 * statistics.mean(run['series']['density_error_avg']):.3f} %, "
              f"{run['status']}, {run['wall_s']:.0f} s")
    # every DI variant (a lever applied to DI too) against every VD+PS variant
    for base in [n for n, (source, _) in variants.items() if source == "DI"]:
        for name, (source, _) in variants.items():
            if source == "VD+PS":
                run, ref = runs[name], runs[base]
                print(f"{base} / {name}: pressure time {ref['pressure_ms_total'] / run['pressure_ms_total']:.2f}, "
                      f"iterations {ref['iterations_total'] / run['iterations_total']:.2f} (paper: 1.6)")
    print(f"raw numbers: {path}")


if __name__ == "__main__":
    main()
