"""Procedural floor plans of the paper's tiers ("1F6R-easy", "1F9R-medium", "2F18R-hard").

:func:`generate_layout` returns the keyword arguments of a :class:`FloorPlan` (rooms,
doors, ramps, ...); :meth:`FloorPlan.generate` builds (and caches) the plan. Every random
draw comes from one generator seeded by (seed, tier), so a seed always gives the same plan.
Rooms come from a binary space partition of the floor's outline into rooms 2.5-6 m a side;
doors from a random spanning tree of the rooms that touch, plus a few extra doors.
"""

from __future__ import annotations

import math

import numpy as np

from cvm_bench.coverage.geometry import shared_edges
from cvm_bench.coverage.parts import EPS, TIERS, Door, Ramp, Rect, Room, TierSpec

__all__ = ["SNAP", "generate_layout"]

SNAP = 0.1  # generated coordinates are multiples of 10 cm, so walls align with 5 cm cells


def generate_layout(tier: str, seed: int) -> dict:
    """FloorPlan keyword arguments of a procedural plan of ``tier`` (a key of TIERS), deterministic by seed."""
    if tier not in TIERS:
        raise ValueError(f"unknown floor-plan tier {tier!r}; valid tiers: {', '.join(TIERS)}")
    spec = TIERS[tier]
    rng = np.random.default_rng([int(seed) & (2**63 - 1), list(TIERS).index(tier)])
    for _ in range(500):
        layout = (_try_two_floor if spec.corridors else _try_one_floor)(spec, rng)
        if layout is not None:
            return layout
    raise RuntimeError(f"could not generate a {tier!r} plan for seed {seed}")  # pragma: no cover


_MIN_SIDE, _MAX_SIDE, _MAX_ASPECT = 2.5, 6.0, 2.0
_DOOR_WIDTH, _DOOR_MARGIN = 0.9, 0.3


def _snap(v: float) -> float:
    return round(v / SNAP) * SNAP


def _room_ok(w: float, h: float) -> bool:
    lo, hi = min(w, h), max(w, h)
    return lo >= _MIN_SIDE - EPS and hi <= _MAX_SIDE + EPS and hi / lo <= _MAX_ASPECT + EPS


def _bsp(rect: Rect, k: int, rng: np.random.Generator, budget: list[int]) -> list[Rect] | None:
    """Split ``rect`` into exactly k rooms passing :func:`_room_ok` (None if that failed)."""
    budget[0] -= 1
    if budget[0] < 0:
        return None
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    if k == 1:
        return [rect] if _room_ok(w, h) else None
    for _ in range(6):
        axis = (0 if w >= h else 1) if rng.random() < 0.8 else (1 if w >= h else 0)
        k1 = int(rng.integers(1, k)) if rng.random() < 0.4 else k // 2 + int(rng.integers(0, k % 2 + 1))
        k1 = min(max(k1, 1), k - 1)
        length = w if axis == 0 else h
        cut = _snap((x0 if axis == 0 else y0) + length * (k1 / k + rng.uniform(-0.1, 0.1)))
        if axis == 0:
            a, b = (x0, y0, cut, y1), (cut, y0, x1, y1)
        else:
            a, b = (x0, y0, x1, cut), (x0, cut, x1, y1)
        la = (a[2] - a[0]) if axis == 0 else (a[3] - a[1])
        lb = (b[2] - b[0]) if axis == 0 else (b[3] - b[1])
        if la < _MIN_SIDE * 0.999 or lb < _MIN_SIDE * 0.999:
            continue
        ra = _bsp(a, k1, rng, budget)
        if ra is None:
            continue
        rb = _bsp(b, k - k1, rng, budget)
        if rb is None:
            continue
        return ra + rb
    return None


def _spanning_doors(rooms: list[Room], candidates: list[int], rng: np.random.Generator, extra_p: float,
                    prefer_corridor: bool) -> list[Door] | None:
    """Doors joining ``candidates`` (room indices): a random spanning tree of the touching
    pairs plus extra doors with probability ``extra_p``. None if they are not connected."""
    cand = set(candidates)
    edges = []
    for i, j, fl, n, line, lo, hi in shared_edges(rooms):
        if i in cand and j in cand and hi - lo >= _DOOR_WIDTH + 2 * _DOOR_MARGIN:
            corridor = rooms[i].kind == "corridor" or rooms[j].kind == "corridor"
            weight = rng.random() * (0.25 if (prefer_corridor and corridor) else 1.0)
            edges.append((weight, i, j, fl, n, line, lo, hi))
    edges.sort(key=lambda e: e[0])
    parent = {i: i for i in cand}

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    doors, used = [], set()
    for e in edges:
        _, i, j, fl, n, line, lo, hi = e
        ri, rj = root(i), root(j)
        take = ri != rj or ((i, j) not in used and rng.random() < extra_p)
        if not take:
            continue
        parent[ri] = rj
        used.add((i, j))
        c_lo = lo + _DOOR_MARGIN + _DOOR_WIDTH / 2
        c_hi = max(c_lo, hi - _DOOR_MARGIN - _DOOR_WIDTH / 2)  # an edge exactly 1.5 m long can round below c_lo
        c = min(max(_snap(rng.uniform(c_lo, c_hi)), c_lo), c_hi)
        x, y = (line, c) if n == "x" else (c, line)
        doors.append(Door(fl, x, y, _DOOR_WIDTH, n, (i, j)))
    if len({root(i) for i in cand}) != 1:
        return None
    return doors




