"""The grids shared by both coverage implementations: plan rasters, wall tables, polar cell tables.

- :func:`grid_frame` / :func:`rasterise`: the coverage grid of each plan (origin, shape) and
  its :class:`CellClass` raster, padded to one (N, F, H, W) array.
- :func:`wall_table`: every floor's wall footprints as (N, F, M, 4) boxes for the torch wall cast.
- :class:`PolarTable`: for a sensor anywhere in a cell, the cells within range grouped by
  bearing bin and sorted by distance (both implementations enumerate visible cells from it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

__all__ = ["PolarTable", "grid_frame", "polar_table", "rasterise", "wall_table"]


def grid_frame(plan, cell_size: float) -> tuple[tuple[float, float], tuple[int, int]]:
    """The coverage grid of ``plan``: ((origin_x, origin_y), (H, W)).

    Cell (i, j) (row i along y, column j along x) spans
    [origin + (j, i) * cell_size, origin + (j + 1, i + 1) * cell_size); the origin is a
    multiple of cell_size one cell outside the plan's bounds.
    """
    x0, y0, x1, y1 = plan.bounds()
    ox = (math.floor(x0 / cell_size + 1e-9) - 1) * cell_size
    oy = (math.floor(y0 / cell_size + 1e-9) - 1) * cell_size
    w = int(math.ceil((x1 - ox) / cell_size - 1e-9)) + 1
    h = int(math.ceil((y1 - oy) / cell_size - 1e-9)) + 1
    return (ox, oy), (h, w)


class PolarTable:
    """For a sensor anywhere in a cell, the cells within ``max_range`` grouped by bearing bin.

    Bearings are cut into ``num_bins`` bins of width ``dtheta`` (bin b centred on b * dtheta),
    so adjacent bin-centre rays are at most one cell apart at max range. The sensor's position
    inside its cell is quantised to ``SUB`` x ``SUB`` sub-positions (error <= cell/8 per axis);
    for each sub-position and bin the cells are sorted by distance, so the cells of a bin that a
    wall at distance d leaves visible are a prefix of that bin's list. The lists of all
    sub-positions and bins are concatenated in one array with sort keys
    ``(sub * num_bins + bin) * key_stride + distance``, so one ``searchsorted`` finds the visible
    prefix of every (pose, bin) at once.
    """

    SUB = 4

    def __init__(self, max_range: float, cell_size: float):
        self.max_range = max_range
        self.num_bins = max(8, math.ceil(2 * math.pi * max_range / cell_size))
        self.dtheta = 2 * math.pi / self.num_bins
        self.key_stride = max_range + 1.0
        r = int(math.ceil(max_range / cell_size)) + 2
        di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        di, dj = di.ravel(), dj.ravel()
        keys, dis, djs = [], [], []
        q = self.SUB
        for sub in range(q * q):
            sy, sx = ((sub // q) + 0.5) / q, ((sub % q) + 0.5) / q  # sensor inside its cell, in cells
            vx, vy = (dj + 0.5 - sx) * cell_size, (di + 0.5 - sy) * cell_size
            dist = np.hypot(vx, vy)
            keep = dist <= max_range
            b = np.mod(np.rint(np.arctan2(vy[keep], vx[keep]) / self.dtheta).astype(np.int64), self.num_bins)
            keys.append((sub * self.num_bins + b) * self.key_stride + dist[keep])
            dis.append(di[keep])
            djs.append(dj[keep])
        keys = np.concatenate(keys)
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.di = np.concatenate(dis)[order].astype(np.int32)
        self.dj = np.concatenate(djs)[order].astype(np.int32)
        groups = np.arange(q * q * self.num_bins + 1) * self.key_stride
        self.group_start = np.searchsorted(self.keys, groups - 0.5)  # (SUB^2 * num_bins + 1,)
        angle = np.arange(self.num_bins) * self.dtheta
        self.cos, self.sin = np.cos(angle), np.sin(angle)  # (num_bins,) direction of each bin's ray
        self._sectors: dict[float, np.ndarray] = {}

    def sector(self, fov: float) -> np.ndarray:
        """(B,) int64 bin offsets from the heading's bin covering a field of view of ``fov`` radians."""
        k = self._sectors.get(fov)
        if k is None:
            if fov >= 2 * math.pi - 1e-9:
                k = np.arange(self.num_bins)
            else:
                half = int(math.floor(fov / 2 / self.dtheta + 1e-9))
                k = np.arange(-half, half + 1)
            self._sectors[fov] = k
        return k

    def sector_bins(self, yaw: np.ndarray, fov: float) -> np.ndarray:
        """(P, B) int64 bins in [0, num_bins) of the field of view of headings yaw (P,)."""
        centre = np.rint(yaw / self.dtheta).astype(np.int64)
        return np.mod(centre[:, None] + self.sector(fov)[None], self.num_bins)


@lru_cache(maxsize=8)
def polar_table(max_range: float, cell_size: float) -> PolarTable:
    """The (cached) :class:`PolarTable` of a sensor range and cell size."""
    return PolarTable(max_range, cell_size)


def rasterise(plans: Sequence, cell_size: float):
    """The coverage grids of N plans: (origins (N, 2) float64, shapes (N, 2) int64 (H, W),
    num_floors (N,) int64, classes (N, F, H, W) uint8 CellClass, zero-padded past each plan)."""
    n = len(plans)
    frames = [grid_frame(p, cell_size) for p in plans]
    origins = np.asarray([f[0] for f in frames], dtype=np.float64)
    shapes = np.asarray([f[1] for f in frames], dtype=np.int64)
    num_floors = np.asarray([p.num_floors for p in plans], dtype=np.int64)
    fmax, hmax, wmax = int(num_floors.max()), int(shapes[:, 0].max()), int(shapes[:, 1].max())
    classes = np.zeros((n, fmax, hmax, wmax), dtype=np.uint8)
    for i, p in enumerate(plans):  # rasterising a plan: once per plan change
        h, w = frames[i][1]
        classes[i, : p.num_floors, :h, :w] = p.cell_classes(cell_size, frames[i][0], (h, w))
    return origins, shapes, num_floors, classes


def wall_table(plans: Sequence) -> np.ndarray:
    """(N, F, M, 4) float32 wall footprints [x0, y0, x1, y1] of every floor of N plans (M: the most
    walls on one floor), NaN-padded (a NaN box is never hit)."""
    rects = [p.wall_rects() for p in plans]
    fmax = max(p.num_floors for p in plans)
    counts = [[sum(1 for w in r if w[0] == f) for f in range(fmax)] for r in rects]
    m = max(1, max(max(c) for c in counts))
    out = np.full((len(plans), fmax, m, 4), np.nan, dtype=np.float32)
    for i, r in enumerate(rects):  # once per plan change
        k = [0] * fmax
        for f, x0, y0, x1, y1 in r:
            out[i, f, k[f]] = (x0, y0, x1, y1)
            k[f] += 1
    return out
