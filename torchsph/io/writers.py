"""The writers of a run folder as observers of :meth:`Simulation.run`: ``stats.jsonl`` (a line
per step, flushed as written), ``trajectory.npz`` (fluid frames) and the run's totals for
``summary.json``; and the progress bar."""

from __future__ import annotations

import json
import os
from typing import Optional

import numpy as np

from ..observers import Observer
from .files import atomic_npz, reopen_after
from .progress import Progress


class StatsWriter(Observer):
    """Appends scene 0's :meth:`StepInfo.scene` of every step to a JSON-lines file;
    ``keep_lines``: a resumed run keeps that many lines (the steps up to its checkpoint) and
    appends after them, so no step is missing or written twice."""

    def __init__(self, path: str, keep_lines: Optional[int] = None):
        if keep_lines is None:
            self.file = open(path, "w")
            return
        self.file = reopen_after(path, keep_lines, "step lines", "statistics")

    def on_step(self, sim, info):
        self.file.write(json.dumps(info.scene(0)) + "\n")
        self.file.flush()

    def close(self):
        self.file.close()


class RunTotals(Observer):
    """Iterations, unconverged solves and phase times summed over the steps of a run."""

    def __init__(self, solves):
        self.steps = 0
        self.iterations = {name: 0 for name in solves}
        self.unconverged = {name: 0 for name in solves}  # steps that ended at max_iter
        self.ms = {}
        self.last = None
        self.retried = 0  # steps that were rolled back and retried with a smaller step

    def state(self) -> dict:
        return {"steps": self.steps, "iterations": dict(self.iterations), "unconverged": dict(self.unconverged),
                "ms": dict(self.ms), "last": self.last, "retried": self.retried}

    def restore(self, state: dict) -> None:
        self.steps, self.last, self.retried = state["steps"], state["last"], state.get("retried", 0)
        self.iterations, self.unconverged, self.ms = state["iterations"], state["unconverged"], state["ms"]

    def on_step(self, sim, info):
        self.steps += 1
        self.last = info
        self.retried += info.retries > 0
        for name, its in info.iterations.items():
            self.iterations[name] += its[0]
            self.unconverged[name] += not info.converged[name][0]
        for name, v in info.ms.items():
            self.ms[name] = self.ms.get(name, 0.0) + v


class FrameRecorder(Observer):
    """Scene 0's fluid at the start, the first state at or after each multiple of ``frame_dt``
    (the steps are not changed for it), and the end, written to ``trajectory.npz`` (:meth:`write`)."""

    def __init__(self, frame_dt: float):
        self.frame_dt = frame_dt
        self.next = None
        self.t, self.pos, self.vel, self.rho, self.p = [], [], [], [], []
        self.sim = None

    def on_start(self, sim, t_end):
        self.sim = sim
        if not self.t:
            self.add(sim)
            self.next = sim.t + self.frame_dt

    def state(self) -> dict:
        return {"next": self.next, **{k: list(getattr(self, k)) for k in ("t", "pos", "vel", "rho", "p")}}

    def restore(self, state: dict) -> None:
        self.next = state["next"]
        for k in ("t", "pos", "vel", "rho", "p"):
            setattr(self, k, list(state[k]))

    def on_step(self, sim, info):
        if self.next is not None and sim.t >= self.next - 1e-9 * self.frame_dt:
            self.add(sim)
            self.next += self.frame_dt

    def on_end(self, sim, status):
        if not self.t or self.t[-1] < sim.t:
            self.add(sim)

    def add(self, sim):
        st = sim.state
        f = st.fluid & (st.batch == 0)
        self.t.append(sim.t)
        for name in ("pos", "vel", "rho", "p"):
            getattr(self, name).append(getattr(st, name)[f].detach().cpu().numpy().astype(np.float32))

    def write(self, path: str, sim=None):
        sim = sim if sim is not None else self.sim
        if not self.t or sim is None:
            return
        arrays = {name: getattr(self, name) for name in ("pos", "vel", "rho", "p")}
        sizes = {a.shape[0] for a in arrays["pos"]}
        if len(sizes) > 1:  # particles were removed: keep the frames rectangular with NaN rows
            n = max(sizes)
            arrays = {k: [np.concatenate([a, np.full((n - a.shape[0],) + a.shape[1:], np.nan, a.dtype)]) for a in v]
                      for k, v in arrays.items()}
        scene = sim.scenes[0]
        st = sim.state
        atomic_npz(
            path,
            t=np.array(self.t),
            **{k: np.stack(v) for k, v in arrays.items()},
            boundary_pos=st.pos[st.boundary & (st.batch == 0)].cpu().numpy().astype(np.float32),
            box=np.array([scene.domain.lower, scene.domain.upper]),
            spacing=np.array(scene.spacing),
        )


class ProgressBar(Observer):
    """:class:`Progress` over the simulated time, with the iterations and vmax of each step."""

    def __init__(self, t_end: float, enabled: bool = True, stream=None):
        self.t_end, self.enabled, self.stream = t_end, enabled, stream
        self.bar = None

    def on_start(self, sim, t_end):
        # counted like the summary: from the run's start, also when it was resumed
        self.bar = Progress(self.t_end, stream=self.stream, enabled=self.enabled, label="", unit="s", start=sim.t)

    def on_step(self, sim, info):
        if self.bar is None:  # stepped without Simulation.run
            self.on_start(sim, self.t_end)
        line = info.scene(0)
        its = "+".join(str(v) for v in line["iterations"].values())
        self.bar.update(sim.t, f"step {sim.step_count} it {its} vmax {line['vmax']:.3g}")

    def on_end(self, sim, status):
        if self.bar is not None:
            self.bar.update(sim.t, f"step {sim.step_count} {status}", final=True)


class Checkpointer(Observer):
    """Writes ``checkpoint.pt`` atomically (temporary file, then rename) after the first step at
    or after every ``every`` simulated seconds: the simulation's :meth:`Simulation.state_dict`
    and ``extra()``, the run's own state (its writers' positions, its command)."""

    def __init__(self, path: str, every: float, extra, next_t: Optional[float] = None, after=None):
        self.path, self.every, self.extra, self.next = path, every, extra, next_t
        self.after = after  # called after each checkpoint (the run's other files as they stand)

    def on_start(self, sim, t_end):
        if self.next is None:
            self.next = sim.t + self.every

    def on_step(self, sim, info):
        if sim.t >= self.next - 1e-9 * self.every:
            while self.next <= sim.t + 1e-9 * self.every:
                self.next += self.every
            self.write(sim)

    def on_end(self, sim, status):
        if status == "finished":  # the end state too, so that the run can be extended (--resume --t-end)
            self.write(sim)

    def write(self, sim):
        import torch

        data = {"sim": sim.state_dict(), "run": self.extra(), "next_checkpoint": self.next}
        torch.save(data, self.path + ".tmp")
        os.replace(self.path + ".tmp", self.path)
        if self.after is not None:
            self.after()
