"""Movies of a run: ``trajectory.npz`` rendered frame by frame (2D as it is, 3D projected along
an axis), coloured by speed, pressure or density on one colour scale for the whole run, with a
colour bar and the time of each frame; written as MP4 or GIF (imageio, with imageio-ffmpeg for
MP4: ``pip install torchsph[movies]``) or as a folder of PNG files (no extra package)."""

from __future__ import annotations

import os

import numpy as np

from .progress import Progress
from .render import frame_box, render_particles, save_png, with_colorbar

FIELDS = {"speed": "m/s", "pressure": "Pa", "density": "kg/m^3"}


def _values(z, k, field):
    if field == "speed":
        return np.linalg.norm(z["vel"][k].astype(np.float64), axis=1)
    return z[{"pressure": "p", "density": "rho"}[field]][k].astype(np.float64)


def _stamp(img: np.ndarray, text: str) -> np.ndarray:
    try:
        from PIL import Image, ImageDraw

        pil = Image.fromarray(img)
        ImageDraw.Draw(pil).text((4, 2), text, fill=(0, 0, 0))
        return np.asarray(pil)
    except Exception:  # no font: the frame without its time
        return img


def _writer(out: str, fps: float):
    ext = os.path.splitext(out)[1].lower()
    if ext and ext not in (".mp4", ".gif") and not os.path.isdir(out):
        raise ValueError(f"cannot write {out}: movies are .mp4 or .gif; give one of those, or a folder name "
                         "without an extension for PNG frames")
    if ext not in (".mp4", ".gif"):
        return None
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ValueError(f"writing {ext} needs imageio: pip install imageio imageio-ffmpeg "
                         "(or pip install -e '.[movies]'), or give a folder for PNG frames") from None
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg, or write a .gif") from None
        return lambda path: imageio.get_writer(path, fps=fps, macro_block_size=1, format="FFMPEG")
    return lambda path: imageio.get_writer(path, mode="I", duration=1.0 / fps, loop=0, format="GIF")


def render_run(run_dir: str, out: str, *, field: str = "speed", fps: float = 10.0, width: int = 480, axis: int = 2,
               progress: bool = True) -> str:
    """Render ``RUN_DIR/trajectory.npz`` to ``out`` (``.mp4``, ``.gif`` or a folder of PNGs);
    returns ``out``. The file is written under a temporary name and renamed when complete."""
    from .._checks import check_choice

    check_choice("field", field, FIELDS)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if not (isinstance(width, int) and 16 <= width <= 8192):
        raise ValueError(f"width must be a whole number of pixels in [16, 8192], got {width!r}")
    path = os.path.join(run_dir, "trajectory.npz")
    if not os.path.exists(path):
        raise ValueError(f"no trajectory.npz in {run_dir}: run with --frame-dt to record frames")
    make = _writer(out, fps)
    parent = os.path.dirname(os.path.abspath(out))
    if make is not None and not os.path.isdir(parent):
        raise ValueError(f"cannot write {out}: {parent} is not an existing folder; create it or choose another --out")
    if make is None and os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"cannot write PNG frames to {out}: it is a file; give a folder or a .mp4 / .gif name")
    with np.load(path) as npz:
        z = {k: npz[k] for k in npz.files}
    dim = z["pos"].shape[-1]
    if dim == 2 and axis != 2:
        raise ValueError(f"--axis {axis} projects a 3D run; this run is 2D (drop --axis)")
    n = len(z["t"])
    vals = [_values(z, k, field) for k in range(n)]
    finite = np.concatenate([v[np.isfinite(v)] for v in vals]) if n else np.zeros(1)
    vmin = 0.0 if field == "speed" else float(finite.min())
    vmax = max(float(finite.max()), vmin + 1e-12)
    walls = z["boundary_pos"]
    lo, hi = frame_box(z["box"][0], z["box"][1], walls, float(z["spacing"]), z["pos"])
    bar = Progress(n, enabled=progress, label="render ", unit="frames")
    tmp = None
    if make is None:
        os.makedirs(out, exist_ok=True)
        writer = None
    else:
        root, ext = os.path.splitext(out)
        tmp = f"{root}.tmp{ext}"
        try:  # the GIF writer opens its file only when it closes: try it here, before any frame is drawn
            open(tmp, "wb").close()
        except OSError as exc:
            raise ValueError(f"cannot write {out}: {exc.strerror}; choose another --out") from None
        writer = make(tmp)
    done = False
    try:
        for k in range(n):
            keep = np.isfinite(z["pos"][k]).all(1)
            img = render_particles(z["pos"][k][keep], vals[k][keep] - vmin, lower=lo, upper=hi,
                                   spacing=float(z["spacing"]), boundary_pos=walls, vmax=vmax - vmin, width=width,
                                   axis=axis)
            img = _stamp(with_colorbar(img, vmax, vmin, FIELDS[field]), f"t = {float(z['t'][k]):.3f} s   {field}")
            if writer is None:
                save_png(img, os.path.join(out, f"frame_{k:05d}.png"))
            else:
                writer.append_data(img[: img.shape[0] // 2 * 2, : img.shape[1] // 2 * 2])  # even sizes for video
            bar.update(k + 1)
        done = True
    finally:
        if writer is not None:
            writer.close()
        if tmp is not None and not done and os.path.exists(tmp):  # a render that failed leaves no half file
            os.remove(tmp)
    if tmp is not None:
        os.replace(tmp, out)
    bar.update(n, "done", final=True)
    return out
