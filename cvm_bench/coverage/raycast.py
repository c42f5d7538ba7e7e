"""Batched raycasting against N floor plans with open3d's ``RaycastingScene`` (Embree, CPU).

All N plans live in one scene, env ``i`` shifted up by ``i * ENV_Z_SPACING``
metres, so one ``cast_rays`` call serves every env. Two scenes are kept:

- walls only (for coverage and the depth scan): rays are horizontal at
  ``sensor_height`` above the floor the robot is on, so they only meet that
  floor's walls (walls end below the next floor). The ramp surface is not an
  occluder here: coverage is a 2-D, per-floor notion.
- the full plan mesh (walls, floor slabs, ramps) for egocentric depth images,
  built on first use.

Inputs may be numpy arrays or torch tensors (any device); torch inputs give
torch outputs on the same device. open3d works on host memory, so GPU tensors
are copied to the host once per call (all envs together).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from cvm_bench.coverage.arrays import like_input, to_numpy
from cvm_bench.coverage.floorplan import FloorPlan

__all__ = ["ENV_Z_SPACING", "PlanRaycaster", "box_triangles", "plan_triangles", "scan_offsets"]

ENV_Z_SPACING = 100.0  # metres between the copies of env i and i + 1 in the shared scene


def box_triangles(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of axis-aligned boxes. boxes: (M, 6) [x0, y0, z0, x1, y1, z1] ->
    (vertices (8M, 3) float32, triangles (12M, 3) uint32)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    corner = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)
    lo, hi = boxes[:, None, :3], boxes[:, None, 3:]
    verts = lo + corner[None] * (hi - lo)  # (M, 8, 3)
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]], dtype=np.int64)
    tris = faces[None] + 8 * np.arange(len(boxes))[:, None, None]
    return verts.reshape(-1, 3).astype(np.float32), tris.reshape(-1, 3).astype(np.uint32)


_WEDGE_FACES = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1], [1, 4, 5], [2, 3, 4], [3, 5, 4], [0, 2, 4], [1, 5, 3]],
                        dtype=np.int64)


def plan_triangles(plan: FloorPlan) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the whole plan (walls, floor slabs, ramps), the geometry of ``plan.mesh()``:
    (vertices (V, 3) float32, triangles (T, 3) uint32)."""
    v, t = box_triangles(np.concatenate([plan.wall_boxes(), plan.floor_boxes()]))
    verts, tris = [v], [t.astype(np.int64)]
    base = len(v)
    for i in range(len(plan.ramps)):
        verts.append(plan.ramp_vertices(i).astype(np.float32))
        tris.append(_WEDGE_FACES + base)
        base += 6
    return np.concatenate(verts), np.concatenate(tris).astype(np.uint32)


