"""What makes a floor plan valid, checked once when a :class:`FloorPlan` is built.

A plan is refused (ValueError naming the bad value) when a field has the wrong type or
a non-finite / non-positive size, when it has no room, when two rooms of one floor
overlap, when some room cannot be reached from the others through doors and ramps, or
when it is not enclosed: the free cells (floor, stairwells) must be walled off from the
outside. The enclosure test rasterises the plan at ``min(5 cm, wall_thickness / 2)``
(so a wall is at least one cell thick) and looks for a 4-connected path of non-wall cells
from a free cell to an outside cell or the border of the grid.

Also the typed field readers of the JSON form (:func:`get_int`, :func:`get_number`, ...).
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from cvm_bench.coverage import geometry
from cvm_bench.coverage.parts import EPS, CellClass, Door, Ramp, Room

__all__ = ["ROOM_KINDS", "get_int", "get_list", "get_number", "get_str", "validate_plan"]

ROOM_KINDS = ("room", "corridor", "stairwell")
_MISSING = object()


def _is_int(v) -> bool:
    return isinstance(v, Integral) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def get_int(d: dict, key: str, where: str, default=_MISSING) -> int:
    """``d[key]`` as an int; ValueError naming ``where`` and ``key`` if missing (no default) or not an int."""
    v = d.get(key, default)
    if v is _MISSING:
        raise ValueError(f"{where} lacks {key!r}")
    if not _is_int(v):
        raise ValueError(f"{where}: {key!r} must be an integer, got {v!r}")
    return int(v)


def get_number(d: dict, key: str, where: str, default=_MISSING) -> float:
    """``d[key]`` as a finite float (ints accepted); ValueError naming ``where`` and ``key`` otherwise."""
    v = d.get(key, default)
    if v is _MISSING:
        raise ValueError(f"{where} lacks {key!r}")
    if not _is_number(v) or not math.isfinite(float(v)):
        raise ValueError(f"{where}: {key!r} must be a finite number, got {v!r}")
    return float(v)


def get_str(d: dict, key: str, where: str, default=_MISSING) -> str:
    v = d.get(key, default)
    if v is _MISSING:
        raise ValueError(f"{where} lacks {key!r}")
    if not isinstance(v, str):
        raise ValueError(f"{where}: {key!r} must be a string, got {v!r}")
    return v


def get_list(d: dict, key: str, where: str, default=_MISSING) -> list:
    v = d.get(key, default)
    if v is _MISSING:
        raise ValueError(f"{where} lacks {key!r}")
    if not isinstance(v, (list, tuple)):
        raise ValueError(f"{where}: {key!r} must be a list, got {v!r}")
    return list(v)


def _numbers(values, what: str, count: int) -> tuple[float, ...]:
    if not isinstance(values, (list, tuple)) or len(values) != count or not all(_is_number(v) for v in values):
        raise ValueError(f"{what} must be {count} numbers, got {values!r}")
    if not all(math.isfinite(float(v)) for v in values):
        raise ValueError(f"{what} has a non-finite value: {values!r}")
    return tuple(float(v) for v in values)


def _check_rect(r, what: str) -> None:
    x0, y0, x1, y1 = _numbers(r, what, 4)
    if not (x1 - x0 > EPS and y1 - y0 > EPS):
        raise ValueError(f"{what} {tuple(r)} must have x0 < x1 and y0 < y1")


def _check_fields(plan) -> None:
    nf = plan.num_floors
    if not _is_int(nf) or nf < 1:
        raise ValueError(f"num_floors must be an integer >= 1, got {nf!r}")
    for name in ("floor_height", "wall_thickness", "slab_thickness"):
        geometry.check_size(name, getattr(plan, name))
    if plan.slab_thickness >= plan.floor_height:
        raise ValueError(f"slab_thickness {plan.slab_thickness} m must be below floor_height {plan.floor_height} m")
    if plan.tier is not None and not isinstance(plan.tier, str):
        raise ValueError(f"tier must be a string or None, got {plan.tier!r}")
    if plan.seed is not None and not _is_int(plan.seed):
        raise ValueError(f"seed must be an integer or None, got {plan.seed!r}")
    n = len(plan.rooms)
    for i, r in enumerate(plan.rooms):
        if not isinstance(r, Room):
            raise ValueError(f"rooms[{i}] is a {type(r).__name__}, not a Room")
        if not _is_int(r.floor) or not 0 <= r.floor < nf:
            raise ValueError(f"room {i} is on floor {r.floor!r}; valid floors are 0..{nf - 1}")
        if r.kind not in ROOM_KINDS:
            raise ValueError(f"room {i} has kind {r.kind!r}; valid kinds: {', '.join(map(repr, ROOM_KINDS))}")
        if not isinstance(r.name, str):
            raise ValueError(f"room {i} has name {r.name!r}; a name is a string")
        if not isinstance(r.rects, tuple) or not r.rects:
            raise ValueError(f"room {i} needs a tuple of one or more rectangles, got {r.rects!r}")
        for k, q in enumerate(r.rects):
            _check_rect(q, f"room {i} rectangle {k}")
    for i, d in enumerate(plan.doors):
        if not isinstance(d, Door):
            raise ValueError(f"doors[{i}] is a {type(d).__name__}, not a Door")
        if not _is_int(d.floor) or not 0 <= d.floor < nf:
            raise ValueError(f"door {i} is on floor {d.floor!r}; valid floors are 0..{nf - 1}")
        _numbers((d.x, d.y), f"door {i} position", 2)
        geometry.check_size(f"door {i} width", d.width)
        if d.normal not in ("x", "y"):
            raise ValueError(f"door {i} normal {d.normal!r} is not one of 'x', 'y'")
        if not (len(d.rooms) == 2 and all(_is_int(v) and -1 <= v < n for v in d.rooms)):
            raise ValueError(f"door {i} joins rooms {d.rooms!r}; expected two indices in 0..{n - 1} (-1: unknown)")
    for i, rp in enumerate(plan.ramps):
        if not isinstance(rp, Ramp):
            raise ValueError(f"ramps[{i}] is a {type(rp).__name__}, not a Ramp")
        _check_rect(rp.rect, f"ramp {i} rect")
        if rp.axis not in ("x", "y") or rp.ascent not in (1, -1):
            raise ValueError(f"ramp {i} axis/ascent {rp.axis!r}/{rp.ascent!r}: valid are 'x'|'y' and +1|-1")
        if not (_is_int(rp.floor_low) and _is_int(rp.floor_high) and 0 <= rp.floor_low < rp.floor_high < nf):
            raise ValueError(f"ramp {i} floors {rp.floor_low!r} -> {rp.floor_high!r}: need 0 <= low < high <= {nf - 1}")
        if not (len(rp.rooms) == 2 and all(_is_int(v) and -1 <= v < n for v in rp.rooms)):
            raise ValueError(f"ramp {i} joins rooms {rp.rooms!r}; expected two indices in 0..{n - 1} (-1: unknown)")
    if plan.walls is not None:
        for i, w in enumerate(plan.walls):
            if not isinstance(w, (list, tuple)) or len(w) != 5 or not _is_int(w[0]) or not 0 <= w[0] < nf:
                raise ValueError(f"walls[{i}] = {w!r}: expected (floor in 0..{nf - 1}, x0, y0, x1, y1)")
            _check_rect(list(w[1:]), f"walls[{i}]")


def _check_overlaps(plan) -> None:
    rows = [(i, r.floor, *q) for i, r in enumerate(plan.rooms) for q in r.rects]
    a = np.asarray(rows, dtype=np.float64)  # (K, 6) room, floor, x0, y0, x1, y1
    ix = np.minimum(a[:, None, 4], a[None, :, 4]) - np.maximum(a[:, None, 2], a[None, :, 2])
    iy = np.minimum(a[:, None, 5], a[None, :, 5]) - np.maximum(a[:, None, 3], a[None, :, 3])
    bad = (ix > EPS) & (iy > EPS) & (a[:, None, 1] == a[None, :, 1]) & (a[:, None, 0] < a[None, :, 0])
    if bad.any():
        k, m = np.argwhere(bad)[0]
        i, j = int(a[k, 0]), int(a[m, 0])
        raise ValueError(f"rooms {i} ({plan.rooms[i].name or 'unnamed'}) and {j} ({plan.rooms[j].name or 'unnamed'}) "
                         f"overlap on floor {plan.rooms[i].floor}: rectangles {rows[k][2:]} and {rows[m][2:]}")


def _check_connected(plan) -> None:
    adj = plan.room_graph()
    seen, frontier = {0}, [0]
    while frontier:
        frontier = [v for u in frontier for v in adj[u] if v not in seen]
        seen.update(frontier)
    missing = [i for i in range(len(plan.rooms)) if i not in seen]
    if missing:
        names = ", ".join(f"{i} ({plan.rooms[i].name or 'unnamed'})" for i in missing[:5])
        raise ValueError(f"rooms {names}{' ...' if len(missing) > 5 else ''} cannot be reached from room 0 through "
                         f"doors or ramps; every room must be connected (add doors, or use doors='auto')")


def _check_enclosed(plan) -> None:
    from scipy import ndimage

    cs = min(0.05, plan.wall_thickness / 2)
    x0, y0, x1, y1 = plan.bounds()
    ox, oy = (math.floor(x0 / cs) - 2) * cs, (math.floor(y0 / cs) - 2) * cs
    shape = (int(math.ceil((y1 - oy) / cs)) + 2, int(math.ceil((x1 - ox) / cs)) + 2)
    if shape[0] * shape[1] > 20_000_000:
        raise ValueError(f"plan of {x1 - x0:.1f} x {y1 - y0:.1f} m is too large to check at {cs} m cells")
    classes = geometry.cell_classes(plan, cs, (ox, oy), shape)
    for f in range(plan.num_floors):
        c = classes[f]
        labels, _ = ndimage.label(c != CellClass.WALL)  # 4-connected
        free = np.unique(labels[(c == CellClass.FLOOR) | (c == CellClass.RAMP)])
        leak = np.intersect1d(free, np.unique(labels[c == CellClass.OUTSIDE]))
        if len(leak):
            ii, jj = np.nonzero((labels == leak[0]) & (c == CellClass.FLOOR) | (labels == leak[0]) & (c == CellClass.RAMP))
            x, y = ox + (jj[0] + 0.5) * cs, oy + (ii[0] + 0.5) * cs
            room = int(plan.room_at(x, y, f))
            raise ValueError(f"plan is not enclosed by walls: floor {f} is open to the outside from room {room} "
                             f"(near x={x:.2f}, y={y:.2f}); is there a door in an outer wall?")


def validate_plan(plan) -> None:
    """Raise ValueError naming what is wrong with ``plan`` (a FloorPlan being built), else return."""
    if not plan.rooms:
        raise ValueError("a floor plan needs at least one room, got none")
    _check_fields(plan)
    _check_overlaps(plan)
    _check_connected(plan)
    _check_enclosed(plan)
