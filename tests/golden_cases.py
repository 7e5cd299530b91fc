"""Golden runs: short simulations, ``torchsph run`` and ``torchsph generate`` whose outputs are
stored in ``tests/golden/`` so that a reorganisation of the code is proven not to move a result.

    python tests/golden_cases.py --record     # rewrite the stored outputs (after a change of physics)

The cases are run in the **pinned set-up** (:data:`PINNED_ENV`, in a subprocess): one thread,
torch's portable kernels instead of those picked for the CPU (``ATEN_CPU_CAPABILITY=default``),
MKL's CPU-independent code path (``MKL_CBWR=COMPATIBLE``) and the torch loops instead of the
compiled C passes, so that no reduction's order depends on the processor, the thread count or the
C compiler. ``tests/test_golden.py`` compares

* **bit for bit** where the recording's fingerprint (:func:`fingerprint`: torch and numpy
  versions, the architecture, the Python implementation, the processor model and torch's
  kernels for it) is this machine's;
* otherwise within the stated tolerance (:data:`RTOL`, :func:`compare`);
* and always within the tolerance in the **native set-up** (the CPU's own kernels, every thread,
  the compiled passes), which sums in other orders: a check, on one machine, that the tolerance
  holds what another machine's reductions would change.

``docs/conventions.md`` ("Reproducibility") says where bits differ between machines and why.
Record anew only for a change that is meant to change results, and say so in the commit.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN = os.path.join(HERE, "golden")

# statistics compared per step (timings and versions are not results)
_INFO_FIELDS = ("t", "dt", "density_error_avg", "density_max", "volume_ratio", "density_deficit_avg",
                "volume_ratio_full", "ekin", "vmax", "num_fluid", "neighbors_mean", "neighbors_max")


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
            out.setdefault(f"converged_{solve}", []).append(np.asarray(info.converged[solve]))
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


# The set-up in which no reduction depends on the machine (module docstring). The variables are
# read when torch and MKL load, so they are set in the environment of a fresh interpreter.
PINNED_ENV = {
    "ATEN_CPU_CAPABILITY": "default",  # torch's portable kernels: one vector width, no FMA
    "MKL_CBWR": "COMPATIBLE",  # MKL's conditional bitwise reproducibility, its SSE2 path
    "ONEDNN_MAX_CPU_ISA": "SSE41",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "TORCHSPH_NO_COMPILE": "1",  # the torch loops: the C compiler's choices do not enter
}
SETUPS = ("pinned", "native")

# Tolerance of a comparison across machines, relative to the largest magnitude of the array (or
# of the number, in a text). In float64, rounding differences of 1e-16 grow to about 1e-13 over a
# golden run, where a change of a coefficient by 1e-9 moves results by 1e-9 (tested in
# test_golden.py); in float32, the rest flow's velocities carry rounding grown to 2e-5.
RTOL = {np.dtype(np.float64): 1e-10, np.dtype(np.float32): 1e-4}
# Quantities that are zero up to rounding (the residuals and density errors of a fluid at rest,
# relative errors of order 1) compare against this absolute floor.
ATOL_RELATIVE_ERROR = 1e-12
# Neighbour counts include pairs at the support radius, where the kernel is zero: a pair within
# an ulp of the radius can count on one machine and not on another without changing a result.
NEIGHBOR_STATS = ("neighbors_mean", "neighbors_max")
NEIGHBOR_RTOL = 0.01
# Cases whose results carry float32 rounding although stored as float64 (the statistics of a
# float32 run), or float32 output of a float64 run (``torchsph generate``: its metadata's
# acceleration statistics difference float32 positions, and a pressure clamp at the free surface
# can flip for a particle whose pressure is rounding-level).
CASE_RTOL = {"di_hydro_scatter_f32": RTOL[np.dtype(np.float32)], "cli_generate": 1e-3}


def _without_compiled(fn):
    from torchsph import _native

    with _native.compiled_loops(False):
        return fn()


def run_case(name, compiled=False):
    """Case ``name`` in this process: on the torch loops (``compiled=False``, the pinned set-up's)
    or with the compiled passes where a C compiler builds them."""
    return _cases()[name]() if compiled else _without_compiled(_cases()[name])


def names():
    return list(_cases())


def path(name):
    return os.path.join(GOLDEN, f"{name}.npz")


MANIFEST = os.path.join(GOLDEN, "MANIFEST.json")


def _cpu_model() -> str:
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")),
                        platform.processor() or platform.machine())
    except OSError:
        return platform.processor() or platform.machine()


def fingerprint():
    """What the recording's bits are guaranteed for: the binaries, and the processor (its model
    and the kernels torch picks for it). The pinned set-up takes the processor-dependent code
    paths out that we know of, but only a recording of the same processor is a guarantee (a
    library's own dispatch, libm's, numpy's could still differ), so elsewhere the comparison is
    the tolerance's."""
    import platform

    return {"torch": torch.__version__, "numpy": np.__version__, "machine": platform.machine(),
            "python": platform.python_implementation(), "cpu": _cpu_model(),
            "capability": torch.backends.cpu.get_cpu_capability()}


def recorded_fingerprint():
    with open(MANIFEST) as f:
        return json.load(f)["fingerprint"]


def comparison_mode():
    """``"bitwise"`` where the stored runs were recorded on this kind of machine with these
    binaries (:func:`fingerprint`), else ``"tolerance"``."""
    try:
        return "bitwise" if recorded_fingerprint() == fingerprint() else "tolerance"
    except (OSError, KeyError, ValueError):
        return "tolerance"


def setup_env(setup):
    """The environment of a subprocess running the golden cases in ``setup``."""
    env = {k: v for k, v in os.environ.items() if k not in PINNED_ENV}
    if setup == "pinned":
        env.update(PINNED_ENV)
    elif setup != "native":
        raise ValueError(f"unknown set-up {setup!r}: use one of {SETUPS}")
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(HERE)] + env.get("PYTHONPATH", "").split(os.pathsep))
    return env


