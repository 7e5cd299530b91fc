"""Running a simulation to disk: ``stats.jsonl``, ``summary.json`` and ``trajectory.npz``.

Used by ``torchsph run``; callable from Python as :func:`run_to_directory`. Every step's
statistics line is flushed as it is written, and the summary and the frames so far are written
however the run ends (finished, interrupted with Ctrl-C, or stopped by an error), so nothing
is lost.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Optional

import numpy as np
import torch

from ._io import atomic_json, atomic_npz, versions
from .simulation import Simulation


class Progress:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

    def __init__(self, total: float, stream=None, enabled: bool = True):
        self.total, self.stream, self.enabled = total, stream or sys.stderr, enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.start = time.perf_counter()
        self.last_print = -1.0
        self.last_decile = -1

    def update(self, t: float, step: int, extra: str = "", final: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        elapsed = now - self.start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = f"[{bar}] {100 * frac:5.1f}% t={t:.4g}/{self.total:.4g} s step {step} {extra} " \
               f"elapsed {elapsed:.0f}s eta {eta:.0f}s"
        if self.tty:
            if final or now - self.last_print > 0.2:
                self.stream.write("\r" + line + ("\n" if final else ""))
                self.stream.flush()
                self.last_print = now
        else:
            decile = int(10 * frac)
            if final or decile > self.last_decile:
                self.stream.write(line + "\n")
                self.stream.flush()
                self.last_decile = decile


class _Frames:
    """Fluid frames collected in memory and written to ``trajectory.npz``."""

    def __init__(self, sim: Simulation):
        self.sim = sim
        self.t, self.pos, self.vel, self.rho, self.p = [], [], [], [], []

    def add(self):
        st = self.sim.state
        f = st.fluid & (st.batch == 0)
        self.t.append(self.sim.t)
        self.pos.append(st.pos[f].detach().cpu().numpy().astype(np.float32))
        self.vel.append(st.vel[f].detach().cpu().numpy().astype(np.float32))
        self.rho.append(st.rho[f].detach().cpu().numpy().astype(np.float32))
        self.p.append(st.p[f].detach().cpu().numpy().astype(np.float32))

    def write(self, path: str):
        if not self.t:
            return
        sizes = {a.shape[0] for a in self.pos}
        if len(sizes) > 1:  # particles were removed: keep the frames rectangular with NaN rows
            n = max(sizes)
            pad = lambda arrs: [np.concatenate([a, np.full((n - a.shape[0],) + a.shape[1:], np.nan, a.dtype)]) for a in arrs]
            self.pos, self.vel, self.rho, self.p = map(pad, (self.pos, self.vel, self.rho, self.p))
        scene = self.sim.scenes[0]
        st = self.sim.state
        atomic_npz(
            path,
            t=np.array(self.t),
            pos=np.stack(self.pos),
            vel=np.stack(self.vel),
            rho=np.stack(self.rho),
            p=np.stack(self.p),
            boundary_pos=st.pos[st.boundary & (st.batch == 0)].cpu().numpy().astype(np.float32),
            box=np.array([scene.domain.lower, scene.domain.upper]),
            spacing=np.array(scene.spacing),
        )


def run_to_directory(
    sim: Simulation,
    t_end: float,
    out: str,
    *,
    frame_dt: Optional[float] = None,
    progress: bool = True,
    extra_summary: Optional[dict] = None,
    tensorboard: Optional[dict] = None,
) -> dict:
    """Run ``sim`` to ``t_end`` writing the output files into ``out``; returns the summary.

    ``tensorboard``: keyword arguments of :class:`torchsph.tensorboard.TensorBoardLogger`
    (``log_dir`` included) to stream the run to TensorBoard; None for no events.
    """
    if sim.num_scenes != 1:
        raise ValueError("run_to_directory writes one scene; run batches with Simulation.run")
    if frame_dt is not None and not frame_dt > 0:
        raise ValueError(f"frame_dt must be > 0, got {frame_dt!r}")
    os.makedirs(out, exist_ok=True)
    logger = None
    if tensorboard is not None:
        from .tensorboard import TensorBoardLogger

        logger = TensorBoardLogger(**tensorboard).attach(sim)
    frames = _Frames(sim) if frame_dt else None
    next_frame = 0.0
    bar = Progress(t_end, enabled=progress)
    totals = {name: 0 for name in sim.source.solves}
    unconverged = {name: 0 for name in sim.source.solves}  # steps that ended at max_iter
    ms_sum = {}
    steps = 0
    status, error = "finished", None
    last = None
    t0 = time.perf_counter()
    with open(os.path.join(out, "stats.jsonl"), "w") as stats:
        try:
            if frames:
                frames.add()
                next_frame += frame_dt
            while sim.t < t_end - 1e-12 * max(1.0, t_end):
                target = min(t_end, next_frame) if frames else t_end
                info = sim.step_until(target)
                last = info
                steps += 1
                line = info.scene(0)
                stats.write(json.dumps(line) + "\n")
                stats.flush()
                for name, its in line["iterations"].items():
                    totals[name] += its
                    unconverged[name] += not line["converged"][name]
                for name, v in info.ms.items():
                    ms_sum[name] = ms_sum.get(name, 0.0) + v
                if frames and sim.t >= next_frame - 1e-9 * frame_dt:
                    frames.add()
                    next_frame += frame_dt
                its = "+".join(str(v) for v in line["iterations"].values())
                bar.update(sim.t, steps, f"it {its} vmax {line['vmax']:.3g}")
        except KeyboardInterrupt:
            status = "interrupted"
        except ValueError as exc:  # a particle left the domain, or the state blew up
            status, error = "error", str(exc)
        finally:
            if frames and (not frames.t or frames.t[-1] < sim.t):
                frames.add()
            bar.update(sim.t, steps, status, final=True)
            wall = time.perf_counter() - t0
            scene = sim.scenes[0]
            summary = dict(
                scene=scene.name,
                params=scene.params,
                source=sim.source.name,
                status=status,
                error=error,
                t=sim.t,
                t_end=t_end,
                steps=steps,
                num_fluid=scene.num_fluid,
                num_fluid_final=int(sim.state.fluid.sum()),
                num_boundary=scene.num_boundary,
                spacing=scene.spacing,
                dt=sim.fixed_dt,
                cfl=sim.cfl,
                solver=dict(vars(sim.config)),
                wall_s=wall,
                ms_per_step={k: v / max(steps, 1) for k, v in ms_sum.items()},
                ms_per_pressure_solve=ms_sum.get("pressure", 0.0) / max(steps * len(totals), 1),
                iterations_total=totals,
                iterations_mean={k: v / max(steps, 1) for k, v in totals.items()},
                unconverged_steps=unconverged,
                volume_ratio_final=last.volume_ratio[0] if last else None,
                density_error_avg_final=last.density_error_avg[0] if last else None,
                device=str(sim.device),
                dtype=str(sim.dtype).replace("torch.", ""),
                threads=torch.get_num_threads(),
                tensorboard=tensorboard.get("log_dir") if tensorboard else None,
                versions=versions(),
                **(extra_summary or {}),
            )
            atomic_json(os.path.join(out, "summary.json"), summary)
            if frames:
                frames.write(os.path.join(out, "trajectory.npz"))
            if logger is not None:
                logger.close()
                sim.loggers.remove(logger)
    if status == "interrupted":
        raise KeyboardInterrupt
    return summary
