"""Pictures of the flow: particles splatted into an RGB image, coloured by a scalar (speed).

2D scenes are drawn as they are; 3D scenes are projected along one axis (orthographic, the
particles nearest the viewer on top) or cut to a slab around a plane. No plotting library is
needed: the particles are rasterised with numpy, a colour bar is drawn beside them, and PNG
files are written with Pillow.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np

# viridis, sampled at 9 points (van der Walt & Smith, matplotlib's default map)
_VIRIDIS = np.array(
    [
        [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
        [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
    ],
    dtype=np.float64,
)
BACKGROUND = np.array([255, 255, 255], dtype=np.uint8)
WALL = np.array([150, 150, 150], dtype=np.uint8)


def colormap(values: np.ndarray) -> np.ndarray:
    """Viridis colours ``[..., 3]`` uint8 for values in [0, 1]."""
    v = np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.floor(v).astype(int).clip(0, len(_VIRIDIS) - 2)
    t = (v - lo)[..., None]
    return ((1 - t) * _VIRIDIS[lo] + t * _VIRIDIS[lo + 1]).round().astype(np.uint8)


def _splat(img, depth, px, py, colours, z, radius_px):
    """Draw disks; a particle nearer the viewer (smaller z) wins a pixel."""
    h, w, _ = img.shape
    r = max(0, int(np.ceil(radius_px)))
    offs = [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1) if dx * dx + dy * dy <= max(radius_px, 0.5) ** 2]
    for dx, dy in offs:
        x, y = px + dx, py + dy
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        x, y, c, zz = x[ok], y[ok], colours[ok], z[ok]
        # far to near, so that for each pixel the last (nearest) write wins
        order = np.argsort(-zz, kind="stable")
        x, y, c, zz = x[order], y[order], c[order], zz[order]
        closer = zz <= depth[y, x]
        img[y[closer], x[closer]] = c[closer]
        depth[y[closer], x[closer]] = zz[closer]


def render_particles(
    pos: np.ndarray,
    values: np.ndarray,
    *,
    lower: Sequence[float],
    upper: Sequence[float],
    spacing: float,
    boundary_pos: Optional[np.ndarray] = None,
    vmax: Optional[float] = None,
    width: int = 480,
    axis: int = 2,
    slab: Optional[Tuple[float, float]] = None,
) -> np.ndarray:
    """An RGB image ``[H, W, 3]`` uint8 of particles coloured by ``values`` (0 .. ``vmax``).

    Args:
        pos: fluid positions ``[N, d]``; ``values`` ``[N]`` (e.g. speed).
        lower, upper: the box to frame; spacing: particle spacing (sets the disk size).
        boundary_pos: wall particles, drawn grey behind the fluid.
        axis: for 3D, the axis projected away (default z: a side view in x-y).
        slab: for 3D, keep only particles with ``slab[0] <= x[axis] <= slab[1]`` (a cut).
    """
    pos = np.asarray(pos, dtype=np.float64)
    d = pos.shape[1] if pos.ndim == 2 else len(lower)
    keep_axes = [a for a in range(d) if a != axis] if d == 3 else [0, 1]
    lo = np.array([lower[a] for a in keep_axes])
    hi = np.array([upper[a] for a in keep_axes])
    span = np.maximum(hi - lo, 1e-12)
    height = max(8, int(round(width * span[1] / span[0])))
    scale = (width - 1) / span[0]
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    depth = np.full((height, width), np.inf)

    def pixels(x):
        px = np.round((x[:, keep_axes[0]] - lo[0]) * scale).astype(int)
        py = np.round((hi[1] - x[:, keep_axes[1]]) * scale).astype(int)  # y up
        return px, py

    radius_px = 0.5 * spacing * scale
    values = np.asarray(values, dtype=np.float64)
    if d == 3 and slab is not None:
        sel = (pos[:, axis] >= slab[0]) & (pos[:, axis] <= slab[1])
        pos, values = pos[sel], values[sel]
    if boundary_pos is not None and len(boundary_pos):
        b = np.asarray(boundary_pos, dtype=np.float64)
        if d == 3 and slab is not None:
            b = b[(b[:, axis] >= slab[0]) & (b[:, axis] <= slab[1])]
        bx, by = pixels(b)
        _splat(img, np.full_like(depth, np.inf), bx, by, np.repeat(WALL[None], len(b), 0), np.zeros(len(b)), radius_px)
    if len(pos):
        top = vmax if vmax is not None else float(np.nanmax(values)) if len(values) else 1.0
        colours = colormap(values / max(top, 1e-12))
        px, py = pixels(pos)
        z = pos[:, axis] if d == 3 else np.zeros(len(pos))
        if d == 3:  # nearest the viewer = largest coordinate along the view axis
            z = -z
        _splat(img, depth, px, py, colours, z, radius_px)
    return img


def frame_box(lower, upper, walls: np.ndarray, spacing: float, fluid: np.ndarray = None):
    """The box to draw: around the walls and the fluid of every frame (``fluid``, ``[F, N, d]``
    or ``[N, d]``; one spacing out), so that a splash over the walls is drawn; without walls,
    the domain ``[lower, upper]`` (it holds room for splashes)."""
    if not len(walls):
        return list(lower), list(upper)
    pts = [walls]
    if fluid is not None:
        f = np.asarray(fluid).reshape(-1, walls.shape[1])
        f = f[np.isfinite(f).all(1)]
        if len(f):
            pts.append(f)
    allp = np.concatenate(pts)
    return list(allp.min(0) - spacing), list(allp.max(0) + spacing)


def with_colorbar(img: np.ndarray, vmax: float, vmin: float = 0.0, unit: str = "m/s") -> np.ndarray:
    """The image with a vertical colour bar on the right (top = ``vmax``, bottom = ``vmin``)."""
    h = img.shape[0]
    bar = colormap(np.linspace(1.0, 0.0, h))[:, None, :].repeat(12, axis=1)
    gap = np.full((h, 6, 3), 255, dtype=np.uint8)
    out = np.concatenate([img, gap, bar], axis=1)
    try:  # label the bar's top with vmax when Pillow has its default font
        from PIL import Image, ImageDraw

        top, bottom = f"{vmax:.3g}", f"{vmin:.3g}"
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        room = 4 + max(probe.textlength(text) for text in (top, bottom, unit))
        pil = Image.fromarray(np.concatenate([out, np.full((h, int(room), 3), 255, dtype=np.uint8)], axis=1))
        draw = ImageDraw.Draw(pil)
        # the value at the top, its unit on the line below (a label as wide as it needs)
        draw.text((out.shape[1] + 2, 0), top, fill=(0, 0, 0))
        draw.text((out.shape[1] + 2, 12), unit, fill=(0, 0, 0))
        draw.text((out.shape[1] + 2, h - 12), bottom, fill=(0, 0, 0))
        return np.asarray(pil)
    except Exception:  # no font: the bar alone
        return out


def save_png(img: np.ndarray, path: str) -> None:
    from PIL import Image

    Image.fromarray(img).save(path)
