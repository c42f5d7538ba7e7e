"""Floor-plan geometry: walls from room edges, boxes and meshes, rasterising onto a grid.

Functions of plain data (rectangles, :class:`Room` / :class:`Door` lists) or of a plan
(any object with the fields of :class:`~cvm_bench.coverage.floorplan.FloorPlan`, passed as
``plan``); :class:`FloorPlan`'s geometry methods are thin calls of these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cvm_bench.coverage.parts import EPS, CellClass, Door, Rect, Room

__all__ = ["cell_classes", "check_size", "edges", "floor_boxes", "infer_door", "mask_to_boxes", "mesh_parts",
           "occupancy_layout", "ramp_vertices", "shared_edges", "wall_boxes", "walls_from_rooms"]


def edges(r: Rect):
    """The 4 edges of a rectangle as (normal, line, lo, hi)."""
    x0, y0, x1, y1 = r
    return [("x", x0, y0, y1), ("x", x1, y0, y1), ("y", y0, x0, x1), ("y", y1, x0, x1)]


def shared_edges(rooms: Sequence[Room]):
    """(i, j, floor, normal, line, lo, hi) for every pair of rooms touching along a segment."""
    out = []
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            a, b = rooms[i], rooms[j]
            if a.floor != b.floor:
                continue
            for ra in a.rects:
                for rb in b.rects:
                    for n, la, lo_a, hi_a in edges(ra):
                        for m, lb, lo_b, hi_b in edges(rb):
                            if n == m and abs(la - lb) < EPS:
                                lo, hi = max(lo_a, lo_b), min(hi_a, hi_b)
                                if hi - lo > EPS:
                                    out.append((i, j, a.floor, n, la, lo, hi))
    # a pair touches on one side of each rect, so the opposite-edge test above never double-counts
    return out


def infer_door(rooms: Sequence[Room], floor: int, x: float, y: float, width: float) -> Door:
    """The door at (x, y): snapped onto the nearest room edge, joining the rooms on both sides."""
    best = None
    for i, j, fl, n, line, lo, hi in shared_edges(rooms):
        if fl != floor:
            continue
        along, across = (y, x) if n == "x" else (x, y)
        if lo - EPS <= along <= hi + EPS:
            dist = abs(across - line)
            if best is None or dist < best[0]:
                best = (dist, i, j, n, line)
    if best is None or best[0] > 0.5:
        raise ValueError(f"door at ({x}, {y}) on floor {floor} is not on an edge shared by two rooms")
    _, i, j, n, line = best
    return Door(floor, line if n == "x" else x, y if n == "x" else line, width, n, (i, j))


def _subtract(intervals: list[tuple[float, float]], cut: tuple[float, float]) -> list[tuple[float, float]]:
    out = []
    c0, c1 = cut
    for a, b in intervals:
        if c1 <= a or c0 >= b:
            out.append((a, b))
            continue
        if c0 > a:
            out.append((a, c0))
        if c1 < b:
            out.append((c1, b))
    return [(a, b) for a, b in out if b - a > EPS]


def walls_from_rooms(rooms: Sequence[Room], doors: Sequence[Door], thickness: float):
    """Wall footprints centred on room edges: edges on one line are merged, extended by
    half a wall at each end (so corners close) and door openings are cut out."""
    t = thickness / 2
    lines: dict[tuple[int, str, float], list[tuple[float, float]]] = {}
    for r in rooms:
        for q in r.rects:
            for n, line, lo, hi in edges(q):
                lines.setdefault((r.floor, n, round(line, 6)), []).append((lo - t, hi + t))
    # edges interior to a multi-rect room (two of its rects touching) are not walls
    interior: dict[tuple[int, str, float], list[tuple[float, float]]] = {}
    for r in rooms:
        for a in range(len(r.rects)):
            for b in range(a + 1, len(r.rects)):
                for n, la, lo_a, hi_a in edges(r.rects[a]):
                    for m, lb, lo_b, hi_b in edges(r.rects[b]):
                        if n == m and abs(la - lb) < EPS:
                            lo, hi = max(lo_a, lo_b), min(hi_a, hi_b)
                            if hi - lo > EPS:
                                interior.setdefault((r.floor, n, round(la, 6)), []).append((lo + t, hi - t))
    out = []
    for key in sorted(lines):
        f, n, line = key
        segs = sorted(lines[key])
        merged: list[tuple[float, float]] = []
        for a, b in segs:
            if merged and a <= merged[-1][1] + EPS:
                merged[-1] = (merged[-1][0], max(merged[-1][1], b))
            else:
                merged.append((a, b))
        for cut in interior.get(key, []):
            merged = _subtract(merged, cut)
        for d in doors:
            if d.floor == f and d.normal == n and abs((d.x if n == "x" else d.y) - line) < EPS:
                c = d.y if n == "x" else d.x
                merged = _subtract(merged, (c - d.width / 2, c + d.width / 2))
        for a, b in merged:
            if n == "x":
                out.append((f, line - t, a, line + t, b))
            else:
                out.append((f, a, line - t, b, line + t))
    return out


def mask_to_boxes(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover a 2-D bool mask with disjoint boxes (i0, j0, i1, j1): row runs merged downwards."""
    boxes: list[list[int]] = []
    open_runs: dict[tuple[int, int], list[int]] = {}
    h = mask.shape[0]
    for i in range(h + 1):
        runs = set()
        if i < h:
            row = np.concatenate([[False], mask[i], [False]])
            d = np.flatnonzero(np.diff(row.astype(np.int8)))
            runs = {(int(d[k]), int(d[k + 1])) for k in range(0, len(d), 2)}
        new_open = {}
        for run, box in open_runs.items():
            if run in runs:
                box[2] = i + 1
                new_open[run] = box
            else:
                boxes.append(box)
        for run in runs:
            if run not in new_open:
                new_open[run] = [i, run[0], i + 1, run[1]]
        open_runs = new_open
    return [(b[0], b[1], b[2], b[3]) for b in boxes]



