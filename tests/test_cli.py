import json
import os
import subprocess
import sys

import numpy as np
import pytest

from torchsph.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_run_writes_valid_files(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.05", "--dt", "0.01", "--frame-dt", "0.02",
               "--source", "VD+PS", "--set", "closed=true", "--set", "solver.tol_di=5e-4", "--out", str(out), "--quiet"])
    assert rc == 0
    assert str(out) in capsys.readouterr().out
    lines = [json.loads(x) for x in (out / "stats.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4, 5]
    for key in ("t", "dt", "iterations", "residual", "density_error_avg", "density_max", "volume_ratio", "ekin", "vmax", "ms"):
        assert key in lines[0]
    assert set(lines[0]["iterations"]) == {"VD", "PS"} and set(lines[0]["ms"]) >= {"neighbors", "forces", "pressure", "total"}
    assert lines[-1]["t"] == pytest.approx(0.05)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["steps"] == 5 and summary["source"] == "VD+PS"
    assert summary["params"]["closed"] is True and summary["solver"]["tol_di"] == 5e-4
    assert summary["iterations_total"]["VD"] == sum(x["iterations"]["VD"] for x in lines)
    for key in ("num_fluid", "num_boundary", "wall_s", "ms_per_step", "ms_per_pressure_solve", "iterations_mean",
                "volume_ratio_final", "device", "dtype", "versions"):
        assert key in summary
    traj = np.load(out / "trajectory.npz")
    np.testing.assert_allclose(traj["t"], [0.0, 0.02, 0.04, 0.05], atol=1e-9)
    n = summary["num_fluid"]
    assert traj["pos"].shape == (4, n, 2) and traj["vel"].shape == (4, n, 2)
    assert traj["rho"].shape == (4, n) and traj["p"].shape == (4, n)
    assert traj["boundary_pos"].shape == (summary["num_boundary"], 2) and traj["box"].shape == (2, 2)
    assert float(traj["spacing"]) == pytest.approx(0.1)


def test_unconverged_solves_are_counted_and_reported(tmp_path, capsys):
    """A tolerance no solve can reach within max_iter: every step says converged false, the
    summary counts the steps, and the run ends with a note naming the settings to change."""
    out = tmp_path / "run"
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.03", "--dt", "0.01", "--source", "DI",
               "--set", "solver.tol_di=1e-12", "--set", "solver.max_iter=3", "--out", str(out), "--quiet",
               "--no-tensorboard"])
    assert rc == 0
    lines = [json.loads(x) for x in (out / "stats.jsonl").read_text().splitlines()]
    assert all(x["converged"] == {"DI": False} and x["iterations"]["DI"] == 3 for x in lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unconverged_steps"] == {"DI": len(lines)} == {"DI": 3}
    err = capsys.readouterr().err
    assert "the DI solve stopped at max_iter (3)" in err and "on 3 of 3 steps" in err and "solver.tol_di" in err
    # a run whose solves converge says nothing of the kind
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.03", "--dt", "0.01", "--source", "DI",
               "--out", str(tmp_path / "ok"), "--quiet", "--no-tensorboard"])
    summary = json.loads((tmp_path / "ok" / "summary.json").read_text())
    assert rc == 0 and summary["unconverged_steps"] == {"DI": 0} and "max_iter" not in capsys.readouterr().err


def test_run_that_fails_keeps_its_output(tmp_path, capsys):
    """A blow-up stops the run with a clear message; stats, summary and frames so far are kept."""
    out = tmp_path / "run"
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "1", "--dt", "0.2", "--frame-dt", "0.2",
               "--set", "solver.max_iter=2", "--out", str(out), "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "the run stopped" in err and "reduce dt" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "error" and summary["error"]
    assert (out / "trajectory.npz").exists()


