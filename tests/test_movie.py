"""Movies of a run: PNG frames (always), GIF (imageio, read back with Pillow) and MP4
(imageio-ffmpeg, read back with imageio), each frame with its time stamp and colour bar."""

import os

import numpy as np
import pytest
from PIL import Image

from torchsph.cli import main


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("movie") / "run"
    assert main(["run", "dam_break_2d", "--spacing", "0.1", "--t-end", "0.06", "--frame-dt", "0.02", "--out", str(out),
                 "--quiet", "--no-tensorboard"]) == 0
    return out


def test_png_frames_one_per_recorded_frame(run, tmp_path):
    assert main(["render", str(run), "--out", str(tmp_path / "frames"), "--quiet", "--field", "density"]) == 0
    names = sorted(os.listdir(tmp_path / "frames"))
    with np.load(run / "trajectory.npz") as z:
        assert names == [f"frame_{k:05d}.png" for k in range(len(z["t"]))]
    img = np.asarray(Image.open(tmp_path / "frames" / names[-1]))
    assert img.shape[1] > 480 and img.shape[2] == 3  # the image and its colour bar
    first = np.asarray(Image.open(tmp_path / "frames" / names[0]))
    assert not np.array_equal(first, img)  # the fluid moved


def test_gif(run, tmp_path):
    pytest.importorskip("imageio", reason="imageio is not installed (pip install -e '.[movies]')")
    assert main(["render", str(run), "--out", str(tmp_path / "run.gif"), "--quiet"]) == 0
    with Image.open(tmp_path / "run.gif") as gif, np.load(run / "trajectory.npz") as z:
        assert gif.n_frames == len(z["t"])
    assert not any(f.startswith("run.tmp") for f in os.listdir(tmp_path))


def test_mp4(run, tmp_path):
    imageio = pytest.importorskip("imageio.v2", reason="imageio is not installed")
    pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is not installed (pip install -e '.[movies]')")
    assert main(["render", str(run), "--out", str(tmp_path / "run.mp4"), "--quiet", "--field", "pressure"]) == 0
    with imageio.get_reader(str(tmp_path / "run.mp4"), format="FFMPEG") as reader:
        frames = [f for f in reader]
    with np.load(run / "trajectory.npz") as z:
        assert len(frames) == len(z["t"])


def test_render_errors(run, tmp_path, capsys):
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "x.gif")]) == 2
    assert "run with --frame-dt" in capsys.readouterr().err
    for flag, value, message in (("--width", "0", "width must be a whole number"), ("--width", "-5", "width must be"),
                                 ("--fps", "nan", "fps must be > 0"), ("--fps", "0", "fps must be > 0")):
        assert main(["render", str(run), "--out", str(tmp_path / "f"), flag, value, "--quiet"]) == 2
        assert message in capsys.readouterr().err


def test_unwritable_outputs_are_one_line_errors(run, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["render", str(run), "--out", str(tmp_path / "afile" / "x.gif"), "--quiet"]) == 2
    assert main(["render", str(run), "--out", str(tmp_path / "afile"), "--quiet"]) == 2
    assert main(["export", str(run), "--vtk", "--out", str(tmp_path / "afile")]) == 2
    err = capsys.readouterr().err
    assert err.count("torchsph: error: cannot write") == 3 and "Exception ignored" not in err


def test_a_render_that_cannot_be_made_is_refused_before_drawing(run, tmp_path, capfd):
    assert main(["render", str(run), "--out", str(tmp_path / "dam.avi"), "--quiet"]) == 2
    assert main(["render", str(run), "--out", str(tmp_path / "x.gif"), "--axis", "0", "--quiet"]) == 2
    err = capfd.readouterr().err
    assert "movies are .mp4 or .gif" in err and "this run is 2D" in err
    assert not (tmp_path / "dam.avi").exists() and not (tmp_path / "x.gif").exists()


def test_a_read_only_folder_is_refused_before_drawing(run, tmp_path, capfd):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders: the unwritable-folder case needs another user")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    pytest.importorskip("imageio", reason="imageio is not installed")
    assert main(["render", str(run), "--out", str(ro / "x.gif"), "--quiet"]) == 2
    err = capfd.readouterr().err
    assert "cannot write" in err and "Exception ignored" not in err


def test_an_unwritable_gif_leaves_no_finaliser_noise(run, tmp_path):
    """In a fresh interpreter (the writer's finaliser runs at exit): one line, nothing else."""
    import subprocess
    import sys

    pytest.importorskip("imageio", reason="imageio is not installed")
    if os.geteuid() != 0 or not os.path.isdir("/sys"):
        pytest.skip("needs a folder this user cannot write into even as root (/sys)")
    out = subprocess.run([sys.executable, "-m", "torchsph", "render", str(run), "--out", "/sys/x.gif", "--quiet"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "cannot write /sys/x.gif" in out.stderr


def test_the_view_holds_fluid_above_the_walls():
    from torchsph.io.render import frame_box

    walls = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    fluid = np.array([[[0.5, 0.5]], [[0.5, 1.6]], [[np.nan, np.nan]]])
    lo, hi = frame_box([-1, -1], [3, 3], walls, 0.1, fluid)
    assert lo == pytest.approx([-0.1, -0.1]) and hi == pytest.approx([1.1, 1.7])
    assert frame_box([-1, -1], [3, 3], np.zeros((0, 2)), 0.1, fluid) == ([-1, -1], [3, 3])


def test_the_colour_bar_label_is_not_cut():
    """The label's width is measured: the unit of a density bar is drawn whole."""
    from PIL import ImageDraw

    from torchsph.io.render import with_colorbar

    img = np.full((100, 50, 3), 255, dtype=np.uint8)
    out = with_colorbar(img, 1093.0, 998.0, "kg/m^3")
    width = ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength("kg/m^3")
    assert out.shape[1] >= 50 + 6 + 12 + width
