import io
import json
import os

import numpy as np
import torch
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchsph import Simulation, make_scene
from torchsph.cli import main
from torchsph.io.render import colormap, render_particles
from torchsph.io.tensorboard import TensorBoardLogger


def read_events(log_dir):
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 0, "histograms": 0, "tensors": 0})
    acc.Reload()
    return acc


def scalar_map(acc, tag):
    return {e.step: e.value for e in acc.Scalars(tag)}


def test_logged_scalars_equal_step_infos(tmp_path):
    sim = Simulation(make_scene("dam_break_2d", spacing=0.1), source="VD+PS", dt=0.005)
    logger = TensorBoardLogger(str(tmp_path), histograms_every=4, images_every=4, history_every=3).attach(sim)
    infos = [sim.step() for _ in range(8)]
    logger.close()
    acc = read_events(tmp_path)
    tags = acc.Tags()["scalars"]
    for tag in ("scene0/iterations/VD", "scene0/iterations/PS", "scene0/residual/VD", "scene0/residual/PS",
                "scene0/converged/VD", "scene0/converged/PS", "scene0/density/error_mean", "scene0/density/error_max", "scene0/volume_ratio", "scene0/ekin",
                "scene0/vmax", "scene0/cfl", "scene0/dt", "scene0/neighbors/mean", "scene0/neighbors/max",
                "scene0/ms/neighbors", "scene0/ms/forces", "scene0/ms/solve_VD", "scene0/ms/solve_PS",
                "scene0/ms/pressure", "scene0/ms/integrate", "scene0/ms/total", "summary/iterations_per_step"):
        assert tag in tags, tag
    for info in infos:
        s = info.step
        assert scalar_map(acc, "scene0/iterations/VD")[s] == info.iterations["VD"][0]
        assert scalar_map(acc, "scene0/residual/PS")[s] == pytest.approx(info.residual["PS"][0], rel=1e-6)
        assert scalar_map(acc, "scene0/converged/VD")[s] == float(info.converged["VD"][0])
        assert scalar_map(acc, "scene0/volume_ratio")[s] == pytest.approx(info.volume_ratio[0], rel=1e-6)
        assert scalar_map(acc, "scene0/vmax")[s] == pytest.approx(info.vmax[0], rel=1e-6)
        assert scalar_map(acc, "scene0/density/error_max")[s] == pytest.approx(info.density_max[0] - 1, rel=1e-5, abs=1e-9)
        assert scalar_map(acc, "scene0/ms/total")[s] == pytest.approx(info.ms["total"], rel=1e-5)
    # convergence curves of the sampled steps (3 and 6): residual per iteration, readable as a curve
    curve = acc.Scalars("scene0_convergence/VD/step0000003")
    assert [e.step for e in curve] == list(range(len(curve)))
    expected = infos[2].history["VD"]
    assert [e.value for e in curve] == pytest.approx([h[0] for h in expected], rel=1e-6)
    assert "scene0_convergence/PS/step0000006" in tags and "scene0_convergence/VD/step0000004" not in tags
    assert infos[3].history is None  # only sampled steps record it
    # histograms and images at their cadence
    assert {"scene0/hist/pressure", "scene0/hist/density", "scene0/hist/speed"} <= set(acc.Tags()["histograms"])
    assert [e.step for e in acc.Histograms("scene0/hist/speed")] == [4, 8]
    images = acc.Images("scene0/speed")
    assert [e.step for e in images] == [0, 4, 8]
    from PIL import Image

    expected_shape = logger.render(sim).shape
    img = Image.open(io.BytesIO(images[-1].encoded_image_string))
    assert (img.height, img.width) == expected_shape[:2] == (images[-1].height, images[-1].width)
    # configuration as text
    assert "config" in [t.split("/")[0] for t in acc.Tags()["tensors"]]


def test_batched_scenes_get_their_own_tags(tmp_path):
    scenes = [make_scene("shear_wave", spacing=0.1, v0=1.0), make_scene("shear_wave", spacing=0.1, v0=0.25)]
    sim = Simulation(scenes, source="DI", dt=0.01)
    logger = TensorBoardLogger(str(tmp_path), images_every=0, histograms_every=0).attach(sim)
    infos = [sim.step() for _ in range(3)]
    logger.close()
    acc = read_events(tmp_path)
    for k in range(2):
        vmax = scalar_map(acc, f"scene{k}/vmax")
        assert [vmax[i.step] for i in infos] == pytest.approx([i.vmax[k] for i in infos], rel=1e-6)
    assert scalar_map(acc, "scene0/vmax")[3] > 3 * scalar_map(acc, "scene1/vmax")[3]


