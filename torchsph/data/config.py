"""What to generate (:class:`GenerateConfig`) and the seed of each trajectory."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

from .._checks import check_choice, check_positive
from .families import FAMILIES
from .formats import FORMATS

SPLITS = ("train", "valid", "test")


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate. Each field is part of the config hash stored with the data."""

    family: str
    train: int = 10
    valid: int = 2
    test: int = 2
    frames: int = 50  # stored frames per trajectory (sequence_length = frames - 1)
    write_every: int = 5  # solver steps between stored frames
    dt: float = 0.002  # solver time step (s); frames are dt * write_every apart
    spacing: Optional[float] = None  # None: the family's
    source: str = "VD+PS"
    batch: int = 4  # trajectories simulated at once
    seed: int = 0
    format: str = "lagrangebench"
    device: str = "cpu"
    dtype: str = "float32"
    relax_steps: int = 0  # damped steps at the start (velocities reset), before frame 0
    max_speed: float = 50.0  # quarantine above this speed (m/s)
    max_density_error: float = 0.05  # quarantine above this mean density error
    max_attempts: int = 20  # fresh seeds tried per trajectory before giving up

    def __post_init__(self):
        check_choice("family", self.family, FAMILIES)
        check_choice("format", self.format, FORMATS)
        for name in ("train", "valid", "test"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name} must be >= 0, got {getattr(self, name)}")
        if self.train + self.valid + self.test == 0:
            raise ValueError("nothing to generate: give --train, --valid or --test > 0")
        for name, least, why in (("frames", 2, "a trajectory needs an input and a target frame"),
                                 ("write_every", 1, "solver steps between stored frames"),
                                 ("batch", 1, "trajectories simulated at once")):
            if getattr(self, name) < least:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {least} ({why}), got {getattr(self, name)}")
        check_positive("dt", self.dt)
        if self.relax_steps < 0:
            raise ValueError(f"--relax-steps must be >= 0, got {self.relax_steps}")
        if self.format == "lagrangebench":  # its writer needs h5py: say so before any simulating
            try:
                import h5py  # noqa: F401
            except ImportError:
                raise ValueError("--format lagrangebench needs h5py: pip install h5py "
                                 "(or pip install -e '.[datasets]'), or choose --format native or gns") from None

    def hash(self) -> str:
        """Hash of what determines the data (not of the batch size or device)."""
        d = dataclasses.asdict(self)
        for k in ("batch", "device", "format"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def counts(self) -> Dict[str, int]:
        """Trajectories per split."""
        return {"train": self.train, "valid": self.valid, "test": self.test}


def trajectory_rng(cfg: GenerateConfig, split: str, index: int, attempt: int) -> np.random.Generator:
    """The generator of one attempt at one trajectory: from ``(seed, split, index, attempt)``
    only, so the data do not depend on the batch size, the ranks or interruptions."""
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, SPLITS.index(split), index, attempt]))
