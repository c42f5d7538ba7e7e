"""Pictures of coverage maps from arrays: integer display classes plus one colour table.

Everything here takes arrays (cell classes, revealed masks, poses in metres) and returns
pictures (uint8 RGB images, PNG bytes); it knows nothing of coverage maps, raycasting or
episode records (rebuilding a map from a record is :meth:`CoverageMap.from_record`; the
two meet in :mod:`cvm_bench.coverage.pictures`).

Drawing is one indexing operation, ``COLORS[classes]``; each floor is drawn
top-down with +y up and +x right, floors side by side from floor 0 on the left,
separated by a thin bar. A map cell becomes ``scale`` x ``scale`` pixels.
"""

from __future__ import annotations

from enum import IntEnum
from pathlib import Path

import numpy as np

from cvm_bench.coverage.floorplan import CellClass
from cvm_bench.io import atomic_write_bytes

__all__ = ["COLORS", "Display", "compose", "compose_values", "display_classes", "draw_overlay", "gif_bytes", "map_image", "map_picture",
           "png_bytes", "save_png"]


class Display(IntEnum):
    """What a pixel shows; index into :data:`COLORS`."""

    OUTSIDE = 0
    WALL = 1
    FLOOR_UNSEEN = 2
    FLOOR_SEEN = 3
    RAMP_UNSEEN = 4
    RAMP_SEEN = 5
    PATH = 6
    START = 7
    GOAL = 8
    ROBOT = 9
    SEPARATOR = 10


COLORS = np.array([
    [255, 255, 255],  # OUTSIDE
    [40, 40, 40],  # WALL
    [200, 200, 200],  # FLOOR_UNSEEN
    [120, 190, 240],  # FLOOR_SEEN
    [215, 190, 150],  # RAMP_UNSEEN
    [190, 150, 90],  # RAMP_SEEN
    [230, 60, 40],  # PATH
    [40, 170, 60],  # START
    [250, 200, 0],  # GOAL
    [150, 30, 160],  # ROBOT
    [255, 255, 255],  # SEPARATOR
], dtype=np.uint8)

_GAP_CELLS = 6  # separator width between floors, in cells


def display_classes(classes: np.ndarray, revealed: np.ndarray) -> np.ndarray:
    """(F, H, W) :class:`CellClass` + (F, H, W) bool revealed -> (F, H, W) uint8 :class:`Display`."""
    lut_unseen = np.zeros(len(CellClass), np.uint8)
    lut_seen = np.zeros(len(CellClass), np.uint8)
    for cell, unseen, seen in ((CellClass.OUTSIDE, Display.OUTSIDE, Display.OUTSIDE),
                               (CellClass.FLOOR, Display.FLOOR_UNSEEN, Display.FLOOR_SEEN),
                               (CellClass.WALL, Display.WALL, Display.WALL),
                               (CellClass.RAMP, Display.RAMP_UNSEEN, Display.RAMP_SEEN)):
        lut_unseen[cell], lut_seen[cell] = unseen, seen
    c = np.asarray(classes)
    return np.where(np.asarray(revealed, bool), lut_seen[c], lut_unseen[c])


def _disc_cells(row: float, col: float, radius_cells: float, shape) -> tuple[np.ndarray, np.ndarray]:
    r = int(np.ceil(radius_cells))
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    keep = di**2 + dj**2 <= radius_cells**2
    ii, jj = int(np.floor(row)) + di[keep], int(np.floor(col)) + dj[keep]
    ok = (ii >= 0) & (ii < shape[0]) & (jj >= 0) & (jj < shape[1])
    return ii[ok], jj[ok]


