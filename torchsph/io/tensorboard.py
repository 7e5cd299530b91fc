"""Solver statistics and pictures of the flow, streamed to TensorBoard.

    logger = TensorBoardLogger("runs/dam/tensorboard")      # or TensorBoardLogger(writer=my_writer)
    sim = Simulation(scene, source="VD+PS")
    logger.attach(sim)                                       # an observer: it sees every step
    sim.run(1.0)
    logger.close()

Tags, one group per scene of a batch (``scene0/``, ``scene1/``, ...):

* ``sceneK/iterations/<solve>``, ``sceneK/residual/<solve>`` (solve: DI, or VD and PS),
  ``sceneK/converged/<solve>`` (1: tolerance reached, 0: stopped at ``max_iter``)
* ``sceneK/density/error_mean``, ``sceneK/density/error_max`` (max rho/rho0 - 1),
  ``sceneK/density/deficit_mean`` (under-density where the neighbourhood is full),
  ``sceneK/volume_ratio``, ``sceneK/volume_ratio_full`` (counting that under-density), ``sceneK/ekin``, ``sceneK/vmax``, ``sceneK/cfl``, ``sceneK/dt``,
  ``sceneK/neighbors/mean``, ``sceneK/neighbors/max``
* ``sceneK/ms/<phase>``: wall time of neighbours, density, forces, each solve (``solve_VD`` ...),
  pressure (all solves with the operator build), integrate and total. Phases are timed for the
  whole batch, so every scene of a batch shows the same times.
* ``sceneK_convergence/<solve>/step<N>``: residual per Jacobi iteration (x axis: iteration) of
  sampled steps, one curve per sampled step.
* histograms ``sceneK/hist/{pressure,density,speed}``, image ``sceneK/speed``.
* text ``config``, an HParams record (scene, source, tolerances, spacing, device, ...) with the
  metrics ``summary/iterations_per_step``, ``summary/ms_per_step`` and ``summary/volume_ratio``,
  and a custom-scalars layout that puts the iteration counts of each solve side by side (runs
  with DI, VD and VD+PS overlay in it).

Events are flushed every ``flush_every`` steps, by the writer's own timer, and on close (also
at interpreter exit), so a run that stops early keeps what it logged.
"""

from __future__ import annotations

import atexit
import json
import os
from typing import Optional

import numpy as np
import torch

from .._version import __version__
from ..observers import Observer
from ..pressure import SOLVES
from .render import frame_box, render_particles, save_png, with_colorbar


def check_cadences(**every) -> None:
    """Each cadence (steps between records) an integer >= 0; the error names the setting (and
    is raised before any event file is made)."""
    for name, v in every.items():
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            raise ValueError(f"{name} must be an integer >= 0 (0 turns it off), got {v!r}")


