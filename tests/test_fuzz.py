"""Property-based tests (hypothesis): the neighbour search against the brute-force oracle on
adversarial clouds, and every scene, solver and command-line input either runs or gives a
one-line error that names the problem; none dies with another exception."""

import io
import math
from contextlib import redirect_stderr, redirect_stdout

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is not installed (pip install -e '.[test]')")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from conftest import pair_set  # noqa: E402
from test_neighbors import backend_ok  # noqa: E402
from torchsph import SCENES, Domain, Simulation, find_neighbors, make_scene  # noqa: E402
from torchsph.cli import main  # noqa: E402

FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(autouse=True)
def small_memory(monkeypatch):
    """Scenes are built against a 200 MB budget: a huge but valid parameter is refused by the
    memory estimate (what is tested) instead of building gigabytes of particles."""
    import torchsph.scenes as scenes

    monkeypatch.setattr(scenes, "_available_memory", lambda: 200 * 2**20)


@st.composite
def clouds(draw):
    dim = draw(st.sampled_from([2, 3]))
    radius = draw(st.sampled_from([0.1, 0.25, 0.3]))
    n = draw(st.integers(1, 40))
    # coordinates on a grid of radius / 4 (points on cell faces and exactly one radius apart),
    # plus free floats, plus exact duplicates
    grid = st.integers(0, 8).map(lambda k: k * radius / 4)
    free = st.floats(0.0, 2.0, allow_nan=False, width=32)
    pts = draw(st.lists(st.lists(st.one_of(grid, free), min_size=dim, max_size=dim), min_size=n, max_size=n))
    dups = draw(st.lists(st.integers(0, n - 1), max_size=5))
    pts = pts + [pts[k] for k in dups]
    periodic = draw(st.lists(st.booleans(), min_size=dim, max_size=dim))
    scenes = draw(st.integers(1, 3))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    return dim, radius, pts, periodic, scenes, dtype


@pytest.mark.parametrize("backend", ["cell_list", "cell_list_compiled"])
@FUZZ
@given(case=clouds())
def test_neighbor_search_equals_brute_force(backend, case):
    backend_ok(backend)
    dim, radius, pts, periodic, scenes, dtype = case
    pos = torch.tensor(pts, dtype=dtype)
    domain = Domain([0.0] * dim, [2.0] * dim, periodic=periodic) if any(periodic) else None
    if domain is not None:
        pos = domain.wrap(pos)  # points on the upper period boundary wrap to the lower one
    batch = (torch.arange(pos.shape[0]) * scenes // max(pos.shape[0], 1)).long()
    kw = dict(domain=domain, batch=batch)
    ref = find_neighbors(pos, radius, backend="brute_force", **kw)
    got = find_neighbors(pos, radius, backend=backend, **kw)
    assert len(got) == len(ref) and pair_set(got) == pair_set(ref)
    assert bool((batch[got.i] == batch[got.j]).all())


NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-5, 5),
                    st.sampled_from([0, -1, 1e-9, 1e9, 2.5, "fine", True, None]))


def _one_line_value_error(fn):
    try:
        fn()
    except ValueError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg.strip(), msg
        return msg
    return None


@FUZZ
@given(name=st.sampled_from(sorted(SCENES)), key=st.data(), value=NUMBERS)
def test_scene_parameters_build_or_give_a_one_line_error(name, key, value):
    spec = SCENES[name]
    k = key.draw(st.sampled_from(sorted(spec.defaults)))
    params = {"spacing": max(spec.defaults["spacing"], 0.05 if name not in ("corner_dam_3d",) else 0.25), k: value}
    if k == "spacing" and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
            and 0 < value < 0.02:
        params[k] = 0.02  # keep the test fast: tiny spacings are refused by the memory check or slow
    _one_line_value_error(lambda: make_scene(name, **params))


@FUZZ
@given(setting=st.sampled_from(["tol_di", "tol_vd", "omega", "min_iter", "max_iter", "warm_vd", "warm_vd_dense",
                                "residual", "bogus"]), value=NUMBERS)
def test_solver_settings_are_checked_when_given(setting, value):
    """A bad setting is refused by the Simulation's constructor, never inside step()."""
    sim = None

    def build():
        nonlocal sim
        sim = Simulation(make_scene("dam_break_2d", spacing=0.1), source="DI", dt=0.002, solver={setting: value})

    err = _one_line_value_error(build)
    if err is None and setting not in ("max_iter", "min_iter"):
        sim.step()  # accepted settings run


@FUZZ
@given(t_end=NUMBERS, dt=st.one_of(st.none(), NUMBERS), extra=st.sampled_from(
    [[], ["--cfl", "0.3"], ["--set", "g=nan"], ["--set", "width=0.3"], ["--set", "bogus=1"], ["--frame-dt", "0.005"],
     ["--source", "XYZ"], ["--set", "solver.residual=median"], ["--dtype", "float32"]]))
