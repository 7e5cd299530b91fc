"""Batched generation: simulate trajectories together, quarantine the ones that blow up, split
the work over torch.distributed ranks, and assemble the requested format on rank 0."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from .._version import __version__
from ..io.files import atomic_json, atomic_npz, versions
from ..scenes import make_scene
from ..simulation import Simulation, SimulationDiverged
from .config import SPLITS, GenerateConfig, trajectory_rng
from ..io.progress import Progress
from .families import FAMILIES
from .formats import PAD, check_padding, get_format, write_force_file
from .manifest import Manifest, merge_manifests
from .paths import load_shard, shard_path
from .stats import moments, statistics_from_moments


# ------------------------------------------------------------------------------ simulation


def _blow_up(sim: Simulation, info, cfg: GenerateConfig, n0: List[int]) -> Dict[int, str]:
    """Scenes of the batch that blew up in this step, with the reason."""
    st = sim.state
    bad = {}
    finite = torch.isfinite(st.pos).all(1) & torch.isfinite(st.vel).all(1)
    for k in range(sim.num_scenes):
        rows = st.batch == k
        if not bool(finite[rows].all()):
            bad[k] = "NaN or Inf in the state"
        elif info.num_fluid[k] < n0[k]:
            bad[k] = f"{n0[k] - info.num_fluid[k]} particles left the domain"
        elif not math.isfinite(info.vmax[k]) or info.vmax[k] > cfg.max_speed:
            bad[k] = f"speed {info.vmax[k]:.3g} m/s above max_speed {cfg.max_speed:g}"
        elif info.density_error_avg[k] > cfg.max_density_error:
            bad[k] = f"mean density error {info.density_error_avg[k]:.3g} above {cfg.max_density_error:g}"
    return bad


def _simulate_batch(cfg: GenerateConfig, units, on_frame=None):
    """Simulate the trajectories ``units`` = [(split, index, attempt, params, scene)] together.
    Returns ``{unit position: (arrays, None) or (None, reason)}``."""
    scenes = [u[4] for u in units]
    # a particle leaving is a blow-up of that scene, not of the batch
    # no retries at smaller steps (frames stay write_every * dt apart) and no speed limit of the
    # solver's own: a diverging scene is quarantined below, the others go on
    sim = Simulation(scenes, source=cfg.source, dt=cfg.dt, device=cfg.device, dtype=getattr(torch, cfg.dtype),
                     on_exit="remove", max_retries=0, speed_limit=math.inf)
    alive = list(range(len(units)))  # batch slot k -> unit position
    n0 = [sc.num_fluid for sc in scenes]
    results = {}
    if cfg.relax_steps:
        v0 = sim.state.vel.clone()
        for _ in range(cfg.relax_steps):
            sim.step()
            sim.state.vel = torch.zeros_like(sim.state.vel)
        sim.state.vel = v0
        sim.reset_clock()
    frames = {u: [] for u in alive}

    def snapshot():
        st = sim.state
        for k, u in enumerate(alive):
            rows = st.batch == k
            frames[u].append((st.pos[rows].cpu().numpy().astype(np.float32), st.vel[rows].cpu().numpy().astype(np.float32),
                              st.rho[rows].cpu().numpy().astype(np.float32), st.p[rows].cpu().numpy().astype(np.float32)))

    types = sim.particle_types()
    kinds = [types[sim.state.batch == k].cpu().numpy() for k in range(sim.num_scenes)]
    kinds = {u: kinds[k] for k, u in enumerate(alive)}
    snapshot()
    for f in range(1, cfg.frames):
        done = 0
        while done < cfg.write_every:
            try:
                info = sim.step()
            except SimulationDiverged as exc:  # rolled back to the step's start: drop that scene, redo it
                bad = {exc.scene: f"the solver diverged: {exc}"}
            else:
                done += 1
                bad = _blow_up(sim, info, cfg, [n0[u] for u in alive])
            if bad:
                for k, reason in bad.items():
                    results[alive[k]] = (None, f"{reason} at t = {sim.t:.4g} s")
                if len(bad) == len(alive):
                    return results
                sim.remove_scenes(list(bad))
                alive = [u for k, u in enumerate(alive) if k not in bad]
        snapshot()
        if on_frame:
            on_frame(f + 1)
    for u in alive:
        fr = frames[u]
        results[u] = (dict(position=np.stack([x[0] for x in fr]), velocity=np.stack([x[1] for x in fr]),
                           density=np.stack([x[2] for x in fr]), pressure=np.stack([x[3] for x in fr]),
                           kind=kinds[u]), None)
    return results


# ------------------------------------------------------------------------------ generation


def _dist():
    """(rank, world, owned) from torchrun's environment; initialises torch.distributed if
    needed (``owned``: we did, and must destroy the group at the end)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    owned = False
    if world > 1 and torch.distributed.is_available() and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and os.environ.get("TORCHSPH_DIST_BACKEND") != "gloo" else "gloo"
        torch.distributed.init_process_group(backend)
        owned = True
    return rank, world, owned


