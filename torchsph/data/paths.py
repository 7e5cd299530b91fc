"""Where a dataset's files are, and how a shard is read: the layout every other module of
``torchsph.data`` shares (so that formats, manifests and the generator import it, not each other).

Each trajectory is a native shard ``OUT/shards/<split>/<index>.npz``; a manifest per rank is
``OUT/manifest_rank<r>.json``.
"""

from __future__ import annotations

import os

import numpy as np


def shard_path(out: str, split: str, index: int) -> str:
    """The native shard of trajectory ``index`` of ``split``."""
    return os.path.join(out, "shards", split, f"{index:05d}.npz")


def manifest_path(out: str, rank: int) -> str:
    """The manifest of ``rank``."""
    return os.path.join(out, f"manifest_rank{rank}.json")


def load_shard(path: str) -> dict:
    """The arrays of a shard."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
