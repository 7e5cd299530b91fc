"""Shards and manifests: what is complete and what was quarantined, so that a rerun resumes.

Each trajectory is a native shard ``OUT/shards/<split>/<index>.npz``, written atomically. A
manifest per rank (``OUT/manifest_rank<r>.json``) records the completed and quarantined ones.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING


from ..io.files import atomic_json, versions
from .paths import load_shard, manifest_path, shard_path  # noqa: F401  (the layout, re-exported)

if TYPE_CHECKING:
    from .config import GenerateConfig


class Manifest:
    """Completed and quarantined trajectories of one rank, rewritten after each change."""

    def __init__(self, out: str, rank: int, cfg: "GenerateConfig"):
        self.path = manifest_path(out, rank)
        self.data = {"config": dataclasses.asdict(cfg), "config_hash": cfg.hash(), "versions": versions(),
                     "completed": {}, "quarantined": []}
        if os.path.exists(self.path):
            old = json.load(open(self.path))
            if old.get("config_hash") != cfg.hash():
                mine, theirs = self.data["config"], old.get("config", {})
                changed = [f"--{k.replace('_', '-')} {theirs.get(k)!r} -> {mine[k]!r}" for k in mine
                           if k not in ("batch", "device", "format") and theirs.get(k) != mine[k]]
                raise ValueError(
                    f"{out} holds data made with other settings ({', '.join(changed) or 'an older torchsph'}); "
                    "rerun with its settings to resume it, or use another --out"
                )
            self.data["completed"] = old.get("completed", {})
            self.data["quarantined"] = old.get("quarantined", [])

    def done(self, out: str, split: str, index: int) -> bool:
        """Whether the trajectory is recorded as complete and its shard exists."""
        return f"{split}/{index}" in self.data["completed"] and os.path.exists(shard_path(out, split, index))

    def attempt(self, split: str, index: int) -> int:
        """The next attempt (seed) of the trajectory: the number of times it was quarantined."""
        return sum(1 for q in self.data["quarantined"] if q["split"] == split and q["index"] == index)

    def complete(self, split, index, attempt, params, n):
        self.data["completed"][f"{split}/{index}"] = dict(attempt=attempt, params=params, num_particles=n)
        atomic_json(self.path, self.data, sort_keys=True)

    def quarantine(self, split, index, attempt, params, reason):
        self.data["quarantined"].append(dict(split=split, index=index, attempt=attempt, params=params, reason=reason))
        atomic_json(self.path, self.data, sort_keys=True)


def merge_manifests(out: str, world: int) -> dict:
    """The completed and quarantined trajectories of all ranks."""
    merged = {"completed": {}, "quarantined": []}
    for r in range(world):
        path = manifest_path(out, r)
        if os.path.exists(path):
            m = json.load(open(path))
            merged["completed"].update(m["completed"])
            merged["quarantined"].extend(m["quarantined"])
    return merged