@pytest.mark.parametrize("args,match", [
    (["run", "nope", "--t-end", "1", "--out", "x"], "unknown scene 'nope'"),
    (["run", "shear_wave", "--t-end", "1", "--out", "x", "--source", "XX"], "unknown source term 'XX'"),
    (["run", "shear_wave", "--t-end", "1", "--out", "x", "--set", "LL=2"], "unknown parameter"),
    (["run", "shear_wave", "--t-end", "1", "--out", "x", "--set", "L"], "--set expects key=value"),
    (["run", "shear_wave", "--t-end", "1", "--out", "x", "--dt", "-1"], "dt must be"),
    (["run", "shear_wave", "--t-end", "1", "--out", "x", "--device", "cuda:7"], "no CUDA device|cuda"),
])
def test_bad_arguments(args, match, capsys, tmp_path, monkeypatch):
    import torch

    if "cuda:7" in args and torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    assert pytest.importorskip("re").search(match, capsys.readouterr().err)


def test_scenes_lists_registry(capsys):
    assert main(["scenes"]) == 0
    text = capsys.readouterr().out
    for name in ("shear_wave", "dam_break_2d", "corner_dam_3d", "hydrostatic"):
        assert name in text
    assert "spacing = 0.02" in text


def test_module_entry_point(tmp_path):
    out = subprocess.run([sys.executable, "-m", "torchsph", "scenes"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "dam_break_2d" in out.stdout


def _run(args, tmp_path):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "torchsph", *args], capture_output=True, text=True, cwd=tmp_path,
                          timeout=300)


@pytest.mark.parametrize("args, message", [
    (["--t-end", "nan"], "--t-end must be a finite time > 0 s"),
    (["--t-end", "inf"], "--t-end must be a finite time > 0 s"),
    (["--t-end", "-1"], "--t-end must be a finite time > 0 s"),
    (["--t-end", "0"], "--t-end must be a finite time > 0 s"),
    (["--t-end", "0.01", "--set", "g=nan"], "parameter 'g' of scene 'dam_break_2d' must be a number"),
    (["--t-end", "0.01", "--set", "width=-1"], "parameter 'width' of scene 'dam_break_2d' must be >= 0"),
    (["--t-end", "0.01", "--device", "gpu0"], "unknown device 'gpu0'"),
    (["--t-end", "0.01", "--device", "mps"], "device 'mps' is not supported"),
    (["--t-end", "0.01", "--frame-dt", "-1"], "--frame-dt must be a finite time > 0 s"),
])
def test_bad_run_input_is_a_one_line_error(tmp_path, args, message):
    out = _run(["run", "dam_break_2d", "--spacing", "0.1", "--out", "o", "--quiet", "--no-tensorboard", *args], tmp_path)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_shear_wave_negative_dt_and_fractional_dim_are_refused(tmp_path):
    out = _run(["run", "shear_wave", "--t-end", "0.1", "--set", "dt=-0.004", "--out", "o", "--quiet"], tmp_path)
    assert out.returncode == 2 and "parameter 'dt' of scene 'shear_wave' must be >= 0" in out.stderr
    out = _run(["run", "drop", "--t-end", "0.1", "--set", "dim=2.5", "--out", "o", "--quiet"], tmp_path)
    assert out.returncode == 2 and "parameter 'dim' of scene 'drop' must be an integer" in out.stderr


def test_a_used_run_folder_is_refused_unless_overwrite(tmp_path):
    base = ["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet"]
    assert _run(base + ["--frame-dt", "0.005"], tmp_path).returncode == 0
    again = _run(base, tmp_path)
    assert again.returncode == 2 and "holds an earlier run" in again.stderr and "--overwrite" in again.stderr
    assert _run(base + ["--overwrite", "--no-tensorboard"], tmp_path).returncode == 0
    # the earlier run's trajectory and events are gone, not left stale beside the new run
    assert not (tmp_path / "o" / "trajectory.npz").exists() and not (tmp_path / "o" / "tensorboard").exists()
    gen = _run(["generate", "dam_break_2d", "--out", "o", "--train", "1", "--valid", "0", "--test", "0",
                "--quiet", "--format", "native"], tmp_path)
    assert gen.returncode == 2 and "holds a run of `torchsph run`" in gen.stderr


