"""Scenes from a file (YAML or JSON): fluid blocks and walls from geometric primitives, or a
registered scene with overrides; every registered scene can be written in the same format.

    dim: 2
    spacing: 0.02
    fluid:
      - box: {lower: [0.0122, 0.0122], upper: [0.6, 1.2]}      # a cell-centred lattice in the box
        velocity: [0.0, 0.0]
      - sphere: {center: [1.5, 1.0], radius: 0.15}             # a circle in 2D
    walls:
      - tank: {lower: [0, 0], upper: [3.22, 2.0], open: [top]}  # one layer on the faces of a box
      - sphere: {center: [2.2, 0.3], radius: 0.2}              # an obstacle's surface
    forces:
      - gravity: {g: [0, -9.81]}
      - viscosity: {nu: 0.001}
    clamp_pressure: true
    time_step: {cfl: 0.4, dt_max: 0.004}                      # or {dt: 0.001}
    solver: {tol_di: 0.001}
    on_exit: error

or ``base: {scene: dam_break_2d, params: {spacing: 0.02}}`` with any of ``forces``,
``clamp_pressure``, ``time_step``, ``solver``, ``on_exit`` overriding the scene's. A lattice
box starts half a spacing inside its ``lower`` corner; to rest a block on a wall at ``w`` at rest
density, put ``lower`` at ``w + (gap - 0.5) h`` with gap 1.112 (2D) or 1.098 (3D)
(``geometry.rest_wall_gap``).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Dict, Optional

import torch

from ..boundary import EXIT_POLICIES
from ..domain import Domain
from ..forces import FORCES
from ..pressure import SolverConfig
from . import SCENES, Scene, make_scene
from .geometry import box_walls, lattice

TOP_KEYS = ("name", "dim", "spacing", "rho0", "domain", "fluid", "walls", "forces", "clamp_pressure", "time_step",
            "solver", "on_exit", "base", "probes")
FACES = {"left": (0, 0), "right": (0, 1), "bottom": (1, 0), "top": (1, 1), "back": (2, 0), "front": (2, 1)}


class SceneFileError(ValueError):
    """A scene file that cannot be read: the message names the file, the key and the fix."""


def _read(path: str) -> dict:
    if not os.path.exists(path):
        raise SceneFileError(f"scene file {path} does not exist")
    text = open(path).read()
    if path.endswith((".yaml", ".yml")):
        try:
            import yaml
        except ImportError:
            raise SceneFileError(f"reading {path} needs PyYAML: pip install pyyaml, or write the scene as JSON") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise SceneFileError(f"{path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    elif path.endswith(".json"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SceneFileError(f"{path} is not valid JSON: {exc}") from None
    else:
        raise SceneFileError(f"scene file {path} must end in .yaml, .yml or .json")
    if not isinstance(data, dict):
        raise SceneFileError(f"{path}: the top level must be a mapping of keys ({', '.join(TOP_KEYS)})")
    return data


class _Ctx:
    def __init__(self, path):
        self.path = path

    def err(self, where: str, msg: str):
        return SceneFileError(f"{self.path}: {where}: {msg}")

    def keys(self, d, where, allowed, required=()):
        if not isinstance(d, dict):
            raise self.err(where, f"must be a mapping with keys {', '.join(allowed)}")
        unknown = sorted(set(d) - set(allowed))
        if unknown:
            raise self.err(where, f"unknown key(s) {', '.join(map(repr, unknown))}; valid keys are {', '.join(allowed)}")
        missing = [k for k in required if k not in d]
        if missing:
            raise self.err(where, f"needs {', '.join(map(repr, missing))}")
        return d

    def vec(self, v, where, dim):
        if not (isinstance(v, (list, tuple)) and len(v) == dim and all(isinstance(x, (int, float)) and
                                                                      not isinstance(x, bool) and math.isfinite(x)
                                                                      for x in v)):
            raise self.err(where, f"must be a list of {dim} finite numbers, got {v!r}")
        return [float(x) for x in v]

    def num(self, v, where, positive=True):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 or not positive)):
            raise self.err(where, f"must be a finite number{' > 0' if positive else ''}, got {v!r}")
        return float(v)


def _sphere_points(center, radius, h, dim, surface: bool):
    c = torch.tensor(center, dtype=torch.float64)
    if not surface:
        lo = [x - radius for x in center]
        pts = lattice(lo, [x + radius for x in center], h)
        return pts[(pts - c).norm(dim=1) <= radius]
    if dim == 2:
        n = max(3, int(round(2 * math.pi * radius / h)))
        a = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
        return c + radius * torch.stack([torch.cos(a), torch.sin(a)], 1)
    n = max(4, int(round(4 * math.pi * radius**2 / h**2)))
    k = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * k / n)
    theta = math.pi * (1 + 5**0.5) * k
    return c + radius * torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi),
                                     torch.cos(phi)], 1)


def _shape(ctx, item, where, dim, h, walls: bool):
    kinds = ("box", "sphere") + (("tank",) if walls else ())
    extra = () if walls else ("velocity",)
    ctx.keys(item, where, kinds + extra)
    shapes = [k for k in kinds if k in item]
    if len(shapes) != 1:
        raise ctx.err(where, f"give exactly one shape of {', '.join(kinds)}")
    kind = shapes[0]
    spec = item[kind]
    w = f"{where}.{kind}"
    if kind == "sphere":
        ctx.keys(spec, w, ("center", "radius"), ("center", "radius"))
        pts = _sphere_points(ctx.vec(spec["center"], w + ".center", dim), ctx.num(spec["radius"], w + ".radius"), h, dim,
                             surface=walls)
    else:
        allowed = ("lower", "upper") + (("open",) if kind == "tank" else ())
        ctx.keys(spec, w, allowed, ("lower", "upper"))
        lo, hi = ctx.vec(spec["lower"], w + ".lower", dim), ctx.vec(spec["upper"], w + ".upper", dim)
        if not all(b > a for a, b in zip(lo, hi)):
            raise ctx.err(w, f"upper {hi} must exceed lower {lo} on every axis")
        if walls:
            faces = spec.get("open", []) if kind == "tank" else []
            valid = [f for f, (a, _) in FACES.items() if a < dim]
            bad = [f for f in faces if f not in valid]
            if bad:
                raise ctx.err(w + ".open", f"unknown face(s) {bad}; valid faces are {', '.join(valid)}")
            pts = box_walls(lo, hi, h, open_faces=[FACES[f] for f in faces])
        else:
            pts = lattice(lo, hi, h)
    vel = None
    if not walls:
        v = ctx.vec(item.get("velocity", [0.0] * dim), where + ".velocity", dim)
        vel = torch.tensor(v, dtype=torch.float64).expand_as(pts).clone()
    return pts, vel


def _shape_count(item, dim, h, walls: bool) -> float:
    """About how many particles a shape of the file makes (0 where it is malformed: building it
    then says what is wrong): volumes / h^d for fluid, surfaces / h^(d-1) for walls."""
    try:
        (kind,) = [k for k in ("box", "tank", "sphere") if k in item]
        spec = item[kind]
        if kind == "sphere":
            r = float(spec["radius"])
            if walls:
                return (2 * math.pi * r if dim == 2 else 4 * math.pi * r * r) / h ** (dim - 1)
            return (math.pi * r * r if dim == 2 else 4 / 3 * math.pi * r**3) / h**dim
        size = [max(float(b) - float(a), 0.0) for a, b in zip(spec["lower"], spec["upper"])]
        if not walls:
            return math.prod(s / h for s in size)
        # every face of the box, as if none were open
        return sum(2 * math.prod(size[:a] + size[a + 1:]) for a in range(dim)) / h ** (dim - 1)
    except (KeyError, TypeError, ValueError, OverflowError):
        return 0.0


def _check_size(ctx, data, dim, h) -> None:
    """Refuse, before building any particle, a file whose particles would not fit in memory."""
    from . import memory_shortfall

    walls = data.get("walls") if isinstance(data.get("walls"), list) else []  # a bad walls: building says so
    items = [(item, False) for item in data["fluid"]] + [(item, True) for item in walls]
    n = sum(_shape_count(item, dim, h, walls) for item, walls in items if isinstance(item, dict))
    too_big = memory_shortfall(n, dim, h)
    if too_big:
        raise ctx.err("spacing", f"at spacing {h:g} the shapes would make {too_big}, or smaller shapes")


def _forces(ctx, items, dim):
    if not isinstance(items, list):
        raise ctx.err("forces", "must be a list of {name: {parameters}}")
    out = []
    for k, item in enumerate(items):
        where = f"forces[{k}]"
        if not (isinstance(item, dict) and len(item) == 1):
            raise ctx.err(where, f"must be one force as {{name: {{parameters}}}}; forces are {', '.join(sorted(FORCES))}")
        (name, params), = item.items()
        if name not in FORCES:
            raise ctx.err(where, f"unknown force {name!r}; valid forces are {', '.join(sorted(FORCES))}")
        try:
            out.append(FORCES[name](**(params or {})))
        except TypeError as exc:
            raise ctx.err(where, f"bad parameters for {name!r}: {exc}") from None
        except ValueError as exc:
            raise ctx.err(where, str(exc)) from None
    return out


def _time_step(ctx, ts):
    ctx.keys(ts, "time_step", ("dt", "cfl", "dt_max"))
    if "dt" in ts and "cfl" in ts:
        raise ctx.err("time_step", "give dt (a fixed step) or cfl with dt_max (an adaptive step), not both")
    if "cfl" in ts and "dt_max" not in ts:
        raise ctx.err("time_step", "an adaptive step (cfl) needs dt_max, the step used while the fluid is at rest")
    return {k: ctx.num(v, f"time_step.{k}") for k, v in ts.items()}


def scene_from_dict(data: Dict[str, Any], path: str = "<scene>") -> Scene:
    """The :class:`Scene` a scene description (the parsed file) describes."""
    ctx = _Ctx(path)
    ctx.keys(data, "top level", TOP_KEYS)
    if "base" in data:
        base = ctx.keys(data["base"], "base", ("scene", "params"), ("scene",))
        if base["scene"] not in SCENES:
            raise ctx.err("base.scene", f"unknown scene {base['scene']!r}; valid scenes are {', '.join(sorted(SCENES))}")
        geometry = [k for k in ("dim", "spacing", "fluid", "walls", "domain", "rho0") if k in data]
        if geometry:
            raise ctx.err("base", f"{', '.join(geometry)} come from the base scene; set them in base.params instead")
        try:
            scene = make_scene(base["scene"], **(base.get("params") or {}))
        except (ValueError, TypeError) as exc:
            raise ctx.err("base.params", str(exc)) from None
        if "name" in data:
            scene.name = str(data["name"])
    else:
        for key in ("dim", "spacing", "fluid"):
            if key not in data:
                raise ctx.err("top level", f"needs {key!r} (or a base scene: base: {{scene: NAME}})")
        dim = data["dim"]
        if isinstance(dim, bool) or dim not in (2, 3):
            raise ctx.err("dim", f"must be 2 or 3, got {dim!r}")
        dim = int(dim)
        h = ctx.num(data["spacing"], "spacing")
        if not isinstance(data["fluid"], list) or not data["fluid"]:
            raise ctx.err("fluid", "must be a non-empty list of shapes (box, sphere)")
        _check_size(ctx, data, dim, h)
        parts = [_shape(ctx, item, f"fluid[{k}]", dim, h, walls=False) for k, item in enumerate(data["fluid"])]
        fluid = torch.cat([p for p, _ in parts])
        vel = torch.cat([v for _, v in parts])
        if fluid.shape[0] == 0:
            raise ctx.err("fluid", f"the shapes hold no particle at spacing {h:g}; enlarge them or use a smaller spacing")
        walls = data.get("walls") or []
        if not isinstance(walls, list):
            raise ctx.err("walls", "must be a list of shapes (tank, box, sphere)")
        wall_pts = [_shape(ctx, item, f"walls[{k}]", dim, h, walls=True)[0] for k, item in enumerate(walls)]
        wall = torch.cat(wall_pts) if wall_pts else torch.empty((0, dim), dtype=torch.float64)
        if wall.shape[0]:  # walls shared by two shapes appear once
            wall = torch.unique(torch.round(wall / (1e-6 * h)), dim=0) * (1e-6 * h)
        if "domain" in data:
            dom = ctx.keys(data["domain"], "domain", ("lower", "upper", "periodic"), ("lower", "upper"))
            try:
                domain = Domain(ctx.vec(dom["lower"], "domain.lower", dim), ctx.vec(dom["upper"], "domain.upper", dim),
                                dom.get("periodic"))
            except ValueError as exc:
                raise ctx.err("domain", str(exc)) from None
        else:  # the walls' (or fluid's) bounding box with a margin, twice the height above
            allp = torch.cat([fluid, wall])
            lo, hi = allp.min(0).values - 4 * h, allp.max(0).values + 4 * h
            hi[1] = hi[1] + (hi[1] - lo[1])
            domain = Domain(lo.tolist(), hi.tolist())
        scene = Scene(name=data.get("name", os.path.splitext(os.path.basename(path))[0]), params={}, spacing=h,
                      domain=domain, fluid_pos=fluid, fluid_vel=vel, boundary_pos=wall, forces=[],
                      clamp_pressure=True, rho0=ctx.num(data.get("rho0", 1000.0), "rho0"))
        if "time_step" not in data:
            scene.cfl, scene.dt_max = 0.4, 0.4 * h / math.sqrt(9.81 * max(float(fluid[:, 1].max() - fluid[:, 1].min()), h))
    if "forces" in data:
        scene.forces = _forces(ctx, data["forces"], scene.dim)
    if "clamp_pressure" in data:
        if not isinstance(data["clamp_pressure"], bool):
            raise ctx.err("clamp_pressure", f"must be true or false, got {data['clamp_pressure']!r}")
        scene.clamp_pressure = data["clamp_pressure"]
    if "time_step" in data:
        ts = _time_step(ctx, data["time_step"])
        if "dt" in ts:
            scene.dt, scene.cfl = ts["dt"], None
        elif "cfl" in ts:
            scene.dt, scene.cfl = None, ts["cfl"]
        scene.dt_max = ts.get("dt_max", scene.dt_max)
    if "on_exit" in data:
        if data["on_exit"] not in EXIT_POLICIES:
            raise ctx.err("on_exit", f"must be 'error' or 'remove', got {data['on_exit']!r}")
        scene.on_exit = data["on_exit"]
    if "probes" in data:
        from ..probes import parse_probes

        try:
            parse_probes(data["probes"], scene.dim)
        except ValueError as exc:
            raise ctx.err("probes", str(exc)) from None
        scene.probes = list(data["probes"])
    if "solver" in data:
        try:
            SolverConfig.from_dict(data["solver"])
        except (ValueError, TypeError) as exc:
            raise ctx.err("solver", str(exc)) from None
        scene.solver = dict(data["solver"])
    return scene


# the top-level keys of a file that an override (``--set KEY=VALUE``) may replace
OVERRIDABLE = ("spacing", "rho0", "on_exit", "clamp_pressure", "name")


def apply_overrides(data: dict, path: str, overrides: dict) -> dict:
    """``data`` with ``overrides`` (``torchsph run FILE --spacing/--set``) applied: a file with a
    base scene passes them to the base scene's parameters (``on_exit`` stays the file's own key);
    a file of shapes takes its own top-level keys (``OVERRIDABLE``)."""
    data = dict(data)
    if "base" in data and set(overrides) - {"on_exit"}:
        _drop_derived(data)
    for key, value in overrides.items():
        if "base" in data and key not in ("on_exit", "name"):
            base = dict(data["base"]) if isinstance(data["base"], dict) else data["base"]
            if isinstance(base, dict):
                base["params"] = {**(base.get("params") or {}), key: value}
            data["base"] = base
        elif key in OVERRIDABLE:
            data[key] = value
        else:
            hint = " (for removing the fluid that leaves the domain: --set on_exit=remove)" if key == "remove_outside" else ""
            raise SceneFileError(f"--set {key} does not apply to the scene file {path}: a file of shapes takes "
                                 f"{', '.join(OVERRIDABLE)}{hint}; edit the file for the rest")
    return data


def _drop_derived(data: dict) -> None:
    """Drop the keys of a base-scene file that only spell out what its base scene derives from
    its parameters (as ``torchsph scenes --dump`` writes them: forces, clamping, time step), so
    that an override of a parameter (the spacing, ``g``) reaches them; keys edited by hand stay."""
    base = data.get("base")
    if not (isinstance(base, dict) and base.get("scene") in SCENES):
        return
    try:
        derived = dump_scene(base["scene"], **(base.get("params") or {}))
    except (ValueError, TypeError):
        return  # building the scene says what is wrong
    for key in ("forces", "time_step", "clamp_pressure"):
        if key in data and json.dumps(data[key], sort_keys=True) == json.dumps(derived[key], sort_keys=True):
            del data[key]


def load_scene(path: str, overrides: Optional[Dict[str, Any]] = None) -> Scene:
    """The scene described by a YAML (``.yaml``, ``.yml``) or JSON (``.json``) file, with
    ``overrides`` (``{key: value}``, :func:`apply_overrides`); errors are
    :class:`SceneFileError` (a ``ValueError``) naming the key and the fix."""
    scene = scene_from_dict(apply_overrides(_read(path), path, overrides or {}), path)
    scene.source_file = path
    try:
        scene.check()
    except ValueError as exc:
        raise SceneFileError(f"{path}: {exc}") from None
    return scene


def _force_entry(force) -> dict:
    import dataclasses

    return {force.name: {f.name: (list(v) if isinstance(v, tuple) else v)
                         for f in dataclasses.fields(force) for v in [getattr(force, f.name)]}}


def dump_scene(name: str, **params) -> dict:
    """Registered scene ``name`` in the file format (a base scene with its forces, clamping and
    time step spelled out): ``load_scene`` of it builds the same particles."""
    scene = make_scene(name, **params)
    ts = {"dt": scene.dt} if scene.dt is not None else {"cfl": scene.cfl, "dt_max": scene.dt_max}
    return {"base": {"scene": name, "params": dict(scene.params)},
            "forces": [_force_entry(f) for f in scene.forces],
            "clamp_pressure": bool(scene.clamp_pressure), "time_step": {k: v for k, v in ts.items() if v is not None},
            "on_exit": scene.on_exit}


def to_text(data: dict, fmt: str = "yaml") -> str:
    if fmt == "yaml":
        try:
            import yaml

            return yaml.safe_dump(data, sort_keys=False)
        except ImportError:
            pass
    return json.dumps(data, indent=1)