def draw_overlay(disp: np.ndarray, origin, cell_size: float, trajectory=None, start=None, goal=None,
                  robot=None, marker_m: float = 0.25) -> np.ndarray:
    """Draw the path (polyline per floor), start, goal and robot markers into display classes (in place).

    trajectory: (T, >=2 or 4) rows [x, y, (yaw, floor)]; start / goal / robot: [x, y, floor]."""
    _, h, w = disp.shape
    ox, oy = origin
    if trajectory is not None and len(trajectory) > 0:
        t = np.asarray(trajectory, dtype=np.float64)
        fl = t[:, 3].astype(np.int64) if t.shape[1] > 3 else np.zeros(len(t), np.int64)
        if len(t) == 1:
            seg_a, seg_b, seg_f = t[:1, :2], t[:1, :2], fl[:1]
        else:
            same = fl[1:] == fl[:-1]  # no line across a floor change
            seg_a, seg_b, seg_f = t[:-1, :2][same], t[1:, :2][same], fl[:-1][same]
        length = np.hypot(*(seg_b - seg_a).T)
        steps = np.maximum(1, np.ceil(length / (cell_size / 2)).astype(np.int64))
        seg = np.repeat(np.arange(len(seg_a)), steps + 1)
        frac = np.concatenate([np.linspace(0, 1, k + 1) for k in steps]) if len(steps) else np.zeros(0)
        pts = seg_a[seg] + (seg_b[seg] - seg_a[seg]) * frac[:, None]
        ii = np.floor((pts[:, 1] - oy) / cell_size).astype(np.int64)
        jj = np.floor((pts[:, 0] - ox) / cell_size).astype(np.int64)
        ok = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w) & (seg_f[seg] >= 0) & (seg_f[seg] < disp.shape[0])
        disp[seg_f[seg][ok], ii[ok], jj[ok]] = Display.PATH
    for pt, cls in ((start, Display.START), (goal, Display.GOAL), (robot, Display.ROBOT)):
        if pt is None:
            continue
        f = int(pt[2]) if len(pt) > 2 else 0
        if 0 <= f < disp.shape[0]:
            ii, jj = _disc_cells((pt[1] - oy) / cell_size, (pt[0] - ox) / cell_size, marker_m / cell_size, (h, w))
            disp[f, ii, jj] = cls
    return disp


def compose(disp: np.ndarray, scale: int | None = None) -> np.ndarray:
    """(F, H, W) display classes -> uint8 RGB image (H*s, (F*W + (F-1)*gap)*s, 3), +y up, floors left to right."""
    f, h, w = disp.shape
    if scale is None:
        scale = max(1, int(np.ceil(320 / max(h, f * w))))
    gap = np.full((h, _GAP_CELLS), Display.SEPARATOR, np.uint8)
    parts = []
    for k in range(f):
        if k:
            parts.append(gap)
        parts.append(disp[k][::-1])  # row 0 of the map is the lowest y: flip so +y is up
    board = np.concatenate(parts, axis=1)
    img = COLORS[board]
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    return np.ascontiguousarray(img)