def run_setup(setup, names_=None, timeout=900):
    """Every case (or ``names_``) in a fresh interpreter in ``setup``: ``{name: {key: array}}``."""
    import subprocess

    names_ = list(names_ or names())
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "runs.npz")
        cmd = [sys.executable, os.path.abspath(__file__), "--dump", out, "--setup", setup, *names_]
        proc = subprocess.run(cmd, env=setup_env(setup), capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"golden cases in the {setup} set-up failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
        with np.load(out) as z:
            res = {}
            for k in z.files:
                case, key = k.split("::", 1)
                res.setdefault(case, {})[key.replace("%", "/")] = z[k]
    return res


def load(name):
    with np.load(path(name)) as z:
        return {k.replace("%", "/"): z[k] for k in z.files}


def _text_numbers(text):
    """The JSON value of a stored text, or ``None`` for plain text."""
    try:
        return json.loads(str(text))
    except ValueError:
        return None


def _compare_json(a, b, where, problems, rtol):
    if isinstance(b, dict):
        if not isinstance(a, dict) or sorted(a) != sorted(b):
            problems.append(f"{where}: keys differ")
            return
        for k in b:
            _compare_json(a[k], b[k], f"{where}.{k}", problems, NEIGHBOR_RTOL if k in NEIGHBOR_STATS else rtol)
    elif isinstance(b, list):
        if not isinstance(a, list) or len(a) != len(b):
            problems.append(f"{where}: lengths differ")
            return
        for n, (x, y) in enumerate(zip(a, b)):
            _compare_json(x, y, f"{where}[{n}]", problems, rtol)
    elif isinstance(b, bool) or isinstance(a, bool) or not isinstance(b, (int, float)):
        if type(a) is not type(b) or a != b:
            problems.append(f"{where}: {a!r} against {b!r}")
    elif isinstance(a, (int, float)):
        if math.isnan(b) or math.isnan(a) or math.isinf(b) or math.isinf(a):
            same = (math.isnan(a) and math.isnan(b)) or a == b
        else:
            same = abs(a - b) <= rtol * abs(b) + ATOL_RELATIVE_ERROR * (abs(b) < 1)
        if not same:
            problems.append(f"{where}: {a!r} against {b!r}")
    else:
        problems.append(f"{where}: {a!r} against {b!r}")


def compare(got, want, mode, case=None):
    """The differences between two runs of a case (``{key: array}``) that ``mode`` does not
    allow: ``"bitwise"`` allows none; ``"tolerance"`` allows, for each float array, a maximum
    difference of ``RTOL * max|want| + ATOL_RELATIVE_ERROR`` (the floor only for dimensionless
    errors and residuals), neighbour statistics within ``NEIGHBOR_RTOL``, integers and plain
    text exact, the numbers of a JSON text as floats. ``case`` names the case for ``CASE_RTOL``."""
    case_rtol = CASE_RTOL.get(case, 0.0)
    if mode not in ("bitwise", "tolerance"):
        raise ValueError(f"unknown comparison mode {mode!r}: use 'bitwise' or 'tolerance'")
    problems = []
    if sorted(got) != sorted(want):
        return [f"keys differ: {sorted(set(got) ^ set(want))}"]
    for key, b in want.items():
        a = np.asarray(got[key])
        if a.shape != b.shape or a.dtype.kind != b.dtype.kind or (a.dtype.kind != "U" and a.dtype != b.dtype):
            problems.append(f"{key}: shape or dtype {a.shape} {a.dtype} against {b.shape} {b.dtype}")
            continue
        if mode == "bitwise":
            # the bytes: -0.0 and 0.0 differ, a NaN equals only the same NaN
            same = a.tobytes() == b.tobytes() if a.dtype.kind in "fc" else np.array_equal(a, b)
            if not same:
                gap = np.nanmax(np.abs(a - b)) if a.dtype.kind in "fc" else "text"
                problems.append(f"{key} differs (max {gap})")
            continue
        if a.dtype.kind in "fc":
            if not np.array_equal(np.isnan(a), np.isnan(b)) or not np.array_equal(np.isposinf(a), np.isposinf(b)) \
                    or not np.array_equal(np.isneginf(a), np.isneginf(b)):
                problems.append(f"{key}: NaN or Inf in other places")
                continue
            finite = np.isfinite(b)
            a, b = np.where(finite, a, 0), np.where(finite, b, 0)
            scale = float(np.abs(b).max()) if b.size else 0.0
            stat = key.split("::")[-1]
            if stat in NEIGHBOR_STATS:
                rtol, atol = NEIGHBOR_RTOL, 0.0
            else:
                rtol = max(RTOL[a.dtype], case_rtol)
                dimensionless = stat.startswith(("residual", "density_error", "volume_ratio", "density_max"))
                atol = ATOL_RELATIVE_ERROR if dimensionless else 0.0
            gap = float(np.abs(a.astype(np.float64) - b).max()) if b.size else 0.0
            if gap > rtol * scale + atol:
                problems.append(f"{key}: max difference {gap:.3g} over {rtol:g} x {scale:.3g} + {atol:g}")
        elif a.dtype.kind in "US":
            x, y = _text_numbers(a), _text_numbers(b)
            if y is None:
                if not np.array_equal(a, b):
                    problems.append(f"{key}: text differs")
            else:
                _compare_json(x, y, key, problems, max(RTOL[np.dtype(np.float64)], case_rtol))
        elif not np.array_equal(a, b):
            problems.append(f"{key} differs")
    return problems


def record():
    """Record every case in the pinned set-up, with the fingerprint of this machine."""
    runs = run_setup("pinned")
    os.makedirs(GOLDEN, exist_ok=True)
    for name in names():
        np.savez_compressed(path(name), **{k.replace("/", "%"): v for k, v in runs[name].items()})
        print(f"recorded {name}: {len(runs[name])} arrays")
    with open(MANIFEST, "w") as f:
        json.dump({"setup": "pinned", "env": PINNED_ENV, "fingerprint": fingerprint()}, f, indent=1, sort_keys=True)
        f.write("\n")


def _dump(out, setup, names_):
    if setup == "pinned":
        torch.set_num_threads(1)
    compiled = setup == "native"
    res = {f"{name}::{k.replace('/', '%')}": np.asarray(v)
           for name in names_ for k, v in run_case(name, compiled=compiled).items()}
    np.savez(out, **res)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(HERE))
    if "--record" in sys.argv:
        record()
    elif "--dump" in sys.argv:
        args = sys.argv[1:]
        out = args[args.index("--dump") + 1]
        setup = args[args.index("--setup") + 1]
        rest = [a for a in args if a not in ("--dump", out, "--setup", setup)]
        _dump(out, setup, rest or names())
    else:
        print(__doc__)