def generate(cfg: GenerateConfig, out: str, *, progress: bool = True) -> dict:
    """Generate the dataset of ``cfg`` into ``out`` (resumable; torchrun-aware); returns the summary."""
    rank, world, owned = _dist()
    try:
        return _generate(cfg, out, rank, world, progress)
    finally:
        if owned:
            torch.distributed.destroy_process_group()


def _generate(cfg: GenerateConfig, out: str, rank: int, world: int, progress: bool) -> dict:
    os.makedirs(out, exist_ok=True)
    for split in SPLITS:
        os.makedirs(os.path.join(out, "shards", split), exist_ok=True)
    manifest = Manifest(out, rank, cfg)
    family = FAMILIES.lookup(cfg.family)
    units = [(split, i) for split in SPLITS for i in range(cfg.counts()[split])]
    mine = [u for j, u in enumerate(units) if j % world == rank]
    todo = [u for u in mine if not manifest.done(out, *u)]
    t0 = time.perf_counter()
    total = len(todo)
    finished = 0
    quarantined0 = len(manifest.data["quarantined"])

    bar = Progress(total, enabled=progress, label=f"[rank {rank}] ", unit="trajectories")

    def report(extra=""):
        bar.update(finished, extra)

    report()
    while todo:
        batch = []
        for split, index in todo[: cfg.batch]:
            attempt = manifest.attempt(split, index)
            if attempt >= cfg.max_attempts:
                raise RuntimeError(f"trajectory {split}/{index} blew up {attempt} times; see {manifest.path}")
            params = family.params(trajectory_rng(cfg, split, index, attempt), cfg.spacing)
            batch.append((split, index, attempt, params, make_scene(family.scene, **params)))
        results = _simulate_batch(
            cfg, batch, on_frame=lambda f: report(f"(batch of {len(batch)}: frame {f}/{cfg.frames})"))
        for pos, (split, index, attempt, params, scene) in enumerate(batch):
            arrays, reason = results[pos]
            if arrays is None:
                manifest.quarantine(split, index, attempt, params, reason)
                continue
            atomic_npz(shard_path(out, split, index), **arrays, params=json.dumps(params),
                        spacing=np.array(scene.spacing), lower=np.array(scene.domain.lower),
                        upper=np.array(scene.domain.upper), periodic=np.array(scene.domain.periodic),
                        dt=np.array(cfg.dt), write_every=np.array(cfg.write_every))
            manifest.complete(split, index, attempt, params, int(arrays["kind"].shape[0]))
            todo.remove((split, index))
            finished += 1
        report(f"({len(manifest.data['quarantined']) - quarantined0} quarantined)")
    bar.update(finished, "done", final=True)
    if world > 1:
        torch.distributed.barrier()
    # statistics: each rank's moments of its own train shards, summed over the ranks
    dim = load_shard(shard_path(out, *units[0]))["position"].shape[-1]
    local = moments([load_shard(shard_path(out, sp, i)) for sp, i in mine if sp == "train"], dim)
    if world > 1:
        buf = torch.from_numpy(local)
        torch.distributed.all_reduce(buf)
        local = buf.numpy()
    summary = None
    if rank == 0:
        summary = assemble(cfg, out, world, train_moments=local)
        summary["wall_s"] = time.perf_counter() - t0
        atomic_json(os.path.join(out, "summary.json"), summary, sort_keys=True)
    if world > 1:
        torch.distributed.barrier()
    return summary


