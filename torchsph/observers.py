"""Observers of a simulation: the one protocol for everything that watches the steps (the stats
and frame writers, TensorBoard, progress bars, a user's own code).

An observer is attached with ``Simulation.add_observer(obs)`` and may implement any of the
methods of :class:`Observer` (the defaults do nothing); an object that implements none is
refused. :meth:`Simulation.run` is the one run loop that drives them.
"""

from __future__ import annotations

HOOKS = ("on_start", "wants_history", "on_step", "on_end")


class Observer:
    """Base class with no-op defaults; subclass and override what you need."""

    def on_start(self, sim, t_end: float) -> None:
        """Before :meth:`Simulation.run` takes its first step towards ``t_end``."""

    def wants_history(self, step: int) -> bool:
        """Whether step ``step`` should record the residual of every solver iteration."""
        return False

    def on_step(self, sim, info) -> None:
        """After every step (``info``: its :class:`~torchsph.diagnostics.StepInfo`)."""

    def on_end(self, sim, status: str) -> None:
        """When :meth:`Simulation.run` ends: ``status`` is ``"finished"``, ``"interrupted"`` or
        ``"error"``."""


def check_observer(obs) -> None:
    """An observer must implement at least one hook."""
    if not any(callable(getattr(obs, h, None)) for h in HOOKS):
        raise ValueError(f"{type(obs).__name__} implements none of {', '.join(HOOKS)}; "
                         "subclass torchsph.Observer and override what it needs")


def notify(observers, hook: str, *args) -> None:
    for obs in list(observers):
        fn = getattr(obs, hook, None)
        if fn is not None:
            fn(*args)


def wants_history(observers, step: int) -> bool:
    return any(obs.wants_history(step) for obs in observers if callable(getattr(obs, "wants_history", None)))