def test_frame_dt_does_not_change_the_trajectory(tmp_path):
    """The output cadence is not physics: with and without frames the same steps are taken."""
    import json

    base = ["run", "shear_wave", "--spacing", "0.1", "--t-end", "0.02", "--quiet", "--no-tensorboard"]
    assert _run(base + ["--out", "a"], tmp_path).returncode == 0
    assert _run(base + ["--out", "b", "--frame-dt", "0.005"], tmp_path).returncode == 0
    a = [json.loads(x) for x in open(tmp_path / "a" / "stats.jsonl")]
    b = [json.loads(x) for x in open(tmp_path / "b" / "stats.jsonl")]
    assert [x["dt"] for x in a] == [x["dt"] for x in b] == [0.004] * 5
    with np.load(tmp_path / "b" / "trajectory.npz") as z:
        # each frame is the first state at or after its frame time, and says when it is
        assert np.allclose(z["t"], [0.0, 0.008, 0.012, 0.016, 0.02])


def test_cfl_on_a_fixed_step_scene_takes_its_step_as_the_cap(tmp_path):
    out = _run(["run", "shear_wave", "--spacing", "0.1", "--t-end", "0.02", "--cfl", "0.2", "--out", "o", "--quiet",
                "--no-tensorboard"], tmp_path)
    assert out.returncode == 0, out.stderr


def test_version_and_generate_help(tmp_path):
    out = _run(["--version"], tmp_path)
    assert out.returncode == 0 and out.stdout.startswith("torchsph ")
    h = _run(["generate", "--help"], tmp_path).stdout
    assert "(default: 10)" in h and "training trajectories" in h and "not the scenes of `torchsph run`" in h.replace("\n", " ")
    out = _run(["generate", "dam_break_2d", "--out", "d", "--relax-steps", "-5"], tmp_path)
    assert out.returncode == 2 and "--relax-steps must be >= 0" in out.stderr
    out = _run(["generate", "nope", "--out", "d"], tmp_path)
    assert "valid families are" in out.stderr


def _scalars(log_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
            if "/ms/" not in tag and not tag.startswith("summary/")}


