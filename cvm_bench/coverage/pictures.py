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
from cvm_bench.io import atomic_write_bytes

__all__ = ["coverage_image", "episode_frames", "episode_gif", "episode_image", "episode_picture", "episode_title"]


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
