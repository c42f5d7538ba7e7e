"""Fog of war: which floor cells a robot's sensor has revealed, and the coverage of paper eq. 28.

A floor cell (:class:`CellClass.FLOOR`, walls and stairwells excluded) is
revealed when its centre lies within the sensor's horizontal field of view and
range and no wall stands between it and the sensor. Walls are found by
raycasting (open3d, one ``cast_rays`` call for all envs) with rays spaced so
that adjacent rays are at most one cell apart at max range; a cell is visible
when its distance is below the wall distance of the ray nearest its bearing.
Bearings are binned at that ray spacing (the heading is rounded to a bin, an
error of at most a third of a degree at 5 m range) and the sensor's position is
rounded to a quarter cell, which lets every cell lookup be precomputed.

    coverage = revealed floor area / total floor area          (eq. 28)

Both areas count the same cells (class FLOOR of the plan, rasterised at
``cell_size``), so a fully seen plan has coverage exactly 1. Coverage never
decreases: revealing only sets cells.

:class:`ReferenceCoverage` keeps N maps (one plan per env) as padded numpy arrays
and updates all of them per call with vectorised numpy (no loop over envs): the
reference, the oracle the other paths are tested against. :class:`NativeCoverage` is
the same class with its per-cell loops in the C kernels of
:mod:`~cvm_bench.coverage.native` (the same results, bit for bit; several times
faster). Which one, or the torch path (:mod:`fog_torch`), a caller gets is
:func:`cvm_bench.coverage.backend.make_coverage`'s choice;
:class:`~cvm_bench.coverage.coverage_map.CoverageMap` is the single-plan form.
``BatchedCoverage`` is the old name (deprecated; see its docstring).

NativeCoverage lives here rather than in a module of its own because the old name must stay
importable from this module and build it: a module subclassing ReferenceCoverage would make an
import cycle with this one.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cvm_bench.coverage.arrays import like_input, to_numpy
from cvm_bench.coverage.floorplan import CellClass, FloorPlan
from cvm_bench.coverage.geometry import check_size
from cvm_bench.coverage.grid import PolarTable, grid_frame, polar_table, rasterise
from cvm_bench.coverage.native import load as load_native
from cvm_bench.coverage.raycast import PlanRaycaster, scan_offsets

if TYPE_CHECKING:
    from cvm_bench.coverage.native import Bound, Kernels

__all__ = ["BatchedCoverage", "NativeCoverage", "ReferenceCoverage", "check_sensor", "grid_frame"]


@dataclass
class _Rays:
    """One wall cast of P poses: what locates their visible cells in a :class:`PolarTable`.

    group, hit: (P, B) table group (sub-position, bin) and float32 wall distance of every bearing bin;
    hit is the first B columns of hit_rows, the whole (P, B [+ K]) C-contiguous float32 cast; scan_hit:
    (P, K) float32 wall distances of the scan rays, or None; base: (P,) flat index of each sensor's
    cell; ci, cj, h, w: (P,) that cell and the grid size."""

    tab: PolarTable
    rng: float
    group: np.ndarray
    hit: np.ndarray
    hit_rows: np.ndarray
    scan_hit: np.ndarray | None
    base: np.ndarray
    ci: np.ndarray
    cj: np.ndarray
    h: np.ndarray
    w: np.ndarray


class ReferenceCoverage:
    """N coverage maps, one per env, each on its own plan; all updated by one vectorised numpy call.

    plans: N :class:`FloorPlan` (any mix of sizes and floor counts; grids are padded).
    cell_size: metres per map cell. fov_deg, max_range: sensor defaults (Habitat's fog of
    war: 90 deg, 5 m). sensor_height: metres above the floor of the horizontal rays.

    State (numpy, host memory): ``classes`` and ``floor_mask`` (N, F, H, W) (uint8
    :class:`CellClass` / bool) and ``fog`` (N, F, H, W) uint8 (read-only view: 2 unseen floor,
    1 unseen stairwell, 0 seen or nothing to see); ``revealed`` / ``unseen`` give it as
    (N, F, H, W) bool (new arrays; :meth:`revealed_env` / :meth:`unseen_floor_env` for one env).
    Env i uses rows/cols below ``shapes[i]`` and floors below ``num_floors[i]``; its grid origin
    is ``origins[i]`` (see :func:`grid_frame`). Metrics (``fraction``, ``revealed_area_m2``, ...)
    are (N,) / (N, F) float64 numpy arrays. Inputs may be numpy or torch (any device); outputs
    follow x: numpy, or torch on x's device. ``device`` is None: the state is on the host.

    This is the reference: plain numpy (and open3d's raycast), the oracle of the tests.
    :class:`NativeCoverage` is it with C loops; :func:`~cvm_bench.coverage.backend.make_coverage`
    picks.
    """

    device = None  # the Coverage protocol's marker of host (numpy) state

    def __init__(self, plans: Sequence[FloorPlan], cell_size: float = 0.05, fov_deg: float = 90.0,
                 max_range: float = 5.0, sensor_height: float = 0.5):
        cell_size = check_size("cell_size", cell_size)
        check_sensor(fov_deg, max_range)
        self.cell_size = float(cell_size)
        self.fov_deg, self.max_range = float(fov_deg), float(max_range)
        self.raycaster = PlanRaycaster(plans, sensor_height=sensor_height)
        self._set_all(list(plans))

    # ------------------------------------------------------------------ plans
    def _set_all(self, plans: list[FloorPlan]) -> None:
        self.plans = plans
        n = len(plans)
        self.origins, self.shapes, self.num_floors, self.classes = rasterise(plans, self.cell_size)
        self.floor_mask = self.classes == CellClass.FLOOR
        # (N, F, H, W) bool cells a sensor can reveal: floor (counted by coverage) and stairwells (drawn only)
        self.seeable = self.floor_mask | (self.classes == CellClass.RAMP)
        # (N, F, H, W) uint8 what revealing a cell would add: 2 unseen floor, 1 unseen stairwell, 0 nothing
        self._fresh = self._fresh_state()
        self._fresh_flat = self._fresh.reshape(-1)
        self.total_cells = self.floor_mask.sum(axis=(2, 3)).astype(np.int64)  # (N, F)
        self.revealed_cells = np.zeros_like(self.total_cells)
        _, fmax, hmax, wmax = self._fresh.shape
        self._strides = (fmax * hmax * wmax, hmax * wmax, wmax)
        self._cache: dict = {}  # what _cached builds: table offsets (and NativeCoverage's bound calls)
        self._ox, self._oy = self.origins[:, 0].copy(), self.origins[:, 1].copy()  # (N,) grid origins
        self._h, self._w = self.shapes[:, 0].copy(), self.shapes[:, 1].copy()  # (N,) grid sizes
        self._env_base = np.arange(n, dtype=np.int64) * self._strides[0]  # (N,) flat index of each env's map

    def _fresh_state(self, env_idx=slice(None)) -> np.ndarray:
        return np.where(self.floor_mask[env_idx], np.uint8(2), self.seeable[env_idx].astype(np.uint8))

    @property
    def fog(self) -> np.ndarray:
        """(N, F, H, W) uint8 the fog itself, a read-only view (live: later reveals show in it): 2 unseen
        floor, 1 unseen stairwell, 0 seen or nothing to see (the torch path's ``fog``, on the host)."""
        view = self._fresh.view()
        view.flags.writeable = False
        return view

    @property
    def unseen(self) -> np.ndarray:
        """(N, F, H, W) bool, True where a floor or stairwell cell has not been seen yet (a new array)."""
        return self._fresh > 0

    @property
    def revealed(self) -> np.ndarray:
        """(N, F, H, W) bool, True where a floor or stairwell cell has been seen (a new array)."""
        return self.seeable & (self._fresh == 0)

    def revealed_env(self, i: int) -> np.ndarray:
        """(F_i, H_i, W_i) bool revealed floor/stairwell cells of env i (cheaper than ``revealed[i]``)."""
        f, (h, w) = int(self.num_floors[i]), self.shapes[i]
        return self.seeable[i, :f, :h, :w] & (self._fresh[i, :f, :h, :w] == 0)

    def unseen_floor_env(self, i: int) -> np.ndarray:
        """(F_i, H_i, W_i) bool floor cells of env i not revealed yet (the frontier targets of an explorer)."""
        f, (h, w) = int(self.num_floors[i]), self.shapes[i]
        return self._fresh[i, :f, :h, :w] == 2

    def fog_state(self, i: int) -> np.ndarray:
        """(F_i, H_i, W_i) uint8 copy of env i's fog: 2 unseen floor, 1 unseen stairwell, 0 seen or
        not seeable (walls, outside)."""
        f, (h, w) = int(self.num_floors[i]), self.shapes[i]
        return self._fresh[i, :f, :h, :w].copy()

    def load_fog_state(self, i: int, state: np.ndarray) -> None:
        """Set env i's fog to ``state`` (from :meth:`fog_state` of a map on the same plan and cell size)."""
        f, (h, w) = int(self.num_floors[i]), self.shapes[i]
        state = np.asarray(state, dtype=np.uint8)
        if state.shape != (f, h, w):
            raise ValueError(f"fog state of env {i} must have shape {(f, h, w)}, got {state.shape}")
        if np.any(state > self._fresh_state(i)[:f, :h, :w]):
            raise ValueError(f"fog state of env {i} marks cells unseen that its plan cannot show")
        self._fresh[i, :f, :h, :w] = state
        self.revealed_cells[i] = (self.floor_mask[i] & (self._fresh[i] == 0)).sum(axis=(1, 2))

    def set_plans(self, plans: Sequence[FloorPlan], env_idx=None) -> None:
        """Give envs ``env_idx`` (default: all; then len(plans) == N) new plans; their maps are cleared,
        the others keep theirs."""
        n = self.num_envs
        idx = np.arange(n) if env_idx is None else to_numpy(env_idx, np.int64).reshape(-1)
        plans = list(plans)
        if len(plans) != len(idx):
            raise ValueError(f"got {len(plans)} plans for {len(idx)} envs")
        old_plans, old_fresh = list(self.plans), self._fresh
        old_shapes, old_nf = self.shapes.copy(), self.num_floors.copy()
        new_plans = list(old_plans)
        for k, i in enumerate(idx):
            new_plans[int(i)] = plans[k]
        self.raycaster.set_plans(new_plans)
        self._set_all(new_plans)
        keep = np.ones(n, dtype=bool)
        keep[idx] = False
        for i in np.flatnonzero(keep):  # copy the maps of the untouched envs (plan change only)
            h, w = old_shapes[i]
            self._fresh[i, : old_nf[i], :h, :w] = old_fresh[i, : old_nf[i], :h, :w]
        # in place: the array _set_all made (C-contiguous int64) is the one NativeCoverage's calls write
        self.revealed_cells[:] = (self.floor_mask & (self._fresh == 0)).sum(axis=(2, 3))

    @property
    def num_envs(self) -> int:
        return len(self.plans)

    def reset(self, env_idx=None) -> None:
        """Clear the maps of envs ``env_idx`` ((k,) ints, bool mask (N,), or None for all)."""
        if env_idx is None:
            self._fresh[:] = self._fresh_state()
            self.revealed_cells[:] = 0
            return
        idx = to_numpy(env_idx)
        self._fresh[idx] = self._fresh_state(idx)
        self.revealed_cells[idx] = 0

    # ------------------------------------------------------------------ reveal
    def _floors(self, floor, p: int | None = None) -> np.ndarray:
        """floor as (P,) int64 (None: all 0; P defaults to N)."""
        if floor is None:
            return np.zeros(self.num_envs if p is None else p, dtype=np.int64)
        return to_numpy(floor, np.int64).reshape(-1)

    def _scan_setup(self, num_rays: int, scan_fov_deg: float, scan_max_range: float | None):
        """(offsets (K,) float64 radians from the heading, clip range) of a scan; ValueError if bad."""
        rng = self.max_range if scan_max_range is None else float(scan_max_range)
        if num_rays < 1 or not 0 < scan_fov_deg <= 360 or rng <= 0:
            raise ValueError(f"scan needs num_rays >= 1, 0 < scan_fov_deg <= 360, scan_max_range > 0; got "
                             f"{num_rays}, {scan_fov_deg}, {rng}")
        return scan_offsets(num_rays, scan_fov_deg), rng

    def reveal(self, x, y, yaw, floor=None, fov_deg: float | None = None, max_range: float | None = None):
        """Reveal what each env's sensor sees now.

        x, y: (N,) metres; yaw: (N,) radians (0 = +x, counter-clockwise); floor: (N,) int
        (None: all 0); fov_deg / max_range: None -> the defaults given at construction.
        Returns (N,) float32 newly revealed floor area in m^2 (numpy, or a torch tensor on x's
        device when x is a tensor; torch inputs are copied to the host once per call).
        """
        fl = self._floors(floor)
        r = self._rays(None, x, y, yaw, fl, fov_deg, max_range)
        return like_input(self._mark(r, fl), x)

    def reveal_and_scan(self, x, y, yaw, floor=None, num_rays: int = 32, scan_fov_deg: float = 360.0,
                        scan_max_range: float | None = None):
        """:meth:`reveal` and :meth:`scan` with their rays in one ``cast_rays`` call.

        Returns (new_area (N,) float32 m^2, scan (N, num_rays) float32 metres clipped to
        scan_max_range, default the coverage max_range); torch tensors on x's device if x is one.
        """
        offsets, rng = self._scan_setup(num_rays, scan_fov_deg, scan_max_range)
        fl = self._floors(floor)
        r = self._rays(None, x, y, yaw, fl, None, None, scan_offsets=offsets)
        new_area = self._mark(r, fl)
        return like_input(new_area, x), like_input(np.minimum(r.scan_hit, rng).astype(np.float32), x)

    def _mark(self, r: _Rays, fl: np.ndarray) -> np.ndarray:
        """Reveal the cells seen from the poses of :meth:`_rays` (pose i in env i) -> (N,) float32 new floor m^2."""
        n = self.num_envs
        new_cells = self._clear_cells(r, distinct=True)
        self.revealed_cells[np.arange(n), fl] += new_cells
        return (new_cells * self.cell_area_m2).astype(np.float32)

    def _clear_cells(self, r: _Rays, distinct: bool) -> np.ndarray:
        """Mark the cells :meth:`_rays`' poses see as seen -> (P,) int64 newly seen floor cells of each pose
        (poses in order: a cell two poses see counts for the first). distinct: no two poses share a cell
        (one pose per env; a pose sees each cell at most once), which saves a sort."""
        pose, flat = self._enumerate(r)
        state = self._fresh_flat[flat]
        fresh = np.flatnonzero(state)  # most visible cells were seen before: work on the few new ones
        if not distinct:  # the first sight of each cell (np.unique's first index; flat is in pose order)
            fresh = fresh[np.unique(flat[fresh], return_index=True)[1]]
        self._fresh_flat[flat[fresh]] = 0
        gain = fresh[state[fresh] == 2]  # newly seen floor cells
        return np.bincount(pose[gain], minlength=len(r.base))

    def reveal_poses(self, envs, x, y, yaw, floor=None, fov_deg: float | None = None,
                     max_range: float | None = None, chunk: int = 256) -> np.ndarray:
        """Reveal from P poses at once (several may belong to one env, e.g. a replayed trajectory).

        envs: (P,) int env of each pose; x, y, yaw: (P,); floor: (P,) int or None (0).
        Returns (N,) float64 newly revealed floor area per env in m^2. Poses are processed
        ``chunk`` at a time to bound memory.
        """
        envs = to_numpy(envs, np.int64).reshape(-1)
        xs, ys, yaws = (to_numpy(v, np.float64).reshape(-1) for v in (x, y, yaw))
        fl = self._floors(floor, len(envs))
        before = self.revealed_cells.sum(1)
        for s in range(0, len(envs), chunk):
            sl = slice(s, s + chunk)
            r = self._rays(envs[sl], xs[sl], ys[sl], yaws[sl], fl[sl], fov_deg, max_range)
            # a visible cell lies on its pose's floor (every cell of the polar table is on the sensor's plane)
            np.add.at(self.revealed_cells, (envs[sl], fl[sl]), self._clear_cells(r, distinct=False))
        return (self.revealed_cells.sum(1) - before) * self.cell_area_m2

    def visible_cells(self, x, y, yaw, floor=None, fov_deg: float | None = None,
                      max_range: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cells each env's sensor sees now, without revealing them.

        Returns (env (V,) int64, flat (V,) int64 index into ``revealed.reshape(-1)``, i.e. into
        (N, F, H, W) arrays)."""
        fl = self._floors(floor)
        return self._enumerate(self._rays(None, x, y, yaw, fl, fov_deg, max_range))

    def _rays(self, envs, x, y, yaw, fl, fov_deg, max_range, scan_offsets=None) -> _Rays:
        """The wall cast of P poses and what locates their visible cells in the polar table (see _Rays).

        envs: (P,) int64 env of each pose, or None for pose i in env i (P = N, the per-step path).
        scan_offsets: optional (K,) ray offsets from the heading (radians) cast in the same call."""
        fov = math.radians(self.fov_deg if fov_deg is None else fov_deg)
        rng = self.max_range if max_range is None else float(max_range)
        if fov_deg is not None or max_range is not None:
            check_sensor(math.degrees(fov), rng)
        p = self.num_envs if envs is None else len(envs)
        xs = to_numpy(x, np.float64).reshape(-1)
        ys = to_numpy(y, np.float64).reshape(-1)
        yaws = to_numpy(yaw, np.float64).reshape(-1)
        if not (xs.shape == ys.shape == yaws.shape == fl.shape == (p,)):
            raise ValueError(f"x, y, yaw, floor must have shape ({p},); got {xs.shape}, {ys.shape}, "
                             f"{yaws.shape}, {fl.shape}")
        if not np.isfinite(xs + ys + yaws).all():
            raise ValueError("reveal got a non-finite x, y or yaw")
        tab = polar_table(rng, self.cell_size)
        if envs is None:
            z = self.raycaster.ray_z(fl)
            ox, oy, h, w = self._ox, self._oy, self._h, self._w
            env_base = self._env_base
        else:
            z = self.raycaster.sensor_z(fl, envs)
            ox, oy, h, w = self._ox[envs], self._oy[envs], self._h[envs], self._w[envs]
            env_base = self._env_base[envs]
        bins = tab.sector_bins(yaws, fov)  # (P, B) in [0, num_bins)
        nb = bins.shape[1]
        cos, sin = tab.cos[bins], tab.sin[bins]
        if scan_offsets is not None:
            ang = yaws[:, None] + scan_offsets[None]
            cos, sin = np.concatenate([cos, np.cos(ang)], 1), np.concatenate([sin, np.sin(ang)], 1)
        hit_rows = np.ascontiguousarray(self.raycaster.cast_horizontal(xs, ys, z, cos, sin), np.float32)  # one cast
        scan_hit = hit_rows[:, nb:] if scan_offsets is not None else None
        hit = hit_rows[:, :nb]
        u = (xs - ox) * (1.0 / self.cell_size)  # position in cells
        v = (ys - oy) * (1.0 / self.cell_size)
        uf, vf = np.floor(u), np.floor(v)
        q = tab.SUB
        # quarter-cell sub-position of the sensor (u - floor(u) is exact and < 1)
        sub = ((v - vf) * q).astype(np.int64) * (q * tab.num_bins) + ((u - uf) * q).astype(np.int64) * tab.num_bins
        ci, cj = vf.astype(np.int64), uf.astype(np.int64)
        _, hw, wmax = self._strides
        return _Rays(tab=tab, rng=rng, group=sub[:, None] + bins, hit=hit, hit_rows=hit_rows, scan_hit=scan_hit,
                     base=env_base + fl * hw + ci * wmax + cj, ci=ci, cj=cj, h=h, w=w)

    def _enumerate(self, r: _Rays) -> tuple[np.ndarray, np.ndarray]:
        """(pose (V,), flat (V,)) of the visible cells of :meth:`_rays`' poses, by numpy passes."""
        tab, p, nb = r.tab, r.group.shape[0], r.group.shape[1]
        start = tab.group_start[r.group]
        stop = np.searchsorted(tab.keys, r.group * tab.key_stride + np.minimum(r.hit, r.rng), side="right")
        counts = (stop - start).ravel()
        # enumerate the visible prefix (cells start .. stop-1 of the table) of every (pose, bin) with one
        # cumsum: steps of 1 inside a run, a jump to the next run's start at each run boundary
        keep = np.flatnonzero(counts)
        start, counts = start.ravel()[keep], counts[keep]
        ends = np.cumsum(counts)
        total = int(ends[-1]) if len(ends) else 0
        if total == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty
        step = np.ones(total, dtype=np.int64)
        step[0] = start[0]
        step[ends[:-1]] = start[1:] - (start[:-1] + counts[:-1] - 1)
        cell = np.cumsum(step)
        offsets = self._offsets(tab)
        if p == 1:
            pose = np.zeros(total, dtype=np.int64)
            flat = offsets[cell] + r.base[0]
        else:
            pose = np.repeat(np.arange(p), np.bincount(keep // nb, weights=counts, minlength=p).astype(np.int64))
            flat = r.base[pose] + offsets[cell]
        # every visible cell lies between its sensor and a wall of the plan, inside the grid, when the sensor
        # is inside its grid and every ray hit a wall; otherwise check each cell
        if not (np.isfinite(r.hit).all() and (r.ci >= 0).all() and (r.cj >= 0).all() and (r.ci < r.h).all()
                and (r.cj < r.w).all()):
            ii = r.ci[pose] + tab.di[cell]
            jj = r.cj[pose] + tab.dj[cell]
            ok = (ii >= 0) & (ii < r.h[pose]) & (jj >= 0) & (jj < r.w[pose])
            pose, flat = pose[ok], flat[ok]
        return pose, flat

    def _offsets(self, tab) -> np.ndarray:
        """(E,) int32 flat offset of every polar-table entry from its sensor's cell in the padded maps."""
        wmax = self._strides[2]
        return self._cached(("offsets", id(tab)), tab, lambda: (tab.di * wmax + tab.dj).astype(np.int32))  # half the bytes

    def _cached(self, key, tab, build):
        """``build()``, once per ``key`` until :meth:`_set_all` (which replaces the maps these refer to);
        kept with the polar table it was built for, so a key holding a dead table's reused id is rebuilt."""
        got = self._cache.get(key)
        if got is None or got[0] is not tab:
            got = self._cache[key] = (tab, build())
        return got[1]

    def goal_visible(self, gx, gy, gfloor, x, y, yaw, floor=None, fov_deg: float | None = None,
                     max_range: float | None = None):
        """Whether point (gx, gy) on floor gfloor of env i is seen by env i's sensor at (x, y, yaw, floor):
        same floor, within max_range and the field of view, and no wall in between.

        All inputs (N,) -> (visible (N,) bool, bearing (N,) float32 radians in [-pi, pi] of the point from
        the heading (counter-clockwise positive), distance (N,) float32 metres); torch on x's device if x is
        a tensor. The torch path has the same method, computed on the device.
        """
        n = self.num_envs
        fov = math.radians(self.fov_deg if fov_deg is None else fov_deg)
        rng = self.max_range if max_range is None else float(max_range)
        xs, ys, yaws, gxs, gys = (to_numpy(v, np.float64).reshape(-1) for v in (x, y, yaw, gx, gy))
        fl = self._floors(floor)
        gfl = to_numpy(gfloor, np.int64).reshape(-1)
        if not all(v.shape == (n,) for v in (xs, ys, yaws, gxs, gys, fl, gfl)):
            raise ValueError(f"goal_visible needs (N,) = ({n},) inputs")
        dx, dy = gxs - xs, gys - ys
        dist = np.hypot(dx, dy)
        ang = np.arctan2(dy, dx)
        bearing = np.mod(ang - yaws + math.pi, 2 * math.pi) - math.pi
        wall = self.raycaster.horizontal(xs, ys, fl, ang[:, None])[:, 0]
        visible = (gfl == fl) & (dist <= rng) & (np.abs(bearing) <= fov / 2 + 1e-9) & (wall >= dist)
        return (like_input(visible, x), like_input(bearing.astype(np.float32), x),
                like_input(dist.astype(np.float32), x))

    def scan(self, x, y, yaw, floor=None, num_rays: int = 32, fov_deg: float = 360.0, max_range: float | None = None):
        """(N, num_rays) float32 horizontal wall distances (see :meth:`PlanRaycaster.scan`)."""
        fl = self._floors(None) if floor is None else floor  # any array-like: raycaster.scan converts
        return self.raycaster.scan(x, y, yaw, fl, num_rays=num_rays, fov_deg=fov_deg,
                                   max_range=self.max_range if max_range is None else max_range)

    # ------------------------------------------------------------------ metrics (numpy, host)
    @property
    def cell_area_m2(self) -> float:
        return self.cell_size * self.cell_size

    @property
    def fraction(self) -> np.ndarray:
        """(N,) float64 coverage in [0, 1] (eq. 28) over all floors of each plan."""
        return self.revealed_cells.sum(1) / np.maximum(self.total_cells.sum(1), 1)

    @property
    def fraction_per_floor(self) -> np.ndarray:
        """(N, F) float64 coverage of each floor; NaN for floors a plan does not have."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.total_cells > 0, self.revealed_cells / np.maximum(self.total_cells, 1), np.nan)

    @property
    def revealed_area_m2(self) -> np.ndarray:
        """(N,) float64 revealed floor area in m^2."""
        return self.revealed_cells.sum(1) * self.cell_area_m2

    @property
    def total_area_m2(self) -> np.ndarray:
        """(N,) float64 floor area in m^2 (cells of class FLOOR)."""
        return self.total_cells.sum(1) * self.cell_area_m2

    @property
    def revealed_area_per_floor_m2(self) -> np.ndarray:
        """(N, F) float64."""
        return self.revealed_cells * self.cell_area_m2

    @property
    def total_area_per_floor_m2(self) -> np.ndarray:
        """(N, F) float64."""
        return self.total_cells * self.cell_area_m2



class NativeCoverage(ReferenceCoverage):
    """:class:`ReferenceCoverage` with its per-cell loops in the C kernels of :mod:`~cvm_bench.coverage.native`.

    The same arguments, state and results as the reference, bit for bit (tests/coverage/test_native.py
    and test_fog.py hold the two together); only the marking of visible cells and the per-step
    ``reveal_and_scan`` of numpy poses (two C calls around open3d's cast instead of ~60 numpy calls)
    differ. kernels: the loaded library (default :func:`~cvm_bench.coverage.native.load`'s); RuntimeError
    when it cannot be built (:func:`~cvm_bench.coverage.backend.make_coverage` then picks the reference).
    """

    def __init__(self, plans: Sequence[FloorPlan], cell_size: float = 0.05, fov_deg: float = 90.0,
                 max_range: float = 5.0, sensor_height: float = 0.5, kernels: Kernels | None = None):
        self.kernels = load_native() if kernels is None else kernels
        if self.kernels is None:
            raise RuntimeError("NativeCoverage needs the C kernels of cvm_bench.coverage.native, which are not "
                               "available here; make_coverage(...) falls back to ReferenceCoverage")
        super().__init__(plans, cell_size=cell_size, fov_deg=fov_deg, max_range=max_range,
                         sensor_height=sensor_height)

    def reveal_and_scan(self, x, y, yaw, floor=None, num_rays: int = 32, scan_fov_deg: float = 360.0,
                        scan_max_range: float | None = None):
        """As :meth:`ReferenceCoverage.reveal_and_scan`; numpy poses take the per-step path (a few C calls)."""
        if isinstance(x, np.ndarray):
            offsets, rng = self._scan_setup(num_rays, scan_fov_deg, scan_max_range)
            out = self._step(x, y, yaw, floor, offsets, rng)
            if out is not None:
                return out
        return super().reveal_and_scan(x, y, yaw, floor, num_rays=num_rays, scan_fov_deg=scan_fov_deg,
                                       scan_max_range=scan_max_range)

    def _step(self, x, y, yaw, floor, offsets: np.ndarray, rng: float):
        """reveal_and_scan of numpy poses in three C calls and open3d's cast, the same operations as
        :meth:`_rays` + :meth:`_mark` (each numpy call costs more than its work at one env); None when
        a check fails (the general path then raises the error naming the bad value)."""
        n, k = self.num_envs, len(offsets)
        fl = self._floors(floor)
        xs, ys, yaws = (np.ascontiguousarray(v, np.float64).reshape(-1) for v in (x, y, yaw))
        if not (xs.shape == ys.shape == yaws.shape == fl.shape == (n,)):
            return None
        step = self._step_calls(polar_table(self.max_range, self.cell_size), math.radians(self.fov_deg), k)
        pose = step["pose"]  # (4, N) the kernels' inputs, bound once: copy the poses in
        pose[0], pose[1], pose[2] = xs, ys, yaws
        step["fl"][:] = fl
        ang = yaws[:, None] + offsets[None]
        np.cos(ang, out=step["scan_dir"][0])
        np.sin(ang, out=step["scan_dir"][1])
        if step["rays"]():  # a non-finite or huge pose, or a floor its plan lacks
            return None
        hit = np.ascontiguousarray(self.raycaster.cast(step["ray_buf"]), np.float32)  # (N, B + K)
        step["reveal"](hit=hit)
        area, scan = np.empty(n, np.float32), np.empty((n, k), np.float32)  # new: the caller keeps them
        step["finish"](hit=hit, rng=rng, area=area, scan=scan)
        return area, scan

    def _step_calls(self, tab: PolarTable, fov: float, k: int) -> dict:
        """The per-step path's work arrays for K scan rays (reused every call) and its three kernel calls with
        everything but the cast's hits, the outputs and the scan range bound to them, once."""
        def build():
            n, nb = self.num_envs, len(tab.sector(fov))
            _, hw, wmax = self._strides
            a = {"pose": np.empty((3, n)), "fl": np.empty(n, np.int64), "ray_buf": np.empty((n, nb + k, 6), np.float32),
                 "group": np.empty((n, nb), np.int64), "base": np.empty(n, np.int64), "ci": np.empty(n, np.int64),
                 "cj": np.empty(n, np.int64), "z": np.empty(n), "new": np.zeros(n, np.int64),
                 "scan_dir": np.empty((2, n, k)), "ray_z": np.ascontiguousarray(self.raycaster.ray_z_table, np.float64)}
            kern = self.kernels
            rays = kern.step_rays.bind(
                P=n, B=nb, K=k, x=a["pose"][0], y=a["pose"][1], yaw=a["pose"][2], fl=a["fl"], ray_z=a["ray_z"],
                F=a["ray_z"].shape[1], z=a["z"], ox=self._ox, oy=self._oy, env_base=self._env_base, hw=hw, wmax=wmax,
                inv_cell=1.0 / self.cell_size, q=tab.SUB, nb=tab.num_bins, dtheta=tab.dtheta, sector=tab.sector(fov),
                cos_t=tab.cos, sin_t=tab.sin, scan_cos=a["scan_dir"][0], scan_sin=a["scan_dir"][1], rays=a["ray_buf"],
                group=a["group"], base=a["base"], ci=a["ci"], cj=a["cj"])
            reveal = self._reveal_call(tab).bind(P=n, B=nb, group=a["group"], hs=nb + k, rng=self.max_range,
                                                  base=a["base"], ci=a["ci"], cj=a["cj"], h=self._h, w=self._w,
                                                  new_cells=a["new"])
            finish = kern.finish_step.bind(P=n, F=self.revealed_cells.shape[1], new_cells=a["new"], fl=a["fl"],
                                           revealed=self.revealed_cells, cell_area=self.cell_area_m2, hs=nb + k,
                                           off=nb, K=k)
            return dict(a, rays=rays, reveal=reveal, finish=finish)

        return self._cached(("step", id(tab), fov, k), tab, build)

    def _reveal_call(self, tab: PolarTable) -> Bound:
        """reveal_bins in key mode (the reference's comparison) with the table's and the fog's arrays bound."""
        def build():
            return self.kernels.reveal_bins.bind(
                stride=tab.key_stride, keys=tab.keys, dist=None, start=tab.group_start, off=self._offsets(tab),
                di=tab.di, dj=tab.dj, fog=self._fresh_flat, fog_len=self._fresh_flat.size)

        return self._cached(("reveal", id(tab)), tab, build)

    def _clear_cells(self, r: _Rays, distinct: bool) -> np.ndarray:
        """As the reference's, in one C pass (poses in order, so a cell two poses see counts for the first
        whether or not they are distinct); the same cells as :meth:`_enumerate`: the same sort keys and
        comparison."""
        p = len(r.base)
        new = np.zeros(p, dtype=np.int64)
        i64 = (np.ascontiguousarray(a, np.int64) for a in (r.group, r.base, r.ci, r.cj, r.h, r.w))
        group, base, ci, cj, h, w = i64
        self._reveal_call(r.tab)(P=p, B=group.shape[1], group=group, hit=r.hit_rows, hs=r.hit_rows.shape[1],
                                 rng=r.rng, base=base, ci=ci, cj=cj, h=h, w=w, new_cells=new)
        return new


class _OldConstructor(type):
    """The metaclass of the old name :class:`BatchedCoverage`: calling it picks a backend as
    :func:`~cvm_bench.coverage.backend.make_coverage` does (with a DeprecationWarning), and isinstance /
    issubclass test for the host reference, NativeCoverage included (what the old class was)."""

    def __call__(cls, plans: Sequence[FloorPlan], cell_size: float = 0.05, fov_deg: float = 90.0,
                 max_range: float = 5.0, sensor_height: float = 0.5, device=None, compile: bool = False,
                 native: bool = True):
        warnings.warn("BatchedCoverage(...) is deprecated: use cvm_bench.coverage.make_coverage(...), the same "
                      "arguments (device=None: the host reference, with its C kernels when they build)",
                      DeprecationWarning, stacklevel=2)
        kw = dict(cell_size=cell_size, fov_deg=fov_deg, max_range=max_range, sensor_height=sensor_height)
        if device is None:
            kernels = load_native() if native else None
            return ReferenceCoverage(plans, **kw) if kernels is None else NativeCoverage(plans, **kw, kernels=kernels)
        # make_coverage's torch branch (backend imports this module, so this one cannot import it back)
        from cvm_bench.coverage.fog_torch import TorchCoverage

        kw["cell_size"] = check_size("cell_size", cell_size)
        check_sensor(fov_deg, max_range)
        plans = list(plans)
        PlanRaycaster.check_plans(plans, sensor_height)
        return TorchCoverage(plans, **kw, device=device, compile=compile, native=native)

    def __instancecheck__(cls, obj) -> bool:
        return isinstance(obj, ReferenceCoverage)

    def __subclasscheck__(cls, sub) -> bool:
        return issubclass(sub, ReferenceCoverage)


class BatchedCoverage(metaclass=_OldConstructor):
    """Deprecated: the old name, kept until every caller uses
    :func:`~cvm_bench.coverage.backend.make_coverage`.

    ``BatchedCoverage(plans, ..., device=None, compile=False, native=True)`` returns what
    ``make_coverage`` with the same arguments returns (a :class:`NativeCoverage`, a
    :class:`ReferenceCoverage` or, with a device, a
    :class:`~cvm_bench.coverage.fog_torch.TorchCoverage`) and warns; ``isinstance(x,
    BatchedCoverage)`` is ``isinstance(x, ReferenceCoverage)``. It is no class of its own: nothing
    is ever an instance of exactly it.
    """



def check_sensor(fov_deg: float, max_range: float) -> None:
    if not (0.0 < fov_deg <= 360.0):
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg}")
    if not (max_range > 0.0 and math.isfinite(max_range)):
        raise ValueError(f"max_range must be a finite positive number of metres, got {max_range}")
