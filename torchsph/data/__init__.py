"""Training data for learned simulators: randomized scene families, batched generation,
quarantine of blown-up runs, resumable and sharded output, LagrangeBench / GNS / native formats.

The unit of work is one trajectory, written atomically as a native shard
``OUT/shards/<split>/<index>.npz`` (temporary file, then rename). A manifest per rank records
what is complete and what was quarantined (with the reason), so a rerun of the same command
skips finished work. When every shard exists, rank 0 assembles the requested format from the
shards and writes the metadata. Seeds derive from ``(seed, split, index, attempt)``, so the data
do not depend on the batch size, the number of ranks or on interruptions.

Modules: ``families`` (scene families), ``config`` (:class:`GenerateConfig`, seeds),
``manifest`` (shards, manifests, resume), ``generate`` (batched runs, quarantine, ranks,
assembly), ``stats`` (velocity and acceleration statistics), ``formats`` (the format registry:
a writer and a reader per format) and ``dataset`` (:class:`TrajectoryDataset`).
"""

from .config import SPLITS, GenerateConfig, trajectory_rng
from .dataset import TrajectoryDataset, collate
from .families import FAMILIES, Family, register_family
from .formats import FORMAT_REGISTRY, FORMATS, TYPES, Format, get_format
from .generation import assemble, generate
from .manifest import Manifest, merge_manifests
from .paths import load_shard, manifest_path, shard_path
from .stats import moments, statistics, statistics_from_moments

__all__ = [
    "FAMILIES",
    "FORMATS",
    "FORMAT_REGISTRY",
    "Family",
    "Format",
    "GenerateConfig",
    "Manifest",
    "SPLITS",
    "TYPES",
    "TrajectoryDataset",
    "assemble",
    "collate",
    "generate",
    "get_format",
    "load_shard",
    "manifest_path",
    "merge_manifests",
    "moments",
    "register_family",
    "shard_path",
    "statistics",
    "statistics_from_moments",
    "trajectory_rng",
]
