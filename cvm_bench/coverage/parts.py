"""The parts of a floor plan: rooms, doors, ramps, cell classes and the generated tiers.

Units: metres and radians; x/y are the horizontal plane, z is up, floor ``f`` has its
walking surface at ``z = f * floor_height`` (see :class:`~cvm_bench.coverage.floorplan.FloorPlan`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from numbers import Real

import numpy as np

__all__ = ["EPS", "TIERS", "CellClass", "Door", "Ramp", "Rect", "Room", "TierSpec", "make_rect", "ramp_from_dict"]

EPS = 1e-6  # metres: coordinates closer than this are the same

class CellClass(IntEnum):
    """Geometric class of a map cell (see :meth:`FloorPlan.cell_classes`)."""

    OUTSIDE = 0  # not part of any room (outside the building, or a void)
    FLOOR = 1  # walkable floor of a room, corridor or doorway: the cells coverage counts
    WALL = 2
    RAMP = 3  # stairwell footprint (the ramp, or the hole above it on the upper floor)


@dataclass(frozen=True)
class TierSpec:
    """Room/floor counts of a generated tier."""

    num_floors: int
    rooms_per_floor: int
    corridors: bool


TIERS: dict[str, TierSpec] = {
    "1F6R-easy": TierSpec(num_floors=1, rooms_per_floor=6, corridors=False),
    "1F9R-medium": TierSpec(num_floors=1, rooms_per_floor=9, corridors=False),
    "2F18R-hard": TierSpec(num_floors=2, rooms_per_floor=9, corridors=True),
}

Rect = tuple[float, float, float, float]  # (x0, y0, x1, y1), x0 < x1, y0 < y1



def make_rect(r: Sequence[float]) -> Rect:
    """(x0, y0, x1, y1) floats of a 4-sequence; ValueError unless finite with x0 < x1 and y0 < y1."""
    try:
        ok = len(r) == 4 and all(isinstance(v, Real) and not isinstance(v, bool) for v in r)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"rectangle {r!r} must be 4 numbers (x0, y0, x1, y1)")
    x0, y0, x1, y1 = (float(v) for v in r)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise ValueError(f"rectangle {tuple(r)} has a non-finite coordinate")
    if not (x1 - x0 > EPS and y1 - y0 > EPS):
        raise ValueError(f"rectangle {tuple(r)} must have x0 < x1 and y0 < y1")
    return (x0, y0, x1, y1)


@dataclass(frozen=True)
class Room:
    """A free region on one floor: the union of ``rects`` (usually one rectangle).

    ``kind``: ``"room"`` (counted by the tiers), ``"corridor"`` or ``"stairwell"``.
    """

    floor: int
    rects: tuple[Rect, ...]
    kind: str = "room"
    name: str = ""

    @property
    def rect(self) -> Rect:
        """Bounding rectangle (x0, y0, x1, y1)."""
        r = np.asarray(self.rects)
        return (float(r[:, 0].min()), float(r[:, 1].min()), float(r[:, 2].max()), float(r[:, 3].max()))

    @property
    def area(self) -> float:
        """Area of the region in m^2 (walls included; see CoverageMap for floor area)."""
        return float(sum((r[2] - r[0]) * (r[3] - r[1]) for r in self.rects))

    @property
    def center(self) -> tuple[float, float]:
        """Area-weighted centre (x, y)."""
        a = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in self.rects])
        c = np.array([((r[0] + r[2]) / 2, (r[1] + r[3]) / 2) for r in self.rects])
        xy = (a[:, None] * c).sum(0) / a.sum()
        return float(xy[0]), float(xy[1])

    def contains(self, x, y) -> np.ndarray:
        """Whether points lie in the region. x, y: array-like of one shape -> bool array of that shape."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
        for x0, y0, x1, y1 in self.rects:
            inside |= (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        return inside


@dataclass(frozen=True)
class Door:
    """An opening of ``width`` metres centred at (x, y) in the wall on a room edge.

    ``normal``: the axis one walks along to pass through it ("x": the wall is the
    line x = const and the opening spans y in [y - width/2, y + width/2]; "y": the
    wall is y = const). ``rooms``: indices of the two rooms it joins.
    """

    floor: int
    x: float
    y: float
    width: float
    normal: str
    rooms: tuple[int, int] = (-1, -1)

    def opening(self, wall_thickness: float) -> Rect:
        """The free rectangle the door cuts out of its wall."""
        h, t = self.width / 2, wall_thickness / 2
        if self.normal == "x":
            return (self.x - t, self.y - h, self.x + t, self.y + h)
        return (self.x - h, self.y - t, self.x + h, self.y + t)


@dataclass(frozen=True)
class Ramp:
    """A straight ramp from floor ``floor_low`` to ``floor_high``.

    ``rect``: walkable footprint (x0, y0, x1, y1). It rises along ``axis`` ("x" or
    "y"); ``ascent`` +1 means it climbs toward +axis, -1 toward -axis. The low end
    opens into the stairwell room ``rooms[0]`` on the low floor, the high end out of
    the stairwell room ``rooms[1]`` on the high floor.
    """

    rect: Rect
    axis: str
    ascent: int
    floor_low: int
    floor_high: int
    rooms: tuple[int, int] = (-1, -1)

    @property
    def length(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) if self.axis == "x" else (y1 - y0)

    def progress(self, x, y) -> np.ndarray:
        """Fraction of the climb done at (x, y), clipped to [0, 1]; arrays of one shape."""
        x0, y0, x1, y1 = self.rect
        if self.axis == "x":
            s = (np.asarray(x, dtype=np.float64) - x0) / (x1 - x0)
        else:
            s = (np.asarray(y, dtype=np.float64) - y0) / (y1 - y0)
        if self.ascent < 0:
            s = 1.0 - s
        return np.clip(s, 0.0, 1.0)

    def contains(self, x, y) -> np.ndarray:
        x0, y0, x1, y1 = self.rect
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)

    def end_points(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((x, y) of the middle of the low edge, (x, y) of the middle of the high edge)."""
        x0, y0, x1, y1 = self.rect
        if self.axis == "x":
            lo, hi = ((x0, (y0 + y1) / 2), (x1, (y0 + y1) / 2))
        else:
            lo, hi = (((x0 + x1) / 2, y0), ((x0 + x1) / 2, y1))
        return (lo, hi) if self.ascent > 0 else (hi, lo)

    def slope_deg(self, floor_height: float) -> float:
        return math.degrees(math.atan2((self.floor_high - self.floor_low) * floor_height, self.length))



def ramp_from_dict(q: dict) -> Ramp:
    """A :class:`Ramp` from its :meth:`FloorPlan.to_dict` form."""
    return Ramp(make_rect(q["rect"]), q["axis"], int(q["ascent"]), int(q["floor_low"]), int(q["floor_high"]),
                tuple(int(v) for v in q.get("rooms", (-1, -1))))