def compose_values(values: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """(F, H, W) per-cell values -> (H, F*W + (F-1)*gap) laid out as :func:`compose` lays out a map at scale 1
    (+y up, floors left to right, ``fill`` in the separators): pixel (r, c) of a scale-1 image is cell value (r, c)."""
    f, h, w = values.shape
    gap = np.full((h, _GAP_CELLS), fill, dtype=values.dtype)
    parts = []
    for k in range(f):
        if k:
            parts.append(gap)
        parts.append(values[k][::-1])
    return np.concatenate(parts, axis=1)


def map_image(classes: np.ndarray, revealed: np.ndarray, origin, cell_size: float, trajectory=None, start=None,
              goal=None, robot=None, scale: int | None = None) -> np.ndarray:
    """uint8 (H', W', 3) RGB image of a map.

    classes: (F, H, W) :class:`CellClass`; revealed: (F, H, W) bool; origin: (x, y) metres of
    cell (0, 0)'s corner; cell_size: metres per cell. trajectory: optional (T, 4) [x, y, yaw,
    floor] path; start, goal, robot: optional [x, y, floor]. scale: pixels per cell (None:
    enough for a 320 px long side).
    """
    disp = display_classes(classes, revealed)
    draw_overlay(disp, origin, cell_size, trajectory, start, goal, robot)
    return compose(disp, scale)


def _check_rgb(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected a uint8 (H, W, 3) image, got {img.dtype} {img.shape}")
    return img


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of a uint8 (H, W, 3) image."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", _check_rgb(image), extension=".png")


def gif_bytes(frames: list[np.ndarray], fps: float = 10.0) -> bytes:
    """Animated GIF of uint8 (H, W, 3) frames (the last one held for at least one second)."""
    import imageio.v3 as iio

    frames = [_check_rgb(f) for f in frames]
    if not frames:
        raise ValueError("gif_bytes needs at least one frame")
    durations = [1000.0 / fps] * (len(frames) - 1) + [max(1000.0, 1000.0 / fps)]
    if len(frames) == 1:  # an episode of 0 or 1 poses: a one-frame GIF (PIL wants a number, not a list, here)
        return iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=durations[0], loop=0)
    return iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=durations, loop=0)


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write a uint8 (H, W, 3) image as PNG (atomically: temp file, then rename)."""
    try:
        data = png_bytes(image)
    except ValueError as e:
        raise ValueError(f"save_png: {e}") from None
    path = Path(path)
    atomic_write_bytes(path, data)
    return path


# ---------------------------------------------------------------------- the annotated picture
_LEGEND = (("start", Display.START, "disc"), ("goal", Display.GOAL, "disc"), ("path", Display.PATH, "line"),
           ("robot at the end", Display.ROBOT, "disc"), ("revealed floor", Display.FLOOR_SEEN, "box"),
           ("unseen floor", Display.FLOOR_UNSEEN, "box"), ("wall", Display.WALL, "box"),
           ("stairwell", Display.RAMP_SEEN, "box"))
_NICE_M = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow's bundled scalable font
    except TypeError:  # pragma: no cover  (Pillow < 10.1: a fixed bitmap font)
        return ImageFont.load_default()


def map_picture(classes: np.ndarray, revealed: np.ndarray, origin, cell_size: float, trajectory=None, start=None,
                goal=None, robot=None, title: str = "", size: int = 800) -> np.ndarray:
    """The map as a picture to read: uint8 (H, W, 3) RGB with a title bar, every floor labelled
    (side by side, +y up), a legend (start, goal, path, robot, revealed / unseen floor, wall,
    stairwell when the plan has one) and a metre scale bar. The map's long side is about
    ``size`` pixels. Arguments as :func:`map_image`.
    """
    from PIL import Image, ImageDraw

    classes = np.asarray(classes)
    f, h, w = classes.shape
    board_w = f * w + (f - 1) * _GAP_CELLS
    scale = max(1, int(round(size / max(h, board_w))))
    disp = display_classes(classes, revealed)
    draw_overlay(disp, origin, cell_size, trajectory, start, goal, robot, marker_m=max(0.25, 5 * cell_size))
    board = compose(disp, scale)
    pad, title_h, label_h, legend_h = 16, 46, (26 if f > 1 else 0), 64
    width = max(board.shape[1] + 2 * pad, 720)
    height = title_h + label_h + board.shape[0] + legend_h
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    x0, y0 = (width - board.shape[1]) // 2, title_h + label_h
    canvas.paste(Image.fromarray(board), (x0, y0))
    d = ImageDraw.Draw(canvas)
    ink = (20, 20, 20)
    d.text((pad, 12), title, fill=ink, font=_font(20))
    d.line([(0, title_h - 4), (width, title_h - 4)], fill=(200, 200, 200), width=1)
    if f > 1:
        for k in range(f):
            d.text((x0 + (k * (w + _GAP_CELLS)) * scale + 4, title_h + 2), f"floor {k}", fill=ink, font=_font(16))
    # legend: swatches in one row (two if it does not fit), then the scale bar on the right
    font = _font(15)
    has_ramp = bool((classes == CellClass.RAMP).any())
    items = [it for it in _LEGEND if it[0] != "stairwell" or has_ramp]
    bar_m = next((m for m in _NICE_M if m / cell_size * scale >= 0.12 * board.shape[1]), _NICE_M[-1])
    bar_px = int(round(bar_m / cell_size * scale))
    x, y = pad, y0 + board.shape[0] + 12
    right = width - pad - bar_px - 60
    for name, cls, kind in items:
        tw = int(d.textlength(name, font=font))
        if x + 22 + tw > right and x > pad:
            x, y = pad, y + 24
        c = tuple(int(v) for v in COLORS[cls])
        if kind == "disc":
            d.ellipse([x, y + 2, x + 14, y + 16], fill=c, outline=ink)
        elif kind == "line":
            d.line([(x, y + 9), (x + 16, y + 9)], fill=c, width=4)
        else:
            d.rectangle([x, y + 2, x + 14, y + 16], fill=c, outline=(120, 120, 120))
        d.text((x + 20, y + 1), name, fill=ink, font=font)
        x += 20 + tw + 18
    bx, by = width - pad - bar_px, y0 + board.shape[0] + 22
    d.rectangle([bx, by, bx + bar_px, by + 5], fill=ink)
    for tx in (bx, bx + bar_px):
        d.line([(tx, by - 5), (tx, by + 10)], fill=ink, width=2)
    label = f"{bar_m:g} m"
    d.text((bx + bar_px / 2 - d.textlength(label, font=font) / 2, by + 12), label, fill=ink, font=font)
    return np.asarray(canvas, dtype=np.uint8)
