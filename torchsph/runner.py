"""Running a simulation to disk: ``stats.jsonl``, ``summary.json`` and ``trajectory.npz``.

Used by ``torchsph run``; callable from Python as :func:`run_to_directory`. The writers are
observers of :meth:`Simulation.run` (:mod:`torchsph.io.writers`): every step's statistics line
is flushed as it is written, and the summary and the frames so far are written however the run
ends (finished, interrupted with Ctrl-C, or stopped by an error), so nothing is lost.
"""

from __future__ import annotations

import os
import time
from typing import Optional

import torch

from .io.files import atomic_json, versions
from .io.writers import Checkpointer, FrameRecorder, ProgressBar, RunTotals, StatsWriter
from .simulation import Simulation


def run_to_directory(
    sim: Simulation,
    t_end: float,
    out: str,
    *,
    frame_dt: Optional[float] = None,
    progress: bool = True,
    extra_summary: Optional[dict] = None,
    tensorboard: Optional[dict] = None,
    checkpoint_every: Optional[float] = None,
    command: Optional[dict] = None,
    resume: Optional[dict] = None,
    vtk: bool = False,
    probes=None,
    probes_every: int = 1,
) -> dict:
    """Run ``sim`` to ``t_end`` writing the output files into ``out``; returns the summary.

    ``tensorboard``: keyword arguments of :class:`torchsph.io.tensorboard.TensorBoardLogger`
    (``log_dir`` included) to stream the run to TensorBoard; None for no events.
    ``checkpoint_every``: write ``OUT/checkpoint.pt`` after the first step at or after every
    that many simulated seconds, with ``command`` (what rebuilds the run) in it.
    ``resume``: a checkpoint of this run (``torch.load``), with ``sim`` already loaded from it:
    the run goes on from there, keeping the statistics lines, frames and TensorBoard events up
    to the checkpoint, so that the result equals an uninterrupted run.
    ``vtk``: also write the frames as a ParaView ``.pvd`` series in ``OUT/vtk`` (needs
    ``frame_dt`` and meshio).
    ``probes``: :class:`torchsph.probes.Probe` list sampled every ``probes_every`` steps into
    ``OUT/probes.csv`` (and TensorBoard).
    """
    if vtk:
        check_vtk(frame_dt)
    if sim.num_scenes != 1:
        raise ValueError("run_to_directory writes one scene; run batches with Simulation.run")
    if frame_dt is not None and not frame_dt > 0:
        raise ValueError(f"frame_dt must be > 0, got {frame_dt!r}")
    os.makedirs(out, exist_ok=True)
    run_state = resume["run"] if resume is not None else None
    observers = []
    logger = None
    if tensorboard is not None:
        from .io.tensorboard import TensorBoardLogger

        kw = dict(tensorboard, purge_step=sim.step_count + 1) if run_state else tensorboard
        logger = TensorBoardLogger(**kw).attach(sim, resume=run_state["tensorboard"] if run_state else None)
        observers.append(logger)
    stats = StatsWriter(os.path.join(out, "stats.jsonl"), keep_lines=run_state["stats_lines"] if run_state else None)
    totals = RunTotals(sim.source.solves)
    frames = FrameRecorder(frame_dt) if frame_dt else None
    if run_state:
        totals.restore(run_state["totals"])
        if frames is not None:
            frames.restore(run_state["frames"])
    probe_obs = None
    if probes:
        from .probes import Probes

        probe_obs = Probes(probes, every=probes_every, path=os.path.join(out, "probes.csv"),
                           writer=logger.writer if logger is not None else None,
                           keep_rows=run_state.get("probe_rows") if run_state else None)
    observers += [o for o in (stats, totals, frames, probe_obs, ProgressBar(t_end, enabled=progress)) if o is not None]
    t0 = time.perf_counter()

    def summary_of(status: str, error: Optional[str]) -> dict:
        scene = sim.scenes[0]
        steps, last = totals.steps, totals.last
        return dict(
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
            particles_lost=scene.num_fluid - int(sim.state.fluid.sum()),
            num_boundary=scene.num_boundary,
            spacing=scene.spacing,
            dt=sim.fixed_dt,
            cfl=sim.cfl,
            solver=dict(vars(sim.config)), boundary_model=sim.walls.name,
            wall_s=time.perf_counter() - t0,
            ms_per_step={k: v / max(steps, 1) for k, v in totals.ms.items()},
            ms_per_pressure_solve=totals.ms.get("pressure", 0.0) / max(steps * len(totals.iterations), 1),
            iterations_total=totals.iterations,
            iterations_mean={k: v / max(steps, 1) for k, v in totals.iterations.items()},
            unconverged_steps=totals.unconverged,
            retried_steps=totals.retried,
            volume_ratio_final=last.volume_ratio[0] if last else None,
            density_error_avg_final=last.density_error_avg[0] if last else None,
            device=str(sim.device),
            dtype=str(sim.dtype).replace("torch.", ""),
            threads=torch.get_num_threads(),
            tensorboard=tensorboard.get("log_dir") if tensorboard else None,
            versions=versions(),
            **(extra_summary or {}),
        )

    def write_outputs(status: str, error: Optional[str]) -> dict:
        """summary.json and trajectory.npz as they stand: at the end, and with every checkpoint
        (status "running"), so that a run killed outright (SIGKILL, power) keeps its frames up
        to its last checkpoint outside checkpoint.pt too."""
        summary = summary_of(status, error)
        atomic_json(os.path.join(out, "summary.json"), summary)
        if frames:
            frames.write(os.path.join(out, "trajectory.npz"), sim)
        return summary

    if checkpoint_every:
        def extra():
            return {"command": command, "t_end": t_end, "stats_lines": totals.steps, "totals": totals.state(),
                    "frames": frames.state() if frames is not None else None,
                    "tensorboard": logger.state() if logger is not None else None,
                    "probe_rows": probe_obs.count if probe_obs is not None else None}

        observers.append(Checkpointer(os.path.join(out, "checkpoint.pt"), checkpoint_every, extra,
                                      next_t=resume["next_checkpoint"] if resume else None,
                                      after=lambda: write_outputs("running", None)))
    for obs in observers:
        sim.add_observer(obs)
    status, error = "finished", None
    failure = interrupt = None
    try:
        sim.run(t_end)  # the frames record the first state at or after each frame time
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP where the caller turns them into this
        status, interrupt = "interrupted", exc
    except ValueError as exc:  # a particle left the domain, or the state blew up
        status, error = "error", str(exc)
    except Exception as exc:  # anything else (out of memory, ...) is recorded, then raised
        status, error, failure = "error", f"{type(exc).__name__}: {exc}", exc
    finally:
        stats.close()
        summary = write_outputs(status, error)
        if frames and vtk:
            from .io.vtk import export_run

            export_run(out)
        for obs in observers:
            sim.remove_observer(obs)
            if hasattr(obs, "close") and obs is not stats:
                obs.close()
    if interrupt is not None:
        raise interrupt
    if failure is not None:
        raise failure
    return summary