class TensorBoardLogger(Observer):
    """Writes a :class:`~torchsph.Simulation`'s per-step statistics to TensorBoard.

    Args:
        log_dir: event folder (ignored when ``writer`` is given).
        writer: a ``torch.utils.tensorboard.SummaryWriter`` of your own.
        scalars_every, histograms_every, images_every, history_every: cadences in steps
            (0 turns that kind off). The convergence history of a step is recorded only on the
            steps it is logged for.
        png_dir: also save each rendered image as a PNG file there.
        image_width: width of the rendered images (pixels).
        flush_every: flush the event file every this many steps.
    """

    def __init__(
        self,
        log_dir: Optional[str] = None,
        *,
        writer=None,
        scalars_every: int = 1,
        histograms_every: int = 50,
        images_every: int = 50,
        history_every: int = 50,
        png_dir: Optional[str] = None,
        image_width: int = 480,
        flush_every: int = 50,
        flush_secs: int = 10,
        purge_step: Optional[int] = None,
    ):
        check_cadences(scalars_every=scalars_every, histograms_every=histograms_every, images_every=images_every,
                       history_every=history_every, flush_every=flush_every)
        if writer is None:
            if log_dir is None:
                raise ValueError("TensorBoardLogger needs a log_dir or a SummaryWriter (writer=...)")
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: a resumed run hides the events it logged after its checkpoint
            writer = SummaryWriter(log_dir=log_dir, flush_secs=flush_secs, purge_step=purge_step)
        self.writer = writer
        self.scalars_every, self.histograms_every = scalars_every, histograms_every
        self.images_every, self.history_every = images_every, history_every
        self.flush_every = flush_every
        self.png_dir = png_dir
        self.image_width = image_width
        self._totals = None
        self._steps = 0
        self._last = None
        self._closed = False
        self._hparams = None
        atexit.register(self.close)

    # ------------------------------------------------------------------------------ set-up
    def attach(self, sim, resume: Optional[dict] = None) -> "TensorBoardLogger":
        """Observe ``sim`` (:meth:`on_step` after every step) and log the run's configuration,
        the HParams record and the custom-scalars layout; ``resume``: the :meth:`state` of a
        checkpoint, to go on where it was (nothing logged twice)."""
        sim.add_observer(self)
        if resume is not None:
            self._totals, self._steps = resume["totals"], resume["steps"]
            return self
        self._log_config(sim)
        self._log_images(sim, sim.step_count)  # the initial state
        return self

    def state(self) -> dict:
        """What a resumed run needs to go on logging the same summary metrics."""
        return {"totals": dict(self._totals) if self._totals else None, "steps": self._steps}

    @staticmethod
    def _on(every: int, step: int) -> bool:
        return every > 0 and step % every == 0

    def wants_history(self, step: int) -> bool:
        return self._on(self.history_every, step)

    def _log_config(self, sim):
        cfg = dict(sim.config.__dict__)
        rows = {
            "source": sim.source.name,
            "scenes": ", ".join(s.name for s in sim.scenes),
            "particles (fluid + wall)": ", ".join(f"{s.num_fluid} + {s.num_boundary}" for s in sim.scenes),
            "spacing": sim.spacing,
            "dimension": sim.dim,
            "time step": f"dt = {sim.fixed_dt}" if sim.fixed_dt else f"cfl = {sim.cfl}, dt_max = {sim.dt_max}",
            "device": str(sim.device),
            "dtype": str(sim.dtype).replace("torch.", ""),
            "operator": sim.operator,
            "torchsph": __version__,
            "torch": torch.__version__,
            **{f"solver.{k}": v for k, v in cfg.items()},
        }
        for k, scene in enumerate(sim.scenes):
            rows[f"scene{k} params"] = json.dumps(scene.params)
        table = "| setting | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows.items())
        self.writer.add_text("config", table, 0)
        scene = sim.scenes[0]
        hp = {
            "scene": scene.name,
            "source": sim.source.name,
            "spacing": float(sim.spacing),
            **{f"tol_{name.lower()}": sim.config.spec(name).jacobi.tol for name in SOLVES},
            "omega": cfg["omega"],
            "min_iter": cfg["min_iter"],
            "max_iter": cfg["max_iter"],
            "device": str(sim.device),
            "dtype": str(sim.dtype).replace("torch.", ""),
            "num_fluid": int(scene.num_fluid),
            "dt": float(sim.fixed_dt) if sim.fixed_dt else 0.0,
            "cfl": float(sim.cfl) if sim.cfl else 0.0,
        }
        self._hparams = hp
        from torch.utils.tensorboard.summary import hparams

        metrics = {"summary/iterations_per_step": 0.0, "summary/ms_per_step": 0.0, "summary/volume_ratio": 1.0}
        exp, ssi, sei = hparams(hp, metrics)
        fw = self.writer.file_writer
        for summary in (exp, ssi, sei):
            fw.add_summary(summary)
        layout = {
            "torchsph solver": {
                "iterations per step (DI, VD, PS)": ["Multiline", [r"scene\d+/iterations/(DI|VD|PS)"]],
                "final residual per solve": ["Multiline", [r"scene\d+/residual/.*"]],
                "density error": ["Multiline", [r"scene\d+/density/error_mean", r"scene\d+/density/error_max",
                                                r"scene\d+/density/deficit_mean"]],
                "volume ratio": ["Multiline", [r"scene\d+/volume_ratio", r"scene\d+/volume_ratio_full"]],
                "wall time per phase (ms)": ["Multiline", [r"scene0/ms/.*"]],
            }
        }
        self.writer.add_custom_scalars(layout)

    # ------------------------------------------------------------------------------ per step
    def on_step(self, sim, info) -> None:
        if self._closed:
            return
        step = info.step
        w = self.writer
        self._steps += 1
        self._last = info
        if self._totals is None:
            self._totals = {"iterations": 0.0, "ms": 0.0}
        self._totals["iterations"] += sum(sum(v) / len(v) for v in info.iterations.values())
        self._totals["ms"] += info.ms.get("total", 0.0)
        if self._on(self.scalars_every, step):
            values = {}
            for k in range(sim.num_scenes):
                g = f"scene{k}"
                for name, v in info.iterations.items():
                    values[f"{g}/iterations/{name}"] = v[k]
                for name, v in info.residual.items():
                    values[f"{g}/residual/{name}"] = v[k]
                for name, v in info.converged.items():
                    values[f"{g}/converged/{name}"] = float(v[k])
                values[f"{g}/density/error_mean"] = info.density_error_avg[k]
                values[f"{g}/density/error_max"] = info.density_max[k] - 1.0
                values[f"{g}/volume_ratio"] = info.volume_ratio[k]
                if info.volume_ratio_full:
                    values[f"{g}/density/deficit_mean"] = info.density_deficit_avg[k]
                    values[f"{g}/volume_ratio_full"] = info.volume_ratio_full[k]
                values[f"{g}/ekin"] = info.ekin[k]
                values[f"{g}/vmax"] = info.vmax[k]
                values[f"{g}/cfl"] = info.vmax[k] * info.dt / sim.spacing
                values[f"{g}/dt"] = info.dt
                values[f"{g}/retries"] = info.retries
                values[f"{g}/wall_corrections"] = info.wall_corrections
                values[f"{g}/particles_lost"] = sim.scenes[k].num_fluid - info.num_fluid[k]
                values[f"{g}/neighbors/mean"] = info.neighbors_mean[k]
                values[f"{g}/neighbors/max"] = info.neighbors_max[k]
                for phase, ms in info.ms.items():
                    values[f"{g}/ms/{phase}"] = ms
            self._scalars(values, step)
        if info.history is not None and self._on(self.history_every, step):
            for k in range(sim.num_scenes):
                for name, hist in info.history.items():
                    tag = f"scene{k}_convergence/{name}/step{step:07d}"
                    for it, values in enumerate(hist):
                        self._scalars({tag: values[k]}, it)
        if self._on(self.histograms_every, step):
            self._log_histograms(sim, step)
        if self._on(self.images_every, step):
            self._log_images(sim, step)
        if self._on(self.flush_every, step):
            self._log_metrics()
            w.flush()

    def _scalars(self, values: dict, step: int) -> None:
        """All ``values`` as one event (one protobuf, one write): a step's scalars cost about as
        much as a single ``add_scalar`` call."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(v)) for tag, v in values.items()])
        self.writer.file_writer.add_summary(summary, step)

    def _scene_rows(self, sim, k):
        st = sim.state
        return st.fluid & (st.batch == k)

    def _log_histograms(self, sim, step):
        st = sim.state
        speed = st.vel.norm(dim=1)
        for k in range(sim.num_scenes):
            rows = self._scene_rows(sim, k)
            if not bool(rows.any()):
                continue
            self.writer.add_histogram(f"scene{k}/hist/pressure", st.p[rows].detach().cpu(), step)
            self.writer.add_histogram(f"scene{k}/hist/density", st.rho[rows].detach().cpu(), step)
            self.writer.add_histogram(f"scene{k}/hist/speed", speed[rows].detach().cpu(), step)

    def render(self, sim, k: int = 0) -> np.ndarray:
        """The picture of scene ``k`` that is logged: particles coloured by speed, walls grey."""
        st = sim.state
        rows = self._scene_rows(sim, k)
        walls = st.boundary & (st.batch == k)
        pos = st.pos[rows].detach().cpu().double().numpy()
        speed = st.vel[rows].norm(dim=1).detach().cpu().double().numpy()
        scene = sim.scenes[k]
        bpos = st.pos[walls].detach().cpu().double().numpy()
        lo, hi = frame_box(scene.domain.lower, scene.domain.upper, bpos, sim.spacing)
        vmax = max(float(speed.max()) if len(speed) else 0.0, 1e-6)
        img = render_particles(pos, speed, lower=lo, upper=hi, spacing=sim.spacing, boundary_pos=bpos,
                               vmax=vmax, width=self.image_width)
        return with_colorbar(img, vmax)

    def _log_images(self, sim, step):
        if self.images_every <= 0 and self.png_dir is None:
            return
        for k in range(sim.num_scenes):
            img = self.render(sim, k)
            if self.images_every > 0:
                self.writer.add_image(f"scene{k}/speed", img, step, dataformats="HWC")
            if self.png_dir is not None:
                os.makedirs(self.png_dir, exist_ok=True)
                save_png(img, os.path.join(self.png_dir, f"scene{k}_speed_{step:07d}.png"))

    def _log_metrics(self):
        if self._steps == 0 or self._last is None:
            return
        self._scalars({
            "summary/iterations_per_step": self._totals["iterations"] / self._steps,
            "summary/ms_per_step": self._totals["ms"] / self._steps,
            "summary/volume_ratio": self._last.volume_ratio[0],
        }, self._last.step)

    def flush(self):
        self._log_metrics()
        self.writer.flush()

    def close(self):
        """Write the final metrics and close the event file (also called at interpreter exit)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._log_metrics()
            self.writer.flush()
            self.writer.close()
        except Exception:  # at exit the writer may already be gone
            pass