def _try_one_floor(spec: TierSpec, rng: np.random.Generator) -> dict | None:
    k = spec.rooms_per_floor
    area = k * rng.uniform(12.0, 22.0)
    aspect = rng.uniform(1.0, 1.6)
    w = _snap(math.sqrt(area * aspect))
    d = _snap(area / w)
    rects = _bsp((0.0, 0.0, w, d), k, rng, [400])
    if rects is None:
        return None
    rooms = [Room(0, (r,), "room", f"room_{i}") for i, r in enumerate(rects)]
    doors = _spanning_doors(rooms, list(range(k)), rng, extra_p=0.3, prefer_corridor=False)
    if doors is None:
        return None
    return {"rooms": tuple(rooms), "doors": tuple(doors)}


def _try_two_floor(spec: TierSpec, rng: np.random.Generator) -> dict | None:
    """Two stacked floors, each with a narrow corridor; a ramp rises in +y along the west
    wall from corridor 0 (floor 0) to corridor 1 (floor 1), which runs further north.

        y ^   floor 0                          floor 1
          |   [void][   north rooms      ]    [      north rooms (k)     ]
          |   [ramp][   north rooms      ]    [======= corridor 1 =======]
          |   [ramp][   (9 - k) rooms    ]    [hole][  south rooms       ]
          |   [====== corridor 0 ========]    [void][  (9 - k) rooms     ]
          |   [      south rooms (k)     ]    [void][                    ]
          +----------------------------------------------------------> x
    """
    t = 0.1
    cw = _snap(rng.choice([1.1, 1.2]))
    wr, ramp_len = 1.4, 8.0
    width = _snap(rng.uniform(12.0, 15.0))
    s = _snap(rng.uniform(3.0, 5.0))
    n1 = _snap(rng.uniform(3.0, 5.0))
    depth = s + cw + ramp_len + cw + n1
    y_ramp0, y_ramp1 = s + cw, s + cw + ramp_len
    rooms: list[Room] = []
    doors: list[Door] = []
    wells = []
    for f in range(2):
        k_band = int(rng.choice([3, 4]))
        if f == 0:
            band, region = (0.0, 0.0, width, s), (wr, y_ramp0, width, depth)
            corridor = (0.0, s, width, y_ramp0)
        else:
            band, region = (0.0, depth - n1, width, depth), (wr, 0.0, width, y_ramp1)
            corridor = (0.0, y_ramp1, width, y_ramp1 + cw)
        ra = _bsp(band, k_band, rng, [200])
        rb = _bsp(region, spec.rooms_per_floor - k_band, rng, [400])
        if ra is None or rb is None:
            return None
        first = len(rooms)
        rooms += [Room(f, (r,), "room", f"room_{f}_{i}") for i, r in enumerate(ra + rb)]
        rooms.append(Room(f, (corridor,), "corridor", f"corridor_{f}"))
        members = list(range(first, len(rooms)))
        rooms.append(Room(f, ((0.0, y_ramp0, wr, y_ramp1),), "stairwell", f"stairwell_{f}"))
        wells.append(len(rooms) - 1)
        fd = _spanning_doors(rooms, members, rng, extra_p=0.15, prefer_corridor=True)
        if fd is None:
            return None
        doors += fd
        # the stairwell opens onto the corridor over its full inner width
        y_open = y_ramp0 if f == 0 else y_ramp1
        doors.append(Door(f, wr / 2, y_open, wr - t, "y", (members[-1], wells[-1])))
    ramp = Ramp((t / 2, y_ramp0, wr - t / 2, y_ramp1), "y", 1, 0, 1, (wells[0], wells[1]))
    return {"rooms": tuple(rooms), "doors": tuple(doors), "ramps": (ramp,), "num_floors": 2, "wall_thickness": t}