# ------------------------------------------------------------------------------ assembly


def _bounds(shards: List[dict]):
    """The dataset's box ``(lower, upper)``: the smallest that holds every member's domain (a
    family may size its domain per member, as the drops do with their height), so that the
    metadata's ``bounds`` hold every particle of every trajectory. A periodic domain is the
    periodic box itself, so its members must share it."""
    lower = np.min([s["lower"] for s in shards], axis=0)
    upper = np.max([s["upper"] for s in shards], axis=0)
    if bool(np.any(shards[0]["periodic"])) and any(
            not (np.array_equal(s["lower"], lower) and np.array_equal(s["upper"], upper)) for s in shards):
        raise ValueError("the members of this periodic family have different domains, and a dataset has one periodic "
                         "box: give the family's scene a fixed domain size")
    return lower, upper


def assemble(cfg: GenerateConfig, out: str, world: int = 1, train_moments: Optional[np.ndarray] = None) -> dict:
    """Merge the ranks' manifests and write the requested format and its metadata.

    ``train_moments``: the statistics' moments summed over the ranks (each rank's own train
    shards); computed here from all train shards when not given."""
    merged = merge_manifests(out, world)
    shards = {split: [load_shard(shard_path(out, split, i)) for i in range(cfg.counts()[split])] for split in SPLITS}
    first = next(s for split in SPLITS for s in shards[split])
    dim = first["position"].shape[-1]
    spacing = float(first["spacing"])
    lower, upper = _bounds([s for split in SPLITS for s in shards[split]])
    size = float(np.max(upper - lower))
    if train_moments is None or train_moments[0, 0].max() == 0:
        train_moments = moments(shards["train"] or shards["valid"] or shards["test"], dim)
    stats = statistics_from_moments(train_moments, size)
    frame_dt = cfg.dt * cfg.write_every
    metadata = {
        "case": cfg.family.upper(),
        "solver": f"torchsph {__version__} IISPH {cfg.source}",
        "dim": dim,
        "dx": spacing,
        "dt": cfg.dt,
        "write_every": cfg.write_every,
        "frame_dt": frame_dt,
        "frame_dt_note": "stored frames are dt * write_every seconds apart",
        "t_end": (cfg.frames - 1) * frame_dt,
        "sequence_length_train": cfg.frames - 1,
        "sequence_length_test": cfg.frames - 1,
        "sequence_length": cfg.frames - 1,
        "num_trajs_train": cfg.train,
        "num_trajs_valid": cfg.valid,
        "num_trajs_test": cfg.test,
        "num_particles_max": int(max(s["kind"].shape[0] for split in SPLITS for s in shards[split])),
        # the real particles of each trajectory (walls too), before a format pads them
        **{f"num_particles_{split}": [int(s["kind"].shape[0]) for s in shards[split]] for split in SPLITS},
        "periodic_boundary_conditions": [bool(x) for x in first["periodic"]],
        "bounds": [[float(lo), float(hi)] for lo, hi in zip(lower, upper)],
        "default_connectivity_radius": 1.5 * spacing,
        **stats,
        "seed": cfg.seed,
        "config": dataclasses.asdict(cfg),
        "config_hash": cfg.hash(),
        "versions": versions(),
        "format": cfg.format,
    }
    fmt = get_format(cfg.format)
    if fmt.pads:
        check_padding(metadata)
        metadata["pad_type"] = PAD
    for split in SPLITS:
        fmt.write(out, split, shards[split], fmt.types, metadata)
    if fmt.force_file:
        write_force_file(out, make_scene(FAMILIES.lookup(cfg.family).scene, **json.loads(str(first["params"]))))
    atomic_json(os.path.join(out, "metadata.json"), metadata, sort_keys=True)
    return dict(family=cfg.family, out=out, format=cfg.format, kept={s: len(shards[s]) for s in SPLITS},
                quarantined=merged["quarantined"], config_hash=cfg.hash())
