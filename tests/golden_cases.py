"""Golden runs: short simulations, ``torchsph run`` and ``torchsph generate`` whose outputs are
stored in ``tests/golden/`` and must stay bit-identical on the CPU while code is reorganised.

    python tests/golden_cases.py --record     # rewrite the stored outputs (after a change of physics)

``tests/test_golden.py`` reruns every case and compares array by array. Record anew only for a
change that is meant to change results, and say so in the commit.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN = os.path.join(HERE, "golden")

# statistics compared per step (timings and versions are not results)
_INFO_FIELDS = ("t", "dt", "density_error_avg", "density_max", "volume_ratio", "ekin", "vmax", "num_fluid",
                "neighbors_mean", "neighbors_max")


def _sim_case(scenes, source, steps, **kw):
    import torchsph

    sim = torchsph.Simulation(scenes, source=source, **kw)
    out = {}
    for n in range(steps):
        info = sim.step()
        for name in _INFO_FIELDS:
            out.setdefault(name, []).append(np.asarray(getattr(info, name), dtype=np.float64))
        for solve, its in info.iterations.items():
            out.setdefault(f"iterations_{solve}", []).append(np.asarray(its))
            out.setdefault(f"residual_{solve}", []).append(np.asarray(info.residual[solve]))
    res = {k: np.stack(v) for k, v in out.items()}
    st = sim.state
    for name in ("pos", "vel", "rho", "p", "mass", "batch"):
        res[f"state_{name}"] = getattr(st, name).detach().cpu().numpy()
    return res


def _cases():
    import torchsph

    ms = torchsph.make_scene
    return {
        "di_dam_2d": lambda: _sim_case(ms("dam_break_2d", spacing=0.05), "DI", 12),
        "vd_corner_3d": lambda: _sim_case(ms("corner_dam_3d", spacing=0.2, block=1.0), "VD", 6),
        "vdps_batch_2d": lambda: _sim_case([ms("dam_break_2d", spacing=0.05), ms("drop", spacing=0.05)], "VD+PS", 8),
        "vdps_shear_periodic": lambda: _sim_case(ms("shear_wave", spacing=0.05), "VD+PS", 6),
        "di_hydro_scatter_f32": lambda: _sim_case(ms("hydrostatic", spacing=0.05), "DI", 6, operator="scatter",
                                                  dtype=torch.float32),
        "vdps_drop_3d": lambda: _sim_case(ms("drop", dim=3, spacing=0.08), "VD+PS", 4),
        "cli_run": _cli_run,
        "cli_generate": _cli_generate,
    }


def _cli_run():
    from torchsph.cli import main

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "run")
        rc = main(["run", "dam_break_2d", "--source", "VD+PS", "--spacing", "0.05", "--t-end", "0.06",
                   "--frame-dt", "0.02", "--out", out, "--quiet", "--no-tensorboard"])
        assert rc == 0, rc
        lines = [json.loads(x) for x in open(os.path.join(out, "stats.jsonl"))]
        for line in lines:
            line.pop("ms")
        res = {"stats": np.array(json.dumps(lines, sort_keys=True))}
        with np.load(os.path.join(out, "trajectory.npz")) as z:
            res.update({f"traj_{k}": z[k] for k in z.files})
        summary = json.load(open(os.path.join(out, "summary.json")))
        for key in ("wall_s", "ms_per_step", "ms_per_pressure_solve", "versions", "threads"):
            summary.pop(key)
        res["summary"] = np.array(json.dumps(summary, sort_keys=True))
    return res


def _cli_generate():
    from torchsph.cli import main

    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "data")
        rc = main(["generate", "dam_break_2d", "--out", out, "--train", "2", "--valid", "1", "--test", "1",
                   "--frames", "4", "--write-every", "2", "--batch", "2", "--format", "native", "--quiet",
                   "--spacing", "0.08"])
        assert rc == 0, rc
        res = {}
        for root, _, files in os.walk(out):
            for f in sorted(files):
                path = os.path.join(root, f)
                rel = os.path.relpath(path, out).replace(os.sep, "__")
                if f.endswith(".npz"):
                    with np.load(path) as z:
                        res.update({f"{rel}::{k}": z[k] for k in z.files})
                elif f.endswith(".json") and f not in ("summary.json",) and "manifest" not in f:
                    res[rel] = np.array(open(path).read())
    return res


def run_case(name):
    """Case ``name`` on the sparse-product sums, the torch kernels and the torch wall
    constraint: the compiled passes
    (tested equal to rounding in test_ops.py, test_kernels.py and test_solver.py) exist only where
    a C compiler does, and the stored bits must hold everywhere."""
    from torchsph import boundary, kernels, pairs

    saved = pairs.COMPILED_SUMS, kernels.COMPILED_KERNELS, boundary.COMPILED_WALLS
    pairs.COMPILED_SUMS = kernels.COMPILED_KERNELS = boundary.COMPILED_WALLS = False
    try:
        return _cases()[name]()
    finally:
        pairs.COMPILED_SUMS, kernels.COMPILED_KERNELS, boundary.COMPILED_WALLS = saved


def names():
    return list(_cases())


def path(name):
    return os.path.join(GOLDEN, f"{name}.npz")


def record():
    os.makedirs(GOLDEN, exist_ok=True)
    for name in names():
        res = run_case(name)
        np.savez_compressed(path(name), **{k.replace("/", "%"): v for k, v in res.items()})
        print(f"recorded {name}: {len(res)} arrays")


if __name__ == "__main__":
    if "--record" in sys.argv:
        sys.path.insert(0, os.path.dirname(HERE))
        record()
    else:
        print(__doc__)