class PlanRaycaster:
    """Rays against the walls (and, for depth images, the full mesh) of N plans in one scene each.

    plans: sequence of N :class:`FloorPlan`. sensor_height: metres above the floor
    surface at which horizontal rays start; must be below the wall height.
    """

    def __init__(self, plans: Sequence[FloorPlan], sensor_height: float = 0.5):
        self.sensor_height = float(sensor_height)
        self._wall_scene = None
        self._mesh_scene = None
        self.set_plans(plans)

    @property
    def num_envs(self) -> int:
        return len(self.plans)

    @staticmethod
    def check_plans(plans: list, sensor_height: float) -> None:
        """ValueError unless ``plans`` is a non-empty list of FloorPlans whose walls are taller than sensor_height."""
        if not plans:
            raise ValueError("need at least one plan")
        for i, p in enumerate(plans):
            if not isinstance(p, FloorPlan):
                raise ValueError(f"plans[{i}] is a {type(p).__name__}, not a FloorPlan")
            if not 0.0 < sensor_height < p.wall_height:
                raise ValueError(f"sensor_height {sensor_height} m must lie in (0, wall height "
                                 f"{p.wall_height} m) of plans[{i}]")

    def set_plans(self, plans: Sequence[FloorPlan]) -> None:
        """Replace all plans (the scenes are rebuilt on the next cast)."""
        plans = list(plans)
        self.check_plans(plans, self.sensor_height)
        self.plans = plans
        self.num_floors = np.asarray([p.num_floors for p in plans], dtype=np.int64)  # (N,)
        fmax = int(self.num_floors.max())
        # (N, F_max) floor-surface heights, padded with NaN past each plan's floors
        self._floor_z = np.full((len(plans), fmax), np.nan)
        for i, p in enumerate(plans):  # once per plan change, not per step
            self._floor_z[i, : p.num_floors] = p.floor_height * np.arange(p.num_floors)
        # (N, F_max) scene z of the horizontal rays of env i on floor f (NaN past a plan's floors)
        self._ray_z = self._floor_z + self.sensor_height + ENV_Z_SPACING * np.arange(len(plans))[:, None]
        self._env_arange = np.arange(len(plans))
        self._wall_scene = None
        self._mesh_scene = None

    def set_plan(self, env: int, plan: FloorPlan) -> None:
        """Replace the plan of one env (scenes rebuilt lazily)."""
        plans = list(self.plans)
        plans[env] = plan
        self.set_plans(plans)

    # ------------------------------------------------------------------ scenes
    def _build(self, full: bool):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        verts, tris, base = [], [], 0
        for i, p in enumerate(self.plans):
            if full:
                v, t = plan_triangles(p)
            else:
                v, t = box_triangles(p.wall_boxes())
            v = v.copy()
            v[:, 2] += i * ENV_Z_SPACING
            verts.append(v)
            tris.append(t + base)
            base += len(v)
        v = np.concatenate(verts).astype(np.float32)
        t = np.concatenate(tris).astype(np.uint32)
        if len(t):
            scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))
        return scene

    def _scene(self, full: bool):
        if full:
            if self._mesh_scene is None:
                self._mesh_scene = self._build(True)
            return self._mesh_scene
        if self._wall_scene is None:
            self._wall_scene = self._build(False)
        return self._wall_scene

    def cast(self, rays: np.ndarray, full: bool = False) -> np.ndarray:
        """Distances along unit-direction rays. rays: (..., 6) float32 [origin, direction] in
        scene coordinates (env i shifted by i * ENV_Z_SPACING in z) -> (...) float32, inf on a miss."""
        import open3d as o3d

        rays = np.ascontiguousarray(rays, dtype=np.float32)
        ans = self._scene(full).cast_rays(o3d.core.Tensor(rays))
        return ans["t_hit"].numpy()

    # ------------------------------------------------------------------ horizontal rays
    @property
    def ray_z_table(self) -> np.ndarray:
        """(N, F_max) float64 scene z of the horizontal rays of env i on floor f (NaN past a plan's floors)."""
        return self._ray_z

    def ray_z(self, floor: np.ndarray) -> np.ndarray:
        """(N,) scene z of the horizontal rays of env i on floor[i] ((N,) int64), checked."""
        try:
            z = self._ray_z[self._env_arange, floor]
        except IndexError:
            z = None
        if z is None or floor.min() < 0 or np.isnan(z).any():
            return self.sensor_z(floor)  # raises the error naming the env and its floors
        return z

    def sensor_z(self, floor, envs=None) -> np.ndarray:
        """(P,) scene z of horizontal rays from poses of env ``envs`` (P,) int (default: arange(N))
        on ``floor`` (P,) int."""
        floor = np.asarray(floor, dtype=np.int64).reshape(-1)
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, dtype=np.int64).reshape(-1)
        if floor.shape != envs.shape:
            raise ValueError(f"floor must have shape {envs.shape}, got {floor.shape}")
        if ((envs < 0) | (envs >= self.num_envs)).any():
            raise ValueError(f"env indices must be in 0..{self.num_envs - 1}")
        bad = (floor < 0) | (floor >= self.num_floors[envs])
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"env {int(envs[k])}: floor {int(floor[k])} is not in "
                             f"0..{int(self.num_floors[envs[k]]) - 1}")
        z = self._floor_z[envs, floor]
        return z + self.sensor_height + ENV_Z_SPACING * envs

    def horizontal(self, x, y, floor, angles, envs=None) -> np.ndarray:
        """Wall distances of horizontal rays.

        x, y: (P,) metres; floor: (P,) int; angles: (P, K) world yaw of each ray in radians
        (0 = +x, counter-clockwise); envs: (P,) int env of each pose (default: P = N, pose i in
        env i) -> (P, K) float32 distances, inf where no wall.
        """
        x = to_numpy(x, np.float64).reshape(-1)
        y = to_numpy(y, np.float64).reshape(-1)
        angles = to_numpy(angles, np.float64)
        p = self.num_envs if envs is None else len(envs)
        if x.shape != (p,) or y.shape != (p,) or angles.ndim != 2 or angles.shape[0] != p:
            raise ValueError(f"expected x, y of shape ({p},) and angles ({p}, K); got {x.shape}, {y.shape}, "
                             f"{angles.shape}")
        z = self.sensor_z(to_numpy(floor), envs)
        return self.cast_horizontal(x, y, z, np.cos(angles), np.sin(angles))

    def cast_horizontal(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, cos: np.ndarray,
                        sin: np.ndarray) -> np.ndarray:
        """Unchecked core of :meth:`horizontal`: x, y, z (P,) scene coordinates (z from
        :meth:`sensor_z`), cos, sin (P, K) ray directions -> (P, K) float32 distances (inf: no wall)."""
        p, k = cos.shape
        rays = np.empty((p, k, 6), dtype=np.float32)
        rays[..., 0] = x[:, None]
        rays[..., 1] = y[:, None]
        rays[..., 2] = z[:, None]
        rays[..., 3] = cos
        rays[..., 4] = sin
        rays[..., 5] = 0.0
        return self.cast(rays)

    def scan(self, x, y, yaw, floor, num_rays: int = 32, fov_deg: float = 360.0, max_range: float = 5.0):
        """Depth scan of ``num_rays`` horizontal rays spread over ``fov_deg`` around yaw.

        x, y, yaw: (N,) metres / radians; floor: (N,) int -> (N, num_rays) float32 ranges in
        metres, clipped to max_range (numpy, or torch on the input's device if x is a tensor).
        Ray k points at yaw + offsets[k] with offsets evenly spaced, counter-clockwise, from -fov/2
        (360 deg: from -180 deg, excluding +180).
        """
        if num_rays < 1 or not 0 < fov_deg <= 360 or max_range <= 0:
            raise ValueError(f"scan needs num_rays >= 1, 0 < fov_deg <= 360, max_range > 0; got "
                             f"{num_rays}, {fov_deg}, {max_range}")
        offsets = scan_offsets(num_rays, fov_deg)
        ang = to_numpy(yaw, np.float64).reshape(-1, 1) + offsets[None]
        d = self.horizontal(x, y, floor, ang)
        return like_input(np.minimum(d, max_range).astype(np.float32), x)

    # ------------------------------------------------------------------ depth images
    def depth_image(self, x, y, z, yaw, width: int = 64, height: int = 64, hfov_deg: float = 90.0,
                    pitch: float = 0.0, max_range: float = 10.0):
        """Egocentric pinhole depth images against the full plan meshes.

        x, y, z: (N,) camera position in metres (world frame of each env's plan); yaw: (N,)
        radians; pitch: radians, positive looks down -> (N, height, width) float32 z-depth
        along the optical axis in metres, clipped to max_range (0 where nothing within range,
        as ManiSkill's depth cameras report). Row 0 is the top of the image.
        """
        x = to_numpy(x, np.float64).reshape(-1)
        y = to_numpy(y, np.float64).reshape(-1)
        zz = to_numpy(z, np.float64).reshape(-1) + ENV_Z_SPACING * np.arange(self.num_envs)
        yaw_np = to_numpy(yaw, np.float64).reshape(-1)
        n = self.num_envs
        if not (x.shape == y.shape == zz.shape == yaw_np.shape == (n,)):
            raise ValueError(f"x, y, z, yaw must all have shape ({n},)")
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        u = (np.arange(width) + 0.5 - width / 2) / f  # right
        v = (np.arange(height) + 0.5 - height / 2) / f  # down
        uu, vv = np.meshgrid(u, v)  # (H, W)
        # camera frame: forward = +x, left = +y, up = +z, then pitch about y, then yaw about z
        cam = np.stack([np.ones_like(uu), -uu, -vv], -1)  # (H, W, 3), forward component 1 -> z-depth = t
        cp, sp = math.cos(pitch), math.sin(pitch)
        cam = np.stack([cam[..., 0] * cp + cam[..., 2] * sp, cam[..., 1], -cam[..., 0] * sp + cam[..., 2] * cp], -1)
        cy, sy = np.cos(yaw_np)[:, None, None], np.sin(yaw_np)[:, None, None]
        dx = cy * cam[None, ..., 0] - sy * cam[None, ..., 1]
        dy = sy * cam[None, ..., 0] + cy * cam[None, ..., 1]
        dz = np.broadcast_to(cam[None, ..., 2], dx.shape)
        rays = np.empty((n, height, width, 6), dtype=np.float32)
        rays[..., 0] = x[:, None, None]
        rays[..., 1] = y[:, None, None]
        rays[..., 2] = zz[:, None, None]
        rays[..., 3], rays[..., 4], rays[..., 5] = dx, dy, dz
        t = self.cast(rays, full=True)  # t in units of the unnormalised direction = z-depth
        depth = np.where(t <= max_range, t, 0.0).astype(np.float32)
        return like_input(depth, x)


@lru_cache(maxsize=32)
def scan_offsets(num_rays: int, fov_deg: float) -> np.ndarray:
    """(num_rays,) float64 ray offsets from the heading in radians (see PlanRaycaster.scan); cached,
    read-only."""
    out = _scan_offsets(num_rays, fov_deg)
    out.flags.writeable = False
    return out


def _scan_offsets(num_rays: int, fov_deg: float) -> np.ndarray:
    fov = math.radians(fov_deg)
    if fov_deg >= 360.0:
        return -math.pi + np.arange(num_rays) * (2 * math.pi / num_rays)
    if num_rays == 1:
        return np.zeros(1)
    return np.linspace(-fov / 2, fov / 2, num_rays)
