"""Pictures of coverage maps and episode records: where :mod:`fog` (the maps) meets :mod:`render` (arrays in,
pictures out).

    from cvm_bench.coverage.pictures import episode_image
    img = episode_image(record)          # uint8 (H, W, 3): the reveal replayed along the trajectory

An episode record is the room-coverage env's (plan, trajectory [[x, y, yaw, floor], ...], start,
goal, cell_size, fov_deg, max_range, ...); :meth:`CoverageMap.from_record` rebuilds its map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvm_bench.coverage import render
from cvm_bench.coverage.coverage_map import CoverageMap, record_trajectory
from cvm_bench.coverage.floorplan import CellClass
from cvm_bench.io import atomic_write_bytes

__all__ = ["coverage_image", "episode_frames", "episode_gif", "episode_image", "episode_picture", "episode_replay",
           "episode_title", "visitation_image"]


def coverage_image(cov: CoverageMap, trajectory=None, start=None, goal=None, robot=None,
                   scale: int | None = None) -> np.ndarray:
    """uint8 (H', W', 3) RGB image of ``cov`` (see :func:`render.map_image` for the overlays)."""
    return render.map_image(cov.classes, cov.revealed, cov.origin, cov.cell_size, trajectory, start, goal, robot,
                            scale)


def _robot(traj: np.ndarray, steps: int):
    return [traj[steps - 1, 0], traj[steps - 1, 1], traj[steps - 1, 3]] if steps else None


def episode_image(record: dict, scale: int | None = None) -> np.ndarray:
    """uint8 (H, W, 3) RGB final map of an episode record: the reveal replayed along the
    trajectory, all floors side by side, path, start, goal and final robot position drawn."""
    cov = CoverageMap.from_record(record)
    traj = record_trajectory(record)
    return coverage_image(cov, traj, record.get("start"), record.get("goal"), _robot(traj, len(traj)), scale)


def episode_frames(record: dict, num_frames: int = 60, scale: int | None = None) -> list[np.ndarray]:
    """``num_frames`` uint8 RGB images of the episode at evenly spaced steps (the last one is final)."""
    cov = CoverageMap.from_record(record, steps=0)
    traj = record_trajectory(record)
    t = len(traj)
    ends = np.unique(np.linspace(1, max(t, 1), max(1, num_frames)).round().astype(np.int64))
    frames, done = [], 0
    for e in ends:
        e = min(int(e), t)
        cov.reveal_path(traj[done:e])
        done = e
        frames.append(coverage_image(cov, traj[:e], record.get("start"), record.get("goal"), _robot(traj, e), scale))
    return frames


def episode_gif(record: dict, path: str | Path, num_frames: int = 60, fps: float = 10.0,
                scale: int | None = None) -> Path:
    """Write the episode's reveal as an animated GIF at ``path`` (last frame held for one second)."""
    path = Path(path)
    atomic_write_bytes(path, render.gif_bytes(episode_frames(record, num_frames, scale), fps))
    return path


def episode_title(record: dict) -> str:
    """"task · method · episode k · coverage c%" of a record (parts it lacks are left out)."""
    parts = [str(record.get("task", "room coverage"))]
    if record.get("method") is not None:
        parts.append(str(record["method"]))
    if record.get("episode") is not None:
        parts.append(f"episode {record['episode']}")
    cov = record.get("coverage")
    if isinstance(cov, (int, float)) and not isinstance(cov, bool):
        parts.append(f"coverage {100 * cov:.1f}%")
    return "  ·  ".join(parts)


def episode_picture(record: dict, title: str | None = None, size: int = 800) -> np.ndarray:
    """uint8 (H, W, 3) RGB picture of an episode's final map to read: :func:`episode_image`'s map with a
    title (default :func:`episode_title`), a legend and a metre scale bar (:func:`render.map_picture`)."""
    cov = CoverageMap.from_record(record)
    traj = record_trajectory(record)
    return render.map_picture(cov.classes, cov.revealed, cov.origin, cov.cell_size, traj, record.get("start"),
                              record.get("goal"), _robot(traj, len(traj)),
                              episode_title(record) if title is None else title, size)