def wall_boxes(plan, floor: int | None = None):
    """(M, 6) float64 wall boxes [x0, y0, z0, x1, y1, z1]; walls above floor 0 start at the slab underside."""
    rows = []
    for f, x0, y0, x1, y1 in plan.wall_rects():
        if floor is not None and f != floor:
            continue
        z0 = f * plan.floor_height - (plan.slab_thickness if f > 0 else 0.0)
        rows.append((x0, y0, z0, x1, y1, f * plan.floor_height + plan.wall_height))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 6)


def floor_boxes(plan):
    """(M, 6) float64 floor-slab boxes [x0, y0, z0, x1, y1, z1] under every room but the upper stairwells."""
    upper_wells = {rp.rooms[1] for rp in plan.ramps}
    rows = []
    for i, r in enumerate(plan.rooms):
        if i in upper_wells:
            continue  # the hole the ramp comes up through
        z1 = r.floor * plan.floor_height
        for x0, y0, x1, y1 in r.rects:
            rows.append((x0, y0, z1 - plan.slab_thickness, x1, y1, z1))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 6)


def ramp_vertices(plan, i: int):
    """(6, 3) float64 vertices of ramp ``i`` as a solid wedge (convex), from the low floor to the high one."""
    rp = plan.ramps[i]
    x0, y0, x1, y1 = rp.rect
    zl, zh = rp.floor_low * plan.floor_height, rp.floor_high * plan.floor_height
    (lx, ly), _ = rp.end_points()
    if rp.axis == "x":
        lo_x = lx
        hi_x = x1 if lo_x == x0 else x0
        v = [(lo_x, y0, zl), (lo_x, y1, zl), (hi_x, y0, zl), (hi_x, y1, zl), (hi_x, y0, zh), (hi_x, y1, zh)]
    else:
        lo_y = ly
        hi_y = y1 if lo_y == y0 else y0
        v = [(x0, lo_y, zl), (x1, lo_y, zl), (x0, hi_y, zl), (x1, hi_y, zl), (x0, hi_y, zh), (x1, hi_y, zh)]
    return np.asarray(v, dtype=np.float64)


