"""Shared pieces of the paper-reproduction scripts (repro_*.py): running, saving, plotting."""

from __future__ import annotations

import json
import os
import sys
import time

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)

FIGURES = os.path.join(ROOT, "docs", "figures")
SOURCES = ("DI", "VD", "VD+PS")
COLOURS = {"DI": "#d62728", "VD": "#1f77b4", "VD+PS": "#2ca02c", "VD+PS@0.01": "#9467bd"}


def add_common(ap, *, spacing, fine, t_end):
    ap.add_argument("--spacing", type=float, default=spacing, help=f"particle spacing (m); default {spacing}")
    ap.add_argument("--fine", action="store_true", help=f"the paper's finer resolution (spacing {fine})")
    ap.add_argument("--t-end", type=float, default=t_end, help=f"simulated time (s); default {t_end}")
    ap.add_argument("--sources", default=",".join(SOURCES))
    ap.add_argument("--out", default=FIGURES, help="folder for the PNG figures and the raw numbers (JSON)")
    ap.add_argument("--quiet", action="store_true")
    ap.set_defaults(fine_spacing=fine)


def spacing_of(args):
    return args.fine_spacing if args.fine else args.spacing


def run(sim, t_end, record, *, every_t=0.0, label="", quiet=False):
    """Step ``sim`` to ``t_end``, calling ``record(sim, info)`` after the steps that reach
    each multiple of ``every_t`` (every step if 0). Stops early, with a note, on a blow-up."""
    next_t = sim.t + every_t if every_t > 0 else 0.0  # the start itself is the caller's to record
    t0 = time.perf_counter()
    last_print = 0.0
    status = "finished"
    while sim.t < t_end - 1e-9:
        try:
            info = sim.step_until(min(t_end, next_t) if every_t > 0 else t_end)
        except ValueError as exc:
            status = f"stopped at t = {sim.t:.3f} s: {exc}"
            print(f"{label}: {status}", file=sys.stderr)
            break
        if every_t <= 0 or sim.t >= next_t - 1e-9:
            record(sim, info)
            while next_t <= sim.t + 1e-9:
                next_t += every_t if every_t > 0 else 1e30
        now = time.perf_counter()
        if not quiet and now - last_print > 5:
            print(f"  {label}: t = {sim.t:.3f}/{t_end} s, step {sim.step_count}, {now - t0:.0f} s", file=sys.stderr)
            last_print = now
    return status, time.perf_counter() - t0


def save_json(data, out, name):
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, name)
    with open(path, "w") as f:
        json.dump(data, f, indent=1)
    return path


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
