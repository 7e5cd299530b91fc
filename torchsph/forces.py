"""Non-pressure forces a scene can opt into. A scene lists the forces it uses; none is valid.

A force is an object with ``acceleration(state, ctx) -> [N, d]`` (only fluid rows are used);
``ctx`` carries the step's neighbour list, kernel gradients and densities for forces that need
them. New forces register with :func:`register_force` and are then available by name in scene
definitions and tested through the registry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Sequence, Type

import torch

from ._checks import check_choice

FORCES: Dict[str, Type] = {}


def register_force(name: str) -> Callable[[Type], Type]:
    def deco(cls):
        FORCES[name] = cls
        cls.name = name
        return cls

    return deco


def make_force(name: str, **params):
    """Force ``name`` with its parameters, e.g. ``make_force("gravity", g=[0, -9.81])``."""
    check_choice("force", name, FORCES)
    return FORCES[name](**params)


@register_force("gravity")
@dataclass(frozen=True)
class Gravity:
    """Uniform gravitational acceleration ``g`` (m/s^2), one entry per axis."""

    g: Sequence[float]

    def __post_init__(self):
        object.__setattr__(self, "g", tuple(float(x) for x in self.g))

    def acceleration(self, state, ctx) -> torch.Tensor:
        if len(self.g) != state.dim:
            raise ValueError(f"gravity has {len(self.g)} components but the scene is {state.dim}D")
        g = torch.tensor(self.g, dtype=state.pos.dtype, device=state.pos.device)
        return g.expand_as(state.pos)
