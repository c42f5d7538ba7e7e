"""Depth images of the rover's forward camera by columns (the egocentric depth obs modes).

Works on host numpy arrays next to the plan raycaster (:class:`cvm_bench.coverage.PlanRaycaster`,
open3d); :class:`cvm_bench.tasks.room_coverage.RoomCoverageEnv` calls it once per control step.
"""

from __future__ import annotations

import math

import numpy as np

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.tasks.rover_spec import CAMERA_FORWARD

__all__ = ["CAMERA_FORWARD", "ColumnDepth", "full_height_walls", "probe_poses"]



def full_height_walls(plan: FloorPlan) -> bool:
    """Every wall box stands on floor 0 (z = 0) and reaches the plan's wall height."""
    boxes = np.asarray(plan.wall_boxes(), dtype=np.float64).reshape(-1, 6)
    return bool(np.allclose(boxes[:, 2], 0.0) and np.allclose(boxes[:, 5], plan.wall_height))


class ColumnDepth:
    """The level forward camera's depth image from one horizontal ray per image column.

    Exact (``exact``) when every plan has one floor, no ramps and full-height walls: every wall is
    then a vertical box from the floor (z = 0) to ``wall_height`` and the floor is flat, so a column's
    pixels share the wall's horizontal distance d, and a pixel of image-plane offsets (u right,
    v down) sees the wall at z-depth d / sqrt(1 + u^2) if it hits between floor and wall top, the
    floor at z-depth h / v (camera height h) if that comes first, else nothing (0). S rays per env
    instead of S^2; tests hold it against the per-pixel mesh raycast.
    """

    def __init__(self, plans: list[FloorPlan], image_size: int, hfov_deg: float, depth_far: float):
        self.exact = all(p.num_floors == 1 and not p.ramps and full_height_walls(p) for p in plans)
        self.size, self.depth_far = int(image_size), float(depth_far)
        f = (self.size / 2) / math.tan(math.radians(hfov_deg) / 2)
        self._u = (np.arange(self.size) + 0.5 - self.size / 2) / f  # offsets: right (columns), down (rows)
        self._angle = -np.arctan(self._u)  # each column's ray relative to the heading (left positive)
        self._norm = np.sqrt(1.0 + self._u * self._u)
        self._wall_top = np.array([p.wall_height for p in plans], dtype=np.float64)

    def __call__(self, raycaster, x, y, z, yaw) -> np.ndarray:
        """x, y, z, yaw: (N,) camera positions (m, z above floor 0) and headings (rad), host arrays or
        CPU tensors -> (N, S, S) float32 z-depth in m, 0 beyond ``depth_far`` or where nothing is hit."""
        xs, ys = np.asarray(x, np.float64).reshape(-1), np.asarray(y, np.float64).reshape(-1)
        h = np.asarray(z, np.float64).reshape(-1)[:, None, None]
        v = self._u[None, :, None]  # (1, S, 1) rows
        angles = np.asarray(yaw, np.float64).reshape(-1, 1) + self._angle[None]
        d = raycaster.horizontal(xs, ys, np.zeros(len(xs), np.int64), angles)  # (N, S) m, inf: no wall
        t_wall = (d / self._norm[None])[:, None, :]  # (N, 1, S) the wall's z-depth per column
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(v > 0, h / v, np.inf)  # (N, S, 1)
            wall_z = h - v * t_wall  # (N, S, S) height of the hit on the wall
        wall = np.where(wall_z <= self._wall_top[:, None, None], t_wall, 0.0)
        depth = np.where(t_floor < t_wall, t_floor, wall)
        depth = np.where(np.isfinite(depth) & (depth <= self.depth_far), depth, 0.0)
        return depth.astype(np.float32).reshape(-1, self.size, self.size)


def probe_poses(plan: FloorPlan, rng: np.random.Generator, count: int,
                margin: float = 0.25) -> list[tuple[float, float, float, float]]:
    """``count`` rover body poses (x, y, z, yaw) to hold two depth casts together on: random rooms of every floor
    (``margin`` m from the walls) and, every third where the plan has ramps, a ramp; z as the env puts the body
    (the floor's surface; an upper floor's slab 5 mm lower, as the env's episode start)."""
    out = []
    for k in range(count):
        if plan.ramps and k % 3 == 0:
            x0, y0, x1, y1 = plan.ramps[k % len(plan.ramps)].rect
            (x, y), f = (rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(y0 + 0.3, y1 - 0.3)), 0
        else:
            room = int(rng.choice(plan.room_indices(kind=None)))
            (x, y), f = plan.sample_point(room, rng, margin=margin), plan.rooms[room].floor
        z = float(plan.surface_z(x, y, f)) - (0.005 if f > 0 else 0.0)
        out.append((float(x), float(y), z, float(rng.uniform(-math.pi, math.pi))))
    return out
