"""Floor plans: rooms, doors, floors and the ramps joining them.

A :class:`FloorPlan` is a set of axis-aligned free regions ("rooms", with
``kind`` ``"room"``, ``"corridor"`` or ``"stairwell"``) on one or more floors.
Walls of thickness ``wall_thickness`` stand centred on every room edge, with
openings where a :class:`Door` is; rooms that touch share one wall. Floors are
stacked ``floor_height`` metres apart and joined by straight :class:`Ramp` s that
rise through a stairwell (a room on the lower floor, a walled hole on the upper).

Units: metres and radians; x/y are the horizontal plane, z is up, floor ``f``
has its walking surface at ``z = f * floor_height``.

Sources of plans:

- :meth:`FloorPlan.generate` (tier, seed): procedural plans with the paper's
  room and floor counts ("1F6R-easy", "1F9R-medium", "2F18R-hard").
- :meth:`FloorPlan.single_room`, :meth:`FloorPlan.from_rectangles`,
  :meth:`FloorPlan.from_occupancy` for user layouts.
- :meth:`FloorPlan.from_dict` / :meth:`FloorPlan.load` (JSON).

The parts (:class:`Room`, :class:`Door`, :class:`Ramp`, :class:`CellClass`) live in
:mod:`parts`, the geometry (walls, meshes, rasterising) in :mod:`geometry`, procedural
generation in :mod:`generate`; this module is the model, its constructors and its JSON form.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from cvm_bench.coverage import geometry
from cvm_bench.coverage.checks import get_int, get_list, get_number, get_str, validate_plan
from cvm_bench.coverage.generate import generate_layout
from cvm_bench.coverage.geometry import (
    check_size,
    infer_door,
    occupancy_layout,
    shared_edges,
    walls_from_rooms,
)
from cvm_bench.coverage.parts import (
    TIERS,
    CellClass,
    Door,
    Ramp,
    Rect,
    Room,
    TierSpec,
    make_rect,
    ramp_from_dict,
)
from cvm_bench.io import atomic_write_text

__all__ = ["TIERS", "CellClass", "Door", "FloorPlan", "Ramp", "Room", "TierSpec"]


@dataclass(frozen=True)
class FloorPlan:
    """Rooms, doors and ramps of a building (see the module docstring).

    ``walls``: None -> walls are derived from the room edges and doors (the usual
    case); otherwise an explicit tuple of (floor, x0, y0, x1, y1) wall footprints
    (used by :meth:`from_occupancy`).
    """

    rooms: tuple[Room, ...]
    doors: tuple[Door, ...] = ()
    ramps: tuple[Ramp, ...] = ()
    num_floors: int = 1
    floor_height: float = 2.4
    wall_thickness: float = 0.1
    slab_thickness: float = 0.2
    walls: tuple[tuple[int, float, float, float, float], ...] | None = None
    tier: str | None = None
    seed: int | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        for name in ("rooms", "doors", "ramps"):  # lists are accepted; the frozen plan keeps tuples
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)):
                raise ValueError(f"{name} must be a tuple or list, got {type(v).__name__}")
            object.__setattr__(self, name, tuple(v))
        if self.walls is not None:
            if not isinstance(self.walls, (tuple, list)):
                raise ValueError(f"walls must be None or a tuple of (floor, x0, y0, x1, y1), got {self.walls!r}")
            object.__setattr__(self, "walls", tuple(tuple(w) if isinstance(w, list) else w for w in self.walls))
        validate_plan(self)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def generate(cls, tier: str, seed: int) -> FloorPlan:
        """A procedural plan of ``tier`` ("1F6R-easy" | "1F9R-medium" | "2F18R-hard"), deterministic by seed.

        Rooms are 2.5-6 m a side, every room is reachable through doors (and, in the
        two-floor tier, a ramp between floors whose stairwell opens onto a narrow
        corridor on each floor).
        """
        if tier not in TIERS:
            raise ValueError(f"unknown floor-plan tier {tier!r}; valid tiers: {', '.join(TIERS)}")
        return _generated(tier, int(seed))

    @classmethod
    def single_room(cls, width: float, depth: float, wall_thickness: float = 0.1) -> FloorPlan:
        """One closed room whose free interior is exactly [0, width] x [0, depth] (walls stand outside it)."""
        width, depth = check_size("width", width), check_size("depth", depth)
        wall_thickness = check_size("wall_thickness", wall_thickness)
        t = wall_thickness / 2
        room = Room(0, (make_rect((-t, -t, width + t, depth + t)),), "room", "room_0")
        return cls(rooms=(room,), wall_thickness=wall_thickness)

    @classmethod
    def from_rectangles(
        cls,
        rooms: Sequence,
        doors: Sequence | str | None = "auto",
        ramps: Sequence = (),
        num_floors: int | None = None,
        door_width: float = 0.9,
        **kwargs,
    ) -> FloorPlan:
        """A plan from room rectangles that touch along shared walls.

        rooms: each (x0, y0, x1, y1), (floor, x0, y0, x1, y1), a :class:`Room`, or a
            dict {"rect" | "rects", "floor", "kind", "name"}.
        doors: "auto" (one door of ``door_width`` in the middle of every shared edge
            at least door_width + 0.2 m long), None (no doors), or a list of
            (x, y), (floor, x, y), :class:`Door` or dict {"floor", "x", "y", "width"}; the
            wall orientation and the joined rooms are inferred from the room edges.
        ramps: :class:`Ramp` s or dicts (see :meth:`to_dict`).
        kwargs: floor_height, wall_thickness, slab_thickness.
        """
        parsed: list[Room] = []
        for i, r in enumerate(rooms):
            if isinstance(r, Room):
                parsed.append(r)
            elif isinstance(r, dict):
                rects = r.get("rects", [r["rect"]] if "rect" in r else None)
                if rects is None:
                    raise ValueError(f"room {i} dict needs 'rect' or 'rects', got keys {sorted(r)}")
                parsed.append(Room(int(r.get("floor", 0)), tuple(make_rect(q) for q in rects),
                                   r.get("kind", "room"), r.get("name", f"room_{i}")))
            elif len(r) == 4:
                parsed.append(Room(0, (make_rect(r),), "room", f"room_{i}"))
            elif len(r) == 5:
                parsed.append(Room(int(r[0]), (make_rect(r[1:]),), "room", f"room_{i}"))
            else:
                raise ValueError(f"room {i} = {r!r}: expected (x0, y0, x1, y1) or (floor, x0, y0, x1, y1)")
        nf = num_floors if num_floors is not None else 1 + max((r.floor for r in parsed), default=0)
        ramp_list = [rp if isinstance(rp, Ramp) else ramp_from_dict(rp) for rp in ramps]
        door_list: list[Door] = []
        if isinstance(doors, str):
            if doors != "auto":
                raise ValueError(f"doors={doors!r}: expected 'auto', None or a list of doors")
            for i, j, fl, normal, line, lo, hi in shared_edges(parsed):
                if hi - lo >= door_width + 0.2:
                    c = (lo + hi) / 2
                    x, y = (line, c) if normal == "x" else (c, line)
                    door_list.append(Door(fl, x, y, door_width, normal, (i, j)))
        elif doors is not None:
            for d in doors:
                if isinstance(d, Door):
                    door_list.append(d)
                    continue
                if isinstance(d, dict):
                    fl, x, y, w = int(d.get("floor", 0)), float(d["x"]), float(d["y"]), float(d.get("width", door_width))
                elif len(d) == 2:
                    fl, x, y, w = 0, float(d[0]), float(d[1]), door_width
                else:
                    fl, x, y, w = int(d[0]), float(d[1]), float(d[2]), door_width
                door_list.append(infer_door(parsed, fl, x, y, w))
        return cls(rooms=tuple(parsed), doors=tuple(door_list), ramps=tuple(ramp_list), num_floors=nf, **kwargs)

    @classmethod
    def from_occupancy(
        cls,
        grid,
        cell_size: float,
        origin: tuple[float, float] = (0.0, 0.0),
        exclude_border: bool = True,
        **kwargs,
    ) -> FloorPlan:
        """A plan from an occupancy grid.

        grid: (H, W) or (F, H, W) array, nonzero = wall/occupied; row i spans
            y in [origin_y + i*cell_size, origin_y + (i+1)*cell_size), column j likewise in x.
        Every 4-connected free component becomes a room; with ``exclude_border``
        components touching the grid border count as outside, not rooms. Walls are
        the occupied cells, full height, merged into boxes.
        """
        rooms, walls, num_floors = occupancy_layout(grid, cell_size, origin, exclude_border)
        kwargs.setdefault("wall_thickness", float(cell_size))
        return cls(rooms=tuple(rooms), num_floors=num_floors, walls=tuple(walls), **kwargs)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-serialisable description; :meth:`from_dict` inverts it exactly."""
        return {
            "format": "cvm_bench.floorplan/1",
            "tier": self.tier,
            "seed": self.seed,
            "num_floors": self.num_floors,
            "floor_height": self.floor_height,
            "wall_thickness": self.wall_thickness,
            "slab_thickness": self.slab_thickness,
            "rooms": [{"floor": r.floor, "kind": r.kind, "name": r.name, "rects": [list(q) for q in r.rects]}
                      for r in self.rooms],
            "doors": [{"floor": d.floor, "x": d.x, "y": d.y, "width": d.width, "normal": d.normal,
                       "rooms": list(d.rooms)} for d in self.doors],
            "ramps": [{"rect": list(rp.rect), "axis": rp.axis, "ascent": rp.ascent, "floor_low": rp.floor_low,
                       "floor_high": rp.floor_high, "rooms": list(rp.rooms)} for rp in self.ramps],
            "walls": None if self.walls is None else [list(w) for w in self.walls],
        }

    @classmethod
    def from_dict(cls, d: dict) -> FloorPlan:
        """The plan of a :meth:`to_dict` dict; ValueError naming the first missing or wrongly typed field."""
        if not isinstance(d, dict) or "rooms" not in d:
            raise ValueError("not a floor-plan dict (expected the output of FloorPlan.to_dict)")
        rooms, doors, ramps = [], [], []
        for i, r in enumerate(get_list(d, "rooms", "floor plan")):
            w = f"rooms[{i}]"
            if not isinstance(r, dict):
                raise ValueError(f"{w} must be a dict, got {r!r}")
            rects = tuple(make_rect(q) if isinstance(q, (list, tuple)) else make_rect([q])
                          for q in get_list(r, "rects", w))
            rooms.append(Room(get_int(r, "floor", w), rects, get_str(r, "kind", w, "room"), get_str(r, "name", w, "")))
        for i, q in enumerate(get_list(d, "doors", "floor plan", [])):
            w = f"doors[{i}]"
            if not isinstance(q, dict):
                raise ValueError(f"{w} must be a dict, got {q!r}")
            joined = get_list(q, "rooms", w, [-1, -1])
            doors.append(Door(get_int(q, "floor", w), get_number(q, "x", w), get_number(q, "y", w),
                              get_number(q, "width", w), get_str(q, "normal", w), tuple(joined)))
        for i, q in enumerate(get_list(d, "ramps", "floor plan", [])):
            if not isinstance(q, dict):
                raise ValueError(f"ramps[{i}] must be a dict, got {q!r}")
            w = f"ramps[{i}]"
            ramps.append(Ramp(make_rect(get_list(q, "rect", w)), get_str(q, "axis", w), get_int(q, "ascent", w),
                              get_int(q, "floor_low", w), get_int(q, "floor_high", w),
                              tuple(get_list(q, "rooms", w, [-1, -1]))))
        walls = d.get("walls")
        if walls is not None:
            walls = tuple(tuple(v) if isinstance(v, (list, tuple)) else v for v in get_list(d, "walls", "floor plan"))
        seed, tier = d.get("seed"), d.get("tier")
        return cls(rooms=tuple(rooms), doors=tuple(doors), ramps=tuple(ramps),
                   num_floors=get_int(d, "num_floors", "floor plan", 1),
                   floor_height=get_number(d, "floor_height", "floor plan", 2.4),
                   wall_thickness=get_number(d, "wall_thickness", "floor plan", 0.1),
                   slab_thickness=get_number(d, "slab_thickness", "floor plan", 0.2), walls=walls, tier=tier, seed=seed)

    def save(self, path: str | Path) -> None:
        """Write the plan as JSON (atomically: temp file, then rename)."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> FloorPlan:
        """The plan saved at ``path``; ValueError naming the file if it cannot be read, is not JSON or not a plan."""
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: cannot read the floor plan ({e})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: malformed JSON ({e})") from None
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    # ------------------------------------------------------------------ queries
    @property
    def num_rooms(self) -> int:
        """Number of regions of kind "room" (corridors and stairwells not counted)."""
        return sum(r.kind == "room" for r in self.rooms)

    def rooms_per_floor(self) -> list[int]:
        """Rooms of kind "room" on each floor."""
        return [sum(r.kind == "room" and r.floor == f for r in self.rooms) for f in range(self.num_floors)]

    def room_indices(self, kind: str | None = "room", floor: int | None = None) -> list[int]:
        """Indices into ``rooms`` of the given kind (None: any) and floor (None: any)."""
        return [i for i, r in enumerate(self.rooms)
                if (kind is None or r.kind == kind) and (floor is None or r.floor == floor)]

    @property
    def wall_height(self) -> float:
        """Height of the walls above their floor (up to the slab of the next floor)."""
        return self.floor_height - self.slab_thickness

    def floor_z(self, floor) -> np.ndarray | float:
        """Height of the walking surface of floor(s) ``floor`` (int or int array)."""
        return np.asarray(floor) * self.floor_height if not isinstance(floor, int) else floor * self.floor_height

    def bounds(self) -> Rect:
        """(x0, y0, x1, y1) of all rooms and walls."""
        pts = [q for r in self.rooms for q in r.rects]
        pts += [w[1:] for w in self.wall_rects()]
        a = np.asarray(pts, dtype=np.float64)
        return (float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 2].max()), float(a[:, 3].max()))

    def room_at(self, x, y, floor) -> np.ndarray:
        """Index of the room containing (x, y) on ``floor``; -1 where none.

        x, y, floor: array-like, broadcast to one shape S -> int64 array of shape S.
        """
        x, y, fl = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(floor))
        out = np.full(x.shape, -1, dtype=np.int64)
        for i, r in enumerate(self.rooms):
            hit = (out < 0) & (fl == r.floor) & r.contains(x, y)
            out[hit] = i
        return out

    def room_graph(self) -> dict[int, set[int]]:
        """Adjacency of rooms through doors and ramps: index -> set of neighbour indices."""
        adj: dict[int, set[int]] = {i: set() for i in range(len(self.rooms))}
        for d in self.doors:
            a, b = d.rooms
            if a >= 0 and b >= 0:
                adj[a].add(b)
                adj[b].add(a)
        for rp in self.ramps:
            a, b = rp.rooms
            if a >= 0 and b >= 0:
                adj[a].add(b)
                adj[b].add(a)
        return adj

    def room_hops(self) -> np.ndarray:
        """(R, R) int array of door/ramp hops between rooms (-1 where unreachable)."""
        adj = self.room_graph()
        n = len(self.rooms)
        hops = np.full((n, n), -1, dtype=np.int64)
        for s in range(n):
            hops[s, s] = 0
            frontier = [s]
            while frontier:
                nxt = []
                for u in frontier:
                    for v in adj[u]:
                        if hops[s, v] < 0:
                            hops[s, v] = hops[s, u] + 1
                            nxt.append(v)
                frontier = nxt
        return hops

    def is_connected(self) -> bool:
        """Whether every room is reachable from every other through doors and ramps."""
        return bool((self.room_hops() >= 0).all())

    def doors_of(self, room: int) -> list[Door]:
        return [d for d in self.doors if room in d.rooms]

    def sample_point(self, room: int, rng: np.random.Generator, margin: float = 0.3) -> tuple[float, float]:
        """A uniformly random point of ``room`` at least ``margin`` m plus half a wall from its walls."""
        r = self.rooms[room]
        inset = margin + self.wall_thickness / 2
        rects = [(x0 + inset, y0 + inset, x1 - inset, y1 - inset) for x0, y0, x1, y1 in r.rects]
        rects = [q for q in rects if q[2] > q[0] and q[3] > q[1]]
        if not rects:
            raise ValueError(f"room {room} is too small for margin {margin} m")
        areas = np.array([(q[2] - q[0]) * (q[3] - q[1]) for q in rects])
        q = rects[int(rng.choice(len(rects), p=areas / areas.sum()))]
        return float(rng.uniform(q[0], q[2])), float(rng.uniform(q[1], q[3]))

    def surface_z(self, x, y, floor) -> np.ndarray:
        """Height of the walking surface under (x, y) for a robot on ``floor`` (ramps included).

        A robot inside a ramp footprint stands on the ramp whether ``floor`` is its
        low or its high floor. x, y, floor: array-like broadcast to S -> float64 (S).
        """
        x, y, fl = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(floor))
        z = fl * self.floor_height
        for rp in self.ramps:
            on = rp.contains(x, y) & ((fl == rp.floor_low) | (fl == rp.floor_high))
            zr = (rp.floor_low + rp.progress(x, y) * (rp.floor_high - rp.floor_low)) * self.floor_height
            z = np.where(on, zr, z)
        return z

    # ------------------------------------------------------------------ geometry
    # ------------------------------------------------------------------ geometry (see geometry.py)
    def wall_rects(self) -> list[tuple[int, float, float, float, float]]:
        """Wall footprints (floor, x0, y0, x1, y1), merged along each wall line, doors cut out."""
        if "wall_rects" not in self._cache:
            self._cache["wall_rects"] = (list(self.walls) if self.walls is not None
                                         else walls_from_rooms(self.rooms, self.doors, self.wall_thickness))
        return self._cache["wall_rects"]

    def wall_boxes(self, floor: int | None = None) -> np.ndarray:
        """(M, 6) float64 wall boxes [x0, y0, z0, x1, y1, z1]; walls above floor 0 start at the slab underside."""
        return geometry.wall_boxes(self, floor)

    def floor_boxes(self) -> np.ndarray:
        """(M, 6) float64 floor-slab boxes [x0, y0, z0, x1, y1, z1] under every room but the upper stairwells."""
        return geometry.floor_boxes(self)

    def ramp_vertices(self, i: int) -> np.ndarray:
        """(6, 3) float64 vertices of ramp ``i`` as a solid wedge (convex), from the low floor to the high one."""
        return geometry.ramp_vertices(self, i)

    def mesh_parts(self) -> dict:
        """{"walls": trimesh, "floors": trimesh, "ramps": [trimesh, ...]} in world coordinates."""
        return geometry.mesh_parts(self)

    def mesh(self):
        """One trimesh.Trimesh of walls, floor slabs and ramps (world coordinates, metres)."""
        import trimesh

        p = self.mesh_parts()
        parts = [m for m in [p["walls"], p["floors"], *p["ramps"]] if len(m.faces)]
        return trimesh.util.concatenate(parts)

    def cell_classes(self, cell_size: float, origin: tuple[float, float], shape: tuple[int, int]) -> np.ndarray:
        """(F, H, W) uint8 :class:`CellClass` of the cells of a grid (cell (i, j) centred at
        origin + ((j + 0.5), (i + 0.5)) * cell_size). A cell takes the class of the geometry
        under its centre; walls win over rooms."""
        return geometry.cell_classes(self, check_size("cell_size", cell_size), origin, shape)


@lru_cache(maxsize=4096)  # plans are immutable: envs that reset to a seen layout share it
def _generated(tier: str, seed: int) -> FloorPlan:
    return FloorPlan(**generate_layout(tier, seed), tier=tier, seed=seed)