def check_vtk(frame_dt) -> None:
    """VTK output writes the recorded frames and needs meshio: say so before any simulating."""
    if not frame_dt:
        raise ValueError("--vtk writes the recorded frames: give --frame-dt too")
    from .io.vtk import _meshio

    _meshio()


RUN_FILES = ("stats.jsonl", "summary.json", "trajectory.npz", "probes.csv", "tensorboard", "images", "checkpoint.pt",
             "vtk")


def prepare_run_folder(out: str, overwrite: bool) -> None:
    """Make ``out`` ready for a run: refuse a folder that holds another run (or a dataset)
    unless ``overwrite``, which removes that run's files first (and only those)."""
    import shutil

    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} is a file, not a folder; give a folder path")
    used = [f for f in RUN_FILES if os.path.exists(os.path.join(out, f))]
    dataset = [f for f in ("metadata.json", "shards") if os.path.exists(os.path.join(out, f))]
    if dataset:
        raise ValueError(f"--out {out} holds a dataset ({', '.join(dataset)}); choose another folder")
    if used and not overwrite:
        raise ValueError(f"--out {out} holds an earlier run ({', '.join(used)}); choose another folder, "
                         "or pass --overwrite to replace it")
    for f in used:
        path = os.path.join(out, f)
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".torchsph-write-test")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as exc:
        raise ValueError(f"cannot write to --out {out}: {exc.strerror}; choose a writable folder") from None