def mesh_parts(plan):
    """{"walls": trimesh, "floors": trimesh, "ramps": [trimesh, ...]} in world coordinates."""
    import trimesh

    def boxes(b: np.ndarray):
        ms = []
        for x0, y0, z0, x1, y1, z1 in b:
            m = trimesh.creation.box(extents=(x1 - x0, y1 - y0, z1 - z0))
            m.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
            ms.append(m)
        return trimesh.util.concatenate(ms) if ms else trimesh.Trimesh()

    ramps = [trimesh.convex.convex_hull(ramp_vertices(plan, i)) for i in range(len(plan.ramps))]
    return {"walls": boxes(wall_boxes(plan)), "floors": boxes(floor_boxes(plan)), "ramps": ramps}


def cell_classes(plan, cell_size: float, origin: tuple[float, float], shape: tuple[int, int]):
    """(F, H, W) uint8 :class:`CellClass` of the cells of a grid (cell (i, j) centred at
    origin + ((j + 0.5), (i + 0.5)) * cell_size). A cell takes the class of the geometry
    under its centre; walls win over rooms."""
    h, w = shape
    xs = origin[0] + (np.arange(w) + 0.5) * cell_size
    ys = origin[1] + (np.arange(h) + 0.5) * cell_size
    out = np.zeros((plan.num_floors, h, w), dtype=np.uint8)

    def fill(f, r, value):
        x0, y0, x1, y1 = r
        j0, j1 = np.searchsorted(xs, x0), np.searchsorted(xs, x1)
        i0, i1 = np.searchsorted(ys, y0), np.searchsorted(ys, y1)
        out[f, i0:i1, j0:j1] = value

    for r in plan.rooms:
        v = CellClass.RAMP if r.kind == "stairwell" else CellClass.FLOOR
        for q in r.rects:
            fill(r.floor, q, v)
    for f, x0, y0, x1, y1 in plan.wall_rects():
        fill(f, (x0, y0, x1, y1), CellClass.WALL)
    return out



def occupancy_layout(grid, cell_size: float, origin: tuple[float, float] = (0.0, 0.0), exclude_border: bool = True):
    """Rooms and walls of an occupancy grid (see :meth:`FloorPlan.from_occupancy`):
    (rooms list[Room], walls list[(floor, x0, y0, x1, y1)], num_floors)."""
    g = np.asarray(grid)
    if g.ndim == 2:
        g = g[None]
    if g.ndim != 3 or g.shape[1] == 0 or g.shape[2] == 0:
        raise ValueError(f"occupancy grid must be (H, W) or (F, H, W), got shape {np.asarray(grid).shape}")
    if not np.issubdtype(g.dtype, np.number) and g.dtype != bool:
        raise ValueError(f"occupancy grid must be numeric or bool, got dtype {g.dtype}")
    check_size("cell_size", cell_size)
    from scipy import ndimage

    ox, oy = float(origin[0]), float(origin[1])
    if not (math.isfinite(ox) and math.isfinite(oy)):
        raise ValueError(f"origin must be finite, got {tuple(origin)}")
    occ = g != 0
    rooms: list[Room] = []
    walls: list[tuple[int, float, float, float, float]] = []
    for f in range(g.shape[0]):
        for i0, j0, i1, j1 in mask_to_boxes(occ[f]):
            walls.append((f, ox + j0 * cell_size, oy + i0 * cell_size, ox + j1 * cell_size, oy + i1 * cell_size))
        labels, n = ndimage.label(~occ[f])
        for lab in range(1, n + 1):
            comp = labels == lab
            if exclude_border and (comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any()):
                continue
            rects = tuple(
                (ox + j0 * cell_size, oy + i0 * cell_size, ox + j1 * cell_size, oy + i1 * cell_size)
                for i0, j0, i1, j1 in mask_to_boxes(comp)
            )
            rooms.append(Room(f, rects, "room", f"room_{len(rooms)}"))
    if not rooms:
        raise ValueError("occupancy grid has no enclosed free region (no room)")
    return rooms, walls, g.shape[0]


def check_size(name: str, value) -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is a finite number > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number of metres, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0 metres, got {value!r}")
    return v
