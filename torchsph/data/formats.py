"""Output formats, each registered once as a writer (from the native shards) and a reader.

``assemble`` writes the requested format with :func:`get_format` ``(name).write`` and
``TrajectoryDataset`` reads it back with ``.read``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, List, Tuple

import numpy as np

from .._registry import Registry

from ..io.files import atomic_npz, atomic_text
from .paths import load_shard, shard_path

Trajectories = List[Tuple[np.ndarray, np.ndarray]]  # [(positions [T, N, d], particle types [N])]


@dataclass(frozen=True)
class Format:
    """How one split is written from the native shards and read back."""

    name: str  # the value of ``--format``
    types: Tuple[int, int, int]  # particle types of (fluid, static wall, moving wall)
    write: Callable[[str, str, List[dict], Tuple[int, int, int]], None]  # (out, split, shards, types)
    read: Callable[[str, str, dict], Trajectories]  # (root, split, metadata) -> trajectories
    force_file: bool = False  # also write force.py (the body force as force_fn(r)), as LagrangeBench needs


FORMAT_REGISTRY = Registry("format")


def _register(fmt: Format) -> Format:
    return FORMAT_REGISTRY.add(fmt.name, fmt)


def get_format(name: str) -> Format:
    """The registered format ``name``."""
    return FORMAT_REGISTRY.lookup(name)


def _particle_type(kind: np.ndarray, types: Tuple[int, int, int]) -> np.ndarray:
    """Native kinds (0 fluid, 1 wall, 2 moving wall) as the format's particle types."""
    return np.asarray(types)[np.asarray(kind, dtype=np.int64)]


def write_force_file(out: str, scene) -> None:
    """``force.py`` with ``force_fn(r)``, the scene's body force at position ``r`` (jax.numpy),
    as LagrangeBench's loader requires beside every body-force case (DAM, RPF); nothing for a
    scene without one. Only uniform gravity and the reverse-Poiseuille force are body forces."""
    terms = [f.force_fn_source() for f in scene.forces if callable(getattr(f, "force_fn_source", None))]
    if not terms:
        return
    src = ('"""The external body force of this dataset (m/s^2), as LagrangeBench reads it."""\n\n'
           "import jax.numpy as jnp\n\n\n"
           "def force_fn(r):\n"
           f"    return {' + '.join(terms)}\n")
    atomic_text(os.path.join(out, "force.py"), src)


# LagrangeBench: {split}.h5, groups "00000", ... with particle_type [N] and position [T, N, d]


def _write_lagrangebench(out: str, split: str, shards: List[dict], types: Tuple[int, int]) -> None:
    import h5py

    tmp = os.path.join(out, f"{split}.h5.tmp")
    with h5py.File(tmp, "w") as f:
        for i, sh in enumerate(shards):
            g = f.create_group(f"{i:05d}")
            g.create_dataset("particle_type", data=_particle_type(sh["kind"], types).astype(np.int32),
                             track_times=False)
            g.create_dataset("position", data=sh["position"].astype(np.float32), compression="gzip",
                             track_times=False)
    os.replace(tmp, os.path.join(out, f"{split}.h5"))


def _read_lagrangebench(root: str, split: str, meta: dict) -> Trajectories:
    import h5py

    with h5py.File(os.path.join(root, f"{split}.h5"), "r") as f:
        return [(f[key]["position"][:], f[key]["particle_type"][:]) for key in sorted(f.keys())]


# GNS (DeepMind): {split}.npz, simulation_trajectory_<i> = (position [T, N, d], particle type [N])


def _write_gns(out: str, split: str, shards: List[dict], types: Tuple[int, int]) -> None:
    trajs = {}
    for i, sh in enumerate(shards):
        item = np.empty(2, dtype=object)
        item[0] = sh["position"].astype(np.float32)
        item[1] = _particle_type(sh["kind"], types).astype(np.int64)
        trajs[f"simulation_trajectory_{i}"] = item
    atomic_npz(os.path.join(out, f"{split}.npz"), **trajs)


def _read_gns(root: str, split: str, meta: dict) -> Trajectories:
    trajs = []
    with np.load(os.path.join(root, f"{split}.npz"), allow_pickle=True) as z:
        for key in sorted(z.files, key=lambda k: int(k.rsplit("_", 1)[1])):
            pos, kind = z[key]
            trajs.append((pos, kind))
    return trajs


# native: the shards themselves


def _write_native(out: str, split: str, shards: List[dict], types: Tuple[int, int]) -> None:
    """Nothing to write: the shards are the data."""


def _read_native(root: str, split: str, meta: dict) -> Trajectories:
    trajs = []
    for i in range(meta[f"num_trajs_{split}"]):
        sh = load_shard(shard_path(root, split, i))
        trajs.append((sh["position"], sh["kind"]))
    return trajs


# (LagrangeBench: FLUID 0, SOLID_WALL 1, MOVING_WALL 2; DeepMind GNS: water 5, boundary 3 for any wall)
_register(Format("lagrangebench", (0, 1, 2), _write_lagrangebench, _read_lagrangebench, force_file=True))
_register(Format("gns", (5, 3, 3), _write_gns, _read_gns))
_register(Format("native", (0, 1, 2), _write_native, _read_native))

FORMATS = tuple(FORMAT_REGISTRY)
TYPES = {name: fmt.types for name, fmt in FORMAT_REGISTRY.items()}
