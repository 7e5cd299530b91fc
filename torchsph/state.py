"""Particle state: one set of tensors for one or many scenes (PyG-style ``batch`` vector)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import List, Optional, Sequence

import torch

from ._checks import check_batch, check_field, check_positions

FLUID = 0
BOUNDARY = 1
# in output only (Simulation.particle_types, datasets): a wall particle with prescribed motion
MOVING_WALL = 2


@dataclass
class ParticleState:
    """Positions, velocities and per-particle fields of fluid and boundary particles.

    Fluid and boundary particles share the tensors and are told apart by ``kind``. For a fluid
    particle ``mass`` is its mass ``m``; for a boundary particle it is the Akinci et al. (2012)
    pseudo-mass ``Psi_b = rho0 * V_b``, so that every pair sum runs over all neighbours with the
    same weight ``mass[j]`` (see ``docs/conventions.md``).

    Scenes are concatenated along the particle axis; ``batch[k]`` is the scene of particle k
    (sorted, as in PyTorch Geometric). A single scene has ``batch`` all zeros.
    """

    pos: torch.Tensor  # [N, d] positions (m)
    vel: torch.Tensor  # [N, d] velocities (m/s); zero for static walls
    mass: torch.Tensor  # [N] mass (kg) for fluid, Psi_b = rho0 V_b for boundary
    kind: torch.Tensor  # [N] int8: FLUID (0) or BOUNDARY (1)
    rho: torch.Tensor  # [N] density (kg/m^3)
    p: torch.Tensor  # [N] pressure (Pa); zero for boundary particles
    batch: torch.Tensor  # [N] int64 scene index, sorted

    _TENSORS = ("pos", "vel", "mass", "kind", "rho", "p", "batch")

    @classmethod
    def create(
        cls,
        pos: torch.Tensor,
        mass,
        *,
        vel: Optional[torch.Tensor] = None,
        kind: Optional[torch.Tensor] = None,
        rho: Optional[torch.Tensor] = None,
        p: Optional[torch.Tensor] = None,
        batch: Optional[torch.Tensor] = None,
        rho0: float = 1000.0,
    ) -> "ParticleState":
        """Build a validated state; missing fields get defaults (rest, fluid, ``rho0``, 0 Pa).

        ``mass`` may be a scalar (the same for every particle) or a tensor ``[N]``.
        """
        pos = check_positions(pos)
        n, d = pos.shape
        like = dict(dtype=pos.dtype, device=pos.device)
        mass = torch.as_tensor(mass, **like)
        mass = mass.expand(n).clone() if mass.dim() == 0 else mass
        vel = torch.zeros_like(pos) if vel is None else vel
        kind = torch.full((n,), FLUID, dtype=torch.int8, device=pos.device) if kind is None else kind
        rho = torch.full((n,), float(rho0), **like) if rho is None else rho
        p = torch.zeros(n, **like) if p is None else p
        batch = torch.zeros(n, dtype=torch.long, device=pos.device) if batch is None else batch
        state = cls(pos, vel, mass, kind.to(torch.int8), rho, p, batch)
        state.validate()
        return state

    def validate(self) -> "ParticleState":
        """Check shapes, dtypes, devices and finiteness; raise ``ValueError`` naming the field."""
        check_positions(self.pos, "pos")
        n, d = self.pos.shape
        check_field(self.vel, "vel", n, (d,))
        for name in ("mass", "rho", "p", "kind"):
            check_field(getattr(self, name), name, n)
        for name in ("vel", "mass", "rho", "p"):
            t = getattr(self, name)
            if t.dtype != self.pos.dtype or t.device != self.pos.device:
                raise ValueError(
                    f"{name} is {t.dtype} on {t.device} but pos is {self.pos.dtype} on {self.pos.device}; "
                    "use one dtype and device for the whole state (state.to(...))"
                )
            if n and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} contains NaN or Inf")
        if n and not bool((self.mass > 0).all()):
            raise ValueError("mass must be > 0 for every particle")
        if n and not bool(((self.kind == FLUID) | (self.kind == BOUNDARY)).all()):
            raise ValueError(f"kind must be FLUID ({FLUID}) or BOUNDARY ({BOUNDARY})")
        self.batch = check_batch(self.batch, n, self.pos.device)
        return self

    # ---------------------------------------------------------------------------------------
    @property
    def num_particles(self) -> int:
        return int(self.pos.shape[0])

    @property
    def dim(self) -> int:
        return int(self.pos.shape[1])

    @property
    def num_scenes(self) -> int:
        return int(self.batch[-1].item()) + 1 if self.num_particles else 0

    @property
    def fluid(self) -> torch.Tensor:
        """Boolean mask ``[N]`` of fluid particles."""
        return self.kind == FLUID

    @property
    def boundary(self) -> torch.Tensor:
        """Boolean mask ``[N]`` of boundary particles."""
        return self.kind == BOUNDARY

    def to(self, device=None, dtype=None) -> "ParticleState":
        """A copy on ``device`` with floating fields in ``dtype``."""
        out = {}
        for name in self._TENSORS:
            t = getattr(self, name)
            out[name] = t.to(device=device, dtype=dtype) if t.is_floating_point() else t.to(device=device)
        return ParticleState(**out)

    def detach(self) -> "ParticleState":
        """The same state cut from any autograd graph (no copy)."""
        return ParticleState(**{name: getattr(self, name).detach() for name in self._TENSORS})

    def clone(self) -> "ParticleState":
        return ParticleState(**{name: getattr(self, name).clone() for name in self._TENSORS})

    def index(self, idx: torch.Tensor) -> "ParticleState":
        """The particles ``idx`` (index or boolean mask), fields sliced alike."""
        return ParticleState(**{name: getattr(self, name)[idx] for name in self._TENSORS})

    # ---------------------------------------------------------------------------------------
    @staticmethod
    def collate(states: Sequence["ParticleState"]) -> "ParticleState":
        """Concatenate single- or multi-scene states into one batch; scene indices are renumbered."""
        if len(states) == 0:
            raise ValueError("collate needs at least one state")
        dims = {s.dim for s in states}
        if len(dims) != 1:
            raise ValueError(f"all scenes of a batch must have the same dimension, got {sorted(dims)}")
        fields = {name: [] for name in ParticleState._TENSORS}
        offset = 0
        for s in states:
            for name in ParticleState._TENSORS:
                t = getattr(s, name)
                fields[name].append(t + offset if name == "batch" else t)
            offset += max(s.num_scenes, 1)
        out = ParticleState(**{k: torch.cat(v) for k, v in fields.items()})
        return out.validate()

    def scene_sizes(self) -> List[int]:
        """Particles per scene."""
        return torch.bincount(self.batch, minlength=self.num_scenes).tolist() if self.num_particles else []

    def split(self) -> List["ParticleState"]:
        """The inverse of :meth:`collate`: one state per scene, each with ``batch`` all zeros."""
        out = []
        start = 0
        for size in self.scene_sizes():
            part = {name: getattr(self, name)[start : start + size] for name in self._TENSORS}
            part["batch"] = torch.zeros_like(part["batch"])
            out.append(ParticleState(**part))
            start += size
        return out

    def replace(self, **fields) -> "ParticleState":
        """A shallow copy with some fields replaced."""
        return dataclasses.replace(self, **fields)