def test_user_writer_and_hparams(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(tmp_path))
    sim = Simulation(make_scene("shear_wave", spacing=0.1), source="VD", dt=0.01)
    logger = TensorBoardLogger(writer=writer, images_every=0).attach(sim)
    sim.step()
    logger.close()
    # the HParams plugin record and the custom-scalars layout are in the run
    from tensorboard.backend.event_processing import event_file_loader

    plugins = set()
    for name in os.listdir(tmp_path):
        for event in event_file_loader.EventFileLoader(str(tmp_path / name)).Load():
            for v in event.summary.value:
                if v.metadata.plugin_data.plugin_name:
                    plugins.add(v.metadata.plugin_data.plugin_name)
    assert {"hparams", "custom_scalars", "scalars", "text"} <= plugins


def test_events_survive_a_crash(tmp_path):
    """A run stopped by an error still has its events on disk, flushed by the runner."""
    out = tmp_path / "run"
    rc = main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "1", "--dt", "0.2", "--set", "solver.max_iter=2",
               "--out", str(out), "--quiet"])
    assert rc == 1
    acc = read_events(out / "tensorboard")
    lines = (out / "stats.jsonl").read_text().splitlines()
    assert len(acc.Scalars("scene0/vmax")) == len(lines) >= 1


def test_cli_tensorboard_and_png(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "shear_wave", "--spacing", "0.1", "--t-end", "0.03", "--dt", "0.01", "--out", str(out),
                 "--images-every", "1", "--png", "--quiet"]) == 0
    assert "tensorboard --logdir" in capsys.readouterr().out
    pngs = sorted(os.listdir(out / "images"))
    assert pngs == [f"scene0_speed_{k:07d}.png" for k in range(4)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tensorboard"].endswith("tensorboard")
    assert main(["run", "shear_wave", "--spacing", "0.1", "--t-end", "0.01", "--dt", "0.01", "--out",
                 str(tmp_path / "plain"), "--no-tensorboard", "--quiet"]) == 0
    assert not (tmp_path / "plain" / "tensorboard").exists()


def test_logger_validation(tmp_path):
    with pytest.raises(ValueError, match="needs a log_dir or a SummaryWriter"):
        TensorBoardLogger()
    with pytest.raises(ValueError, match="images_every must be an integer >= 0"):
        TensorBoardLogger(str(tmp_path), images_every=-1)


def test_render_draws_particles_where_they_are():
    pos = np.array([[0.25, 0.75], [0.75, 0.25]])
    img = render_particles(pos, np.array([0.0, 1.0]), lower=[0, 0], upper=[1, 1], spacing=0.1, vmax=1.0, width=101)
    assert img.shape == (101, 101, 3)
    assert tuple(img[25, 25]) == tuple(colormap(np.array(0.0)))  # top-left: the slow particle (y up)
    assert tuple(img[75, 75]) == tuple(colormap(np.array(1.0)))
    assert tuple(img[75, 25]) == (255, 255, 255)
    # 3D: projected along z, the particle nearest the viewer is drawn on top
    pos3 = np.array([[0.5, 0.5, 0.2], [0.5, 0.5, 0.8]])
    img3 = render_particles(pos3, np.array([0.0, 1.0]), lower=[0, 0, 0], upper=[1, 1, 1], spacing=0.1, vmax=1.0, width=51)
    assert tuple(img3[25, 25]) == tuple(colormap(np.array(1.0)))


def test_particles_that_leave_are_counted_in_stats_summary_and_tensorboard(tmp_path):
    """A fluid particle removed at the domain's edge is counted everywhere a run reports to."""
    from torchsph.runner import run_to_directory

    scene = make_scene("dam_break_2d", spacing=0.1, remove_outside=True)
    sim = Simulation(scene, source="DI", dt=0.002)
    sim.state.pos[0] = torch.tensor([-5.0, 0.5], dtype=torch.float64)  # far beyond the left wall
    summary = run_to_directory(sim, 0.01, str(tmp_path / "run"), progress=False,
                               tensorboard={"log_dir": str(tmp_path / "tb")})
    assert summary["particles_lost"] == 1 and summary["num_fluid_final"] == scene.num_fluid - 1
    lines = [json.loads(x) for x in (tmp_path / "run" / "stats.jsonl").read_text().splitlines()]
    assert lines and all(line["num_fluid"] == scene.num_fluid - 1 for line in lines)
    lost = scalar_map(read_events(tmp_path / "tb"), "scene0/particles_lost")
    assert set(lost.values()) == {1.0} and len(lost) == summary["steps"]