def test_resume_after_sigkill_equals_an_uninterrupted_run(tmp_path):
    """Killed with SIGKILL after a checkpoint, `torchsph run --resume` gives the same steps,
    stats.jsonl lines (none missing or twice), trajectory and TensorBoard scalars as a run that
    was never interrupted."""
    import signal
    import time

    (tmp_path / "probes.json").write_text(json.dumps({"probes": [{"name": "p", "quantity": "pressure", "at": [0.3, 0.2]},
                                                                  {"name": "h", "quantity": "height", "at": 0.5}]}))
    base = ["run", "dam_break_2d", "--spacing", "0.05", "--t-end", "0.3", "--frame-dt", "0.05", "--quiet",
            "--scalars-every", "1", "--images-every", "0", "--histograms-every", "0", "--history-every", "0",
            "--probes", "probes.json"]
    assert _run(base + ["--out", "full"], tmp_path).returncode == 0
    proc = subprocess.Popen([sys.executable, "-m", "torchsph", *base, "--out", "cut", "--checkpoint-every", "0.05"],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stats = tmp_path / "cut" / "stats.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        time.sleep(0.05)
        if (tmp_path / "cut" / "checkpoint.pt").exists() and stats.exists():
            import torch

            ck = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)
            if ck["sim"]["t"] >= 0.1 and len(stats.read_text().splitlines()) > ck["run"]["stats_lines"]:
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # what the checkpoints saw is outside checkpoint.pt too: the frames and a summary saying "running"
    killed = json.loads((tmp_path / "cut" / "summary.json").read_text())
    assert killed["status"] == "running" and killed["t"] >= 0.1
    with np.load(tmp_path / "cut" / "trajectory.npz") as z:
        assert z["t"][-1] == pytest.approx(killed["t"]) and len(z["t"]) >= 3
    out = _run(["run", "--resume", "cut"], tmp_path)
    assert out.returncode == 0, out.stderr

    def lines(name):
        rows = [json.loads(x) for x in open(tmp_path / name / "stats.jsonl")]
        for r in rows:
            r.pop("ms")
        return rows

    assert lines("cut") == lines("full")
    assert (tmp_path / "cut" / "probes.csv").read_text() == (tmp_path / "full" / "probes.csv").read_text()
    with np.load(tmp_path / "full" / "trajectory.npz") as a, np.load(tmp_path / "cut" / "trajectory.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert np.array_equal(a[k], b[k]), k
    assert _scalars(tmp_path / "cut" / "tensorboard") == _scalars(tmp_path / "full" / "tensorboard")
    full = json.loads((tmp_path / "full" / "summary.json").read_text())
    cut = json.loads((tmp_path / "cut" / "summary.json").read_text())
    assert cut["status"] == "finished" and cut["steps"] == full["steps"] and cut["iterations_total"] == full["iterations_total"]


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_end_a_run_like_ctrl_c(tmp_path, sig):
    """What `timeout`, SLURM, docker and systemd send: the run writes its summary and frames,
    says so, and exits with 128 + the signal's number."""
    import signal
    import time

    # the signals at their default disposition, whatever this test runs under (nohup ignores SIGHUP)
    proc = subprocess.Popen([sys.executable, "-m", "torchsph", "run", "dam_break_2d", "--spacing", "0.05", "--t-end",
                             "30", "--frame-dt", "0.01", "--out", "o", "--quiet", "--no-tensorboard"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: [signal.signal(s, signal.SIG_DFL) for s in (signal.SIGTERM, signal.SIGHUP)])
    stats = tmp_path / "o" / "stats.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (stats.exists() and len(stats.read_text().splitlines()) >= 20):
        time.sleep(0.05)
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert f"stopped by {sig}" in err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["steps"] >= 20
    with np.load(tmp_path / "o" / "trajectory.npz") as z:
        assert z["t"][-1] == pytest.approx(summary["t"])


def test_a_run_started_under_nohup_keeps_ignoring_sighup(tmp_path):
    import signal
    import time

    proc = subprocess.Popen([sys.executable, "-m", "torchsph", "run", "dam_break_2d", "--spacing", "0.05", "--t-end",
                             "30", "--out", "o", "--quiet", "--no-tensorboard"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    stats = tmp_path / "o" / "stats.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (stats.exists() and len(stats.read_text().splitlines()) >= 5):
        time.sleep(0.05)
    proc.send_signal(signal.SIGHUP)
    time.sleep(1.0)
    assert proc.poll() is None  # still running
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM and "stopped by SIGTERM" in err


@pytest.mark.parametrize("args, message", [
    (["--set", "solver.bogus=1"], "unknown solver setting(s) 'bogus'"),
    (["--set", "solver.max_iter=0"], "max_iter"),
    (["--set", "solver.omega=nan"], "solver setting omega must be a finite number"),
    (["--scalars-every", "-1"], "--scalars-every must be an integer >= 0"),
    (["--source", "bogus"], "unknown source term"),
])
def test_a_refused_run_leaves_nothing_behind_and_the_corrected_one_runs(tmp_path, args, message):
    base = ["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet"]
    out = _run(base + args, tmp_path)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not (tmp_path / "o").exists()
    assert _run(base, tmp_path).returncode == 0


def test_a_missing_neighbor_backend_is_refused_before_the_run_starts(tmp_path):
    from torchsph.neighbors import torch_cluster_available

    if torch_cluster_available():
        pytest.skip("torch-cluster is installed here, so the backend is not missing")
    out = _run(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet",
                "--neighbor-backend", "torch_cluster"], tmp_path)
    assert out.returncode == 2 and "needs the torch-cluster package" in out.stderr
    assert not (tmp_path / "o").exists()


def test_source_names_are_taken_in_any_case(tmp_path):
    out = _run(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet", "--source",
                "di", "--no-tensorboard"], tmp_path)
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["source"] == "DI"


def test_a_scene_file_too_large_for_memory_is_refused_before_it_is_built(tmp_path):
    (tmp_path / "huge.yaml").write_text(
        "dim: 3\nspacing: 0.001\nfluid:\n  - box: {lower: [0, 0, 0], upper: [1, 1, 1]}\n"
        "walls:\n  - tank: {lower: [-0.01, -0.01, -0.01], upper: [1.01, 2, 1.01], open: [top]}\n")
    pytest.importorskip("yaml")
    out = _run(["run", "huge.yaml", "--t-end", "0.01", "--out", "y", "--quiet"], tmp_path)
    assert out.returncode == 2 and "would make about 1e+09 particles" in out.stderr and "spacing of at least" in out.stderr
    assert not (tmp_path / "y").exists()


def test_resume_without_a_checkpoint_says_how(tmp_path):
    assert _run(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet"],
                tmp_path).returncode == 0
    out = _run(["run", "--resume", "o"], tmp_path)
    assert out.returncode == 2 and "only a run started with --checkpoint-every can be resumed" in out.stderr


def test_a_scene_too_large_for_memory_is_refused_before_it_is_built(tmp_path):
    out = _run(["run", "dam_break_2d", "--spacing", "1e-5", "--t-end", "0.01", "--out", "o"], tmp_path)
    assert out.returncode == 2 and "would have about" in out.stderr and "use a spacing of at least" in out.stderr


def test_unusable_output_paths_are_one_line_errors(tmp_path):
    (tmp_path / "afile").write_text("x")
    out = _run(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "afile"], tmp_path)
    assert out.returncode == 2 and "is a file, not a folder" in out.stderr
    out = _run(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--tensorboard",
                "afile/tb"], tmp_path)
    assert out.returncode == 2 and "cannot write TensorBoard events to afile/tb" in out.stderr
    assert "Traceback" not in out.stderr