def episode_replay(record: dict, num_frames: int = 40, curve_points: int = 200, scale: int | None = None) -> dict:
    """The episode replayed once, for a step slider: ``frames`` (uint8 RGB images at ``frame_steps``: fog of war,
    path so far, start, goal, robot), ``frame_coverage`` (coverage so far at each), and the coverage-vs-step
    curve (``curve_steps``, ``curve_coverage``: ``curve_points`` evenly spaced steps). Step k means the first k
    poses revealed (the last frame and curve point are the whole episode)."""
    cov = CoverageMap.from_record(record, steps=0)
    traj = record_trajectory(record)
    t = len(traj)

    def spaced(n: int) -> list[int]:
        return sorted({int(x) for x in np.linspace(min(1, t), t, max(1, min(n, max(t, 1)))).round()})

    frame_steps, curve_steps = spaced(num_frames), spaced(curve_points)
    out = {"frames": [], "frame_steps": frame_steps, "frame_coverage": [], "curve_steps": curve_steps,
           "curve_coverage": [], "steps": t}
    done = 0
    for e in sorted(set(frame_steps) | set(curve_steps)):
        cov.reveal_path(traj[done:e])
        done = e
        if e in curve_steps:
            out["curve_coverage"].append(cov.fraction)
        if e in frame_steps:
            out["frame_coverage"].append(cov.fraction)
            out["frames"].append(coverage_image(cov, traj[:e], record.get("start"), record.get("goal"),
                                                _robot(traj, e), scale))
    return out


HEAT_POOL = 4  # cells per side of a visitation-map bin
# heat colours of the visitation map, from few visits (light) to many (dark red)
_HEAT = np.array([[255, 245, 190], [254, 200, 90], [245, 120, 40], [200, 40, 30], [110, 0, 40]], dtype=np.float64)


def _heat_colors(x: np.ndarray) -> np.ndarray:
    """x in [0, 1] -> uint8 RGB along ``_HEAT``."""
    pos = np.clip(x, 0, 1) * (len(_HEAT) - 1)
    lo = np.minimum(np.floor(pos).astype(np.int64), len(_HEAT) - 2)
    frac = (pos - lo)[..., None]
    return np.round(_HEAT[lo] * (1 - frac) + _HEAT[lo + 1] * frac).astype(np.uint8)


def visitation_image(records: list[dict], scale: int | None = None) -> tuple[np.ndarray, int]:
    """(uint8 RGB heat map of where the rover went over ``records``' episodes, the number of episodes used): the
    plan of the first record, every floor side by side, each floor cell coloured by the log of the poses in it
    (white: never visited); records of another plan are left out."""
    if not records:
        raise ValueError("visitation_image needs at least one episode record")
    base = CoverageMap.from_record(records[0], steps=0)
    plan_dict = records[0]["plan"]
    f, h, w = base.classes.shape
    counts = np.zeros((f, h, w), np.float64)
    used = 0
    ox, oy = base.origin
    for rec in records:
        if rec.get("plan") != plan_dict:
            continue
        used += 1
        traj = record_trajectory(rec)
        ii = np.floor((traj[:, 1] - oy) / base.cell_size).astype(np.int64)
        jj = np.floor((traj[:, 0] - ox) / base.cell_size).astype(np.int64)
        ff = traj[:, 3].astype(np.int64)
        ok = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w) & (ff >= 0) & (ff < f)
        np.add.at(counts, (ff[ok], ii[ok], jj[ok]), 1.0)
    # pooled over HEAT_POOL x HEAT_POOL cells (0.2 m at 0.05 m cells): a path is a line of single cells otherwise
    k = HEAT_POOL
    ph, pw = -(-h // k) * k, -(-w // k) * k
    pooled = np.zeros((f, ph, pw))
    pooled[:, :h, :w] = counts
    pooled = pooled.reshape(f, ph // k, k, pw // k, k).sum(axis=(2, 4))
    counts = np.repeat(np.repeat(pooled, k, axis=1), k, axis=2)[:, :h, :w]
    counts = np.where(np.isin(base.classes, (CellClass.FLOOR, CellClass.RAMP)), counts, 0.0)
    disp = render.display_classes(base.classes, np.zeros_like(base.revealed))
    img = render.compose(disp, 1).astype(np.uint8)  # one pixel per cell: the heat goes on top
    heat = np.log1p(counts)
    heat = heat / heat.max() if heat.max() > 0 else heat
    visited = render.compose_values(counts) > 0  # per pixel of img (the same layout)
    layout = render.compose_values(heat)
    img[visited] = _heat_colors(layout[visited])
    if scale is None:
        scale = max(1, int(np.ceil(320 / max(h, f * w))))
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    return np.ascontiguousarray(img), used