def test_the_command_line_runs_or_gives_a_one_line_error(tmp_path_factory, t_end, dt, extra):
    out = tmp_path_factory.mktemp("cli")
    args = ["run", "dam_break_2d", "--spacing", "0.1", "--out", str(out), "--quiet", "--no-tensorboard", "--overwrite",
            "--t-end", str(t_end)]
    if dt is not None and "--cfl" not in extra:
        args += ["--dt", str(dt)]
    args += extra
    ok = isinstance(t_end, (int, float)) and not isinstance(t_end, bool) and math.isfinite(t_end) and 0 < t_end <= 0.02
    if not ok and isinstance(t_end, (int, float)) and not isinstance(t_end, bool) and math.isfinite(t_end) and t_end > 0.02:
        args[args.index("--t-end") + 1] = "0.01"
    err, std = io.StringIO(), io.StringIO()
    try:
        with redirect_stderr(err), redirect_stdout(std):
            rc = main(args)
    except SystemExit as exc:  # argparse: a usage error is its own one-line message
        rc = exc.code
    assert rc in (0, 1, 2), rc
    text = err.getvalue()
    assert "Traceback" not in text
    if rc == 2:
        assert text.strip().splitlines()[-1].startswith(("torchsph: error:", "usage:", "torchsph run: error:")), text


VALUES = st.one_of(NUMBERS, st.lists(NUMBERS, max_size=4), st.text(max_size=3), st.none(),
                   st.dictionaries(st.sampled_from(["lower", "upper", "center", "radius", "open"]), NUMBERS, max_size=2))


@st.composite
def scene_files(draw):
    """A scene file of shapes with one entry perturbed: a wrong type, a number where a list
    belongs, a shape outside the domain or through the walls, an unknown key."""
    data = {"dim": 2, "spacing": 0.1,
            "fluid": [{"box": {"lower": [0.1, 0.1], "upper": [0.5, 0.5]}}],
            "walls": [{"tank": {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "open": ["top"]}}]}
    where = draw(st.sampled_from(["dim", "spacing", "fluid", "fluid.box", "fluid.box.lower", "fluid.sphere",
                                  "walls", "walls.tank.upper", "domain", "rho0", "on_exit", "time_step", "bogus",
                                  "forces", "clamp_pressure"]))
    value = draw(VALUES)
    if where == "fluid.box":
        data["fluid"][0]["box"] = value
    elif where == "fluid.box.lower":
        data["fluid"][0]["box"]["lower"] = value
    elif where == "fluid.sphere":
        data["fluid"].append({"sphere": {"center": value, "radius": draw(NUMBERS)}})
    elif where == "walls.tank.upper":
        data["walls"][0]["tank"]["upper"] = value
    elif where == "domain":
        data["domain"] = {"lower": [0.0, 0.0], "upper": value}
    else:
        data[where] = value
    return data


@FUZZ
@given(data=scene_files())
def test_scene_files_load_or_give_a_one_line_error(data):
    """Every perturbed scene file loads into a scene that can start, or is refused with a
    one-line SceneFileError naming the file (never another exception)."""
    import json as _json
    import tempfile

    from torchsph.scenes.files import SceneFileError, load_scene

    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/s.json"
        with open(path, "w") as f:
            _json.dump(data, f, allow_nan=True)
        try:
            scene = load_scene(path)
        except SceneFileError as exc:
            assert str(exc).startswith(path) and "\n" not in str(exc).strip(), str(exc)
            return
    Simulation(scene)  # what loads also passes the start checks


@FUZZ
@given(op=st.sampled_from(["density", "pressure_acceleration", "density_rate", "velocity_gradient"]),
       what=st.sampled_from(["mass", "rho", "p", "vel", "kernel_dim", "kernel_h"]),
       form=st.sampled_from(["short", "scalar", "list", "float32", "int", "ok"]))
def test_ops_functions_compute_or_give_a_one_line_error(op, what, form):
    """The ``ops`` building blocks with one input of the wrong length, type, dtype or a kernel
    that does not fit the neighbour list: a one-line ValueError or TypeError, or (inputs that
    fit) the same numbers as with the correct inputs."""
    from torchsph import get_kernel, ops

    torch.manual_seed(0)
    n = 60
    pos = torch.rand(n, 2, dtype=torch.float64)
    kernel = get_kernel("cubic_spline", dim=2, h=0.1)
    nbrs = find_neighbors(pos, kernel.support)
    good = {"mass": torch.full((n,), 0.01, dtype=torch.float64), "rho": torch.full((n,), 1000.0, dtype=torch.float64),
            "p": torch.rand(n, dtype=torch.float64), "vel": torch.rand(n, 2, dtype=torch.float64)}
    gradW = ops.kernel_gradients(nbrs, kernel)

    def call(args, k):
        if op == "density":
            return ops.density(nbrs, args["mass"], k)
        if op == "pressure_acceleration":
            return ops.pressure_acceleration(nbrs, args["mass"], args["rho"], args["p"], gradW)
        if op == "density_rate":
            return ops.density_rate(nbrs, args["mass"], args["vel"], gradW)
        return ops.velocity_gradient(nbrs, args["mass"], args["rho"], args["vel"], gradW)

    args, k = dict(good), kernel
    if what == "kernel_dim":
        k = get_kernel("cubic_spline", dim=3, h=0.1) if form != "ok" else kernel
    elif what == "kernel_h":
        k = get_kernel("cubic_spline", dim=2, h=0.2) if form != "ok" else kernel
    elif form != "ok":
        v = good[what]
        args[what] = {"short": v[:-1], "scalar": 0.5, "list": v.tolist(), "float32": v.float(),
                      "int": v.long()}[form]
    try:
        got = call(args, k)
    except (ValueError, TypeError) as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)
        return
    torch.testing.assert_close(got, call(good, kernel), rtol=0, atol=0)