def test_any_other_failure_is_recorded_as_an_error_in_the_summary(tmp_path, monkeypatch):
    """An exception that is not a ValueError (here a stand-in for running out of memory) leaves
    summary.json saying error, with the exception, and the command exits 1 with one line."""
    import torchsph.simulation as simulation

    def boom(self, dt):
        raise RuntimeError("CUDA out of memory (simulated)")

    monkeypatch.setattr(simulation.Simulation, "_advance", boom)
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", str(tmp_path / "o"), "--quiet",
               "--no-tensorboard"])
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert rc == 1 and summary["status"] == "error" and "RuntimeError: CUDA out of memory" in summary["error"]


def test_a_tiny_frame_dt_ends_with_a_frame_per_step(tmp_path):
    out = _run(["run", "shear_wave", "--spacing", "0.1", "--t-end", "0.02", "--frame-dt", "1e-9", "--out", "o",
                "--quiet", "--no-tensorboard"], tmp_path)
    assert out.returncode == 0, out.stderr
    with np.load(tmp_path / "o" / "trajectory.npz") as z:
        assert len(z["t"]) == 6  # the start and each of the 5 steps of 4 ms


def test_resuming_a_finished_run_says_so_and_extending_it_continues_where_it_ended(tmp_path):
    base = ["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.02", "--frame-dt", "0.01", "--out", "o",
            "--quiet", "--no-tensorboard", "--checkpoint-every", "0.01"]
    assert _run(base, tmp_path).returncode == 0
    summary = (tmp_path / "o" / "summary.json").read_text()
    out = _run(["run", "--resume", "o"], tmp_path)
    assert out.returncode == 2 and "had already finished" in out.stderr and "--t-end T" in out.stderr
    assert (tmp_path / "o" / "summary.json").read_text() == summary
    out = _run(["run", "--resume", "o", "--t-end", "0.01"], tmp_path)
    assert out.returncode == 2 and "is not after the checkpoint" in out.stderr
    out = _run(["run", "--resume", "o", "--t-end", "0.04"], tmp_path)
    assert out.returncode == 0, out.stderr
    extended = json.loads((tmp_path / "o" / "summary.json").read_text())
    # the oracle: one simulation run to 0.02 s, then on to 0.04 s
    from torchsph import Simulation, make_scene

    sim = Simulation(make_scene("dam_break_2d", spacing=0.1))
    steps = len(sim.run(0.02)) + len(sim.run(0.04))
    assert extended["status"] == "finished" and extended["t"] == pytest.approx(0.04) and extended["steps"] == steps
    lines = [json.loads(x) for x in (tmp_path / "o" / "stats.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, steps + 1))
    with np.load(tmp_path / "o" / "trajectory.npz") as z:
        assert np.all(np.diff(z["t"]) > 0) and z["t"][-1] == pytest.approx(0.04)
        fluid = sim.state.fluid
        np.testing.assert_array_equal(z["pos"][-1], sim.state.pos[fluid].numpy().astype(z["pos"].dtype))


def test_vtk_without_frames_is_refused_before_an_earlier_run_is_replaced(tmp_path):
    base = ["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.01", "--out", "o", "--quiet", "--no-tensorboard"]
    assert _run(base, tmp_path).returncode == 0
    out = _run(base + ["--overwrite", "--vtk"], tmp_path)
    assert out.returncode == 2 and "give --frame-dt too" in out.stderr
    assert (tmp_path / "o" / "stats.jsonl").exists()  # the earlier run is still there


def test_help_shows_the_defaults_and_generate_does_not_refer_to_itself():
    out = subprocess.run([sys.executable, "-m", "torchsph", "run", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert "default 50)" in out.stdout and "floating precision" in out.stdout
    gen = subprocess.run([sys.executable, "-m", "torchsph", "generate", "--help"], capture_output=True, text=True,
                         cwd=ROOT)
    assert "generate --help" not in gen.stdout and "(default: None)" not in gen.stdout.split("--train")[0]


@pytest.mark.parametrize("args, message", [
    (["--spacing", "0.05", "--set", "spacing=0.04"], "--spacing 0.05 and --set spacing=0.04 disagree"),
    (["--set", "width=5"], "parameter 'width' of scene 'dam_break_2d' (5) must not exceed tank_length"),
])
def test_parameter_conflicts_name_the_parameter(tmp_path, args, message):
    out = _run(["run", "dam_break_2d", "--t-end", "0.01", "--out", "o", "--quiet"] + args, tmp_path)
    assert out.returncode == 2 and message in out.stderr and not (tmp_path / "o").exists()


def test_generate_into_an_unwritable_folder_is_one_line(tmp_path):
    if os.geteuid() != 0 or not os.path.isdir("/sys"):
        pytest.skip("needs a folder this user cannot write into even as root (/sys)")
    out = _run(["generate", "dam_break_2d", "--out", "/sys/ds", "--train", "1", "--valid", "0", "--test", "0",
                "--quiet"], tmp_path)
    assert out.returncode == 2 and "cannot write /sys/ds" in out.stderr and "Traceback" not in out.stderr


def test_the_progress_bar_never_shows_nan():
    import io

    from torchsph.io.progress import Progress

    stream = io.StringIO()
    bar = Progress(1.0, stream=stream)
    bar.update(0.0)
    bar.update(0.5, final=True)
    assert "nan" not in stream.getvalue() and "eta ?" in stream.getvalue()
