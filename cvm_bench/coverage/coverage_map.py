"""The coverage map of one plan (paper eq. 28), and rebuilding it from an episode record.

    m = CoverageMap(plan, cell_size=0.05, fov_deg=90.0, max_range=5.0)
    m.reveal(x, y, yaw, floor=0)                                 # -> newly revealed m^2 (the map's sensor)
    m.fraction, m.revealed (F, H, W) bool, m.classes (F, H, W) CellClass
    m = CoverageMap.from_record(record)                          # an episode's final map

A thin single-env view of a host coverage backend (:func:`~cvm_bench.coverage.backend.make_coverage`
without a device: the numpy reference, with its C kernels when they build).
"""

from __future__ import annotations

import numpy as np

from cvm_bench.coverage.backend import make_coverage
from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.fog import ReferenceCoverage

__all__ = ["CoverageMap", "record_trajectory"]


class CoverageMap:
    """The coverage map of one plan (paper eq. 28). See :func:`~cvm_bench.coverage.backend.make_coverage`
    for N envs.

    plan: :class:`FloorPlan`; cell_size: metres per cell; fov_deg / max_range: the sensor's defaults
    (of :meth:`reveal` and :meth:`reveal_path`); sensor_height: metres above the floor of the rays;
    native: use the C kernels when they build (the same results). ``batch``: the one-env host backend.
    """

    def __init__(self, plan: FloorPlan, cell_size: float = 0.05, fov_deg: float = 90.0, max_range: float = 5.0,
                 sensor_height: float = 0.5, native: bool = True):
        self.plan = plan
        self.batch: ReferenceCoverage = make_coverage([plan], cell_size=cell_size, fov_deg=fov_deg, max_range=max_range,
                                                      sensor_height=sensor_height, native=native)
        self.cell_size = self.batch.cell_size
        self.origin = tuple(self.batch.origins[0])
        self.shape = tuple(int(v) for v in self.batch.shapes[0])

    def reveal(self, x: float, y: float, yaw: float, fov_deg: float | None = None, max_range: float | None = None,
               floor: int = 0) -> float:
        """Reveal the floor cells seen from (x, y) heading yaw (radians) on ``floor``; returns the newly
        revealed floor area in m^2. fov_deg / max_range: None -> the map's (given at construction)."""
        if not 0 <= int(floor) < self.plan.num_floors:
            raise ValueError(f"floor {floor} is not in 0..{self.plan.num_floors - 1}")
        new = self.batch.reveal(np.array([x], float), np.array([y], float), np.array([yaw], float),
                                np.array([int(floor)]), fov_deg=fov_deg, max_range=max_range)
        return float(new[0])

    def reset(self) -> None:
        self.batch.reset()

    @property
    def classes(self) -> np.ndarray:
        """(F, H, W) uint8 :class:`CellClass` of the cells."""
        f, (h, w) = self.plan.num_floors, self.shape
        return self.batch.classes[0, :f, :h, :w]

    @property
    def revealed(self) -> np.ndarray:
        """(F, H, W) bool, True where a cell has been seen (any class)."""
        return self.batch.revealed_env(0)

    @property
    def fraction(self) -> float:
        return float(self.batch.fraction[0])

    @property
    def fraction_per_floor(self) -> list[float]:
        return [float(v) for v in self.batch.fraction_per_floor[0, : self.plan.num_floors]]

    @property
    def revealed_area_m2(self) -> float:
        return float(self.batch.revealed_area_m2[0])

    @property
    def total_area_m2(self) -> float:
        return float(self.batch.total_area_m2[0])

    @property
    def revealed_area_per_floor_m2(self) -> list[float]:
        return [float(v) for v in self.batch.revealed_area_per_floor_m2[0, : self.plan.num_floors]]

    @property
    def total_area_per_floor_m2(self) -> list[float]:
        return [float(v) for v in self.batch.total_area_per_floor_m2[0, : self.plan.num_floors]]

    def world_to_cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) int64 arrays of the cells containing points (x, y)."""
        cs = self.cell_size
        return (np.floor((np.asarray(y) - self.origin[1]) / cs).astype(np.int64),
                np.floor((np.asarray(x) - self.origin[0]) / cs).astype(np.int64))

    @classmethod
    def of_env(cls, batch: ReferenceCoverage, i: int) -> CoverageMap:
        """The map of env i of a host backend (a :class:`ReferenceCoverage` or its C form; a copy of its fog)."""
        m = cls(batch.plans[i], cell_size=batch.cell_size, fov_deg=batch.fov_deg, max_range=batch.max_range,
                sensor_height=batch.raycaster.sensor_height)
        m.batch.load_fog_state(0, batch.fog_state(i))
        return m

    def reveal_path(self, trajectory) -> float:
        """Reveal from every pose of ``trajectory`` ((T, 4) rows [x, y, yaw, floor]) with the map's
        sensor defaults; returns the newly revealed floor area in m^2."""
        t = np.asarray(trajectory, dtype=np.float64).reshape(-1, 4)
        if not len(t):
            return 0.0
        area = self.batch.reveal_poses(np.zeros(len(t), np.int64), t[:, 0], t[:, 1], t[:, 2], t[:, 3].astype(np.int64))
        return float(area[0])

    @classmethod
    def from_record(cls, record: dict, steps: int | None = None) -> CoverageMap:
        """The map of an episode record (the room-coverage env's: plan, trajectory, cell_size, fov_deg,
        max_range), rebuilt by revealing the first ``steps`` poses (None: all) of its trajectory."""
        check_record(record)
        try:
            plan = FloorPlan.from_dict(_record_field(record, "plan"))
        except ValueError as e:
            raise ValueError(f"episode record's 'plan': {e}") from None
        cov = cls(plan, cell_size=float(record.get("cell_size", 0.05)), fov_deg=float(record.get("fov_deg", 90.0)),
                  max_range=float(record.get("max_range", 5.0)))
        traj = record_trajectory(record)
        cov.reveal_path(traj if steps is None else traj[:steps])
        return cov


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)) and bool(np.isfinite(v))


def check_record(record) -> None:
    """ValueError naming the field, its value and what it must be, for an episode record (``eval/episode_XXX.json``)
    whose optional fields hold the wrong kind of value: ``cell_size``/``fov_deg``/``max_range`` (numbers > 0),
    ``start``/``goal`` ([x, y, floor] numbers or null), ``coverage``/``revealed_area_m2`` (numbers >= 0 or null),
    ``success`` (true/false or null). ``plan`` and ``trajectory`` are checked where they are read."""
    _record_field(record, "plan")
    for key in ("cell_size", "fov_deg", "max_range"):
        if key in record and not (_number(record[key]) and record[key] > 0):
            raise ValueError(f"episode record's {key!r} must be a number > 0, got {record[key]!r}")
    for key in ("start", "goal"):
        v = record.get(key)
        if v is not None and not (isinstance(v, (list, tuple)) and len(v) in (2, 3) and all(_number(x) for x in v)):
            raise ValueError(f"episode record's {key!r} must be [x, y, floor] (numbers) or null, got {v!r}")
    for key in ("coverage", "revealed_area_m2"):
        v = record.get(key)
        if v is not None and not (_number(v) and v >= 0):
            raise ValueError(f"episode record's {key!r} must be a number >= 0 or null, got {v!r}")
    if record.get("success") is not None and not isinstance(record["success"], (bool, np.bool_)):
        raise ValueError(f"episode record's 'success' must be true, false or null, got {record['success']!r}")


def record_trajectory(record: dict) -> np.ndarray:
    """(T, 4) float64 [x, y, yaw, floor] poses of an episode record's trajectory (T may be 0)."""
    traj = _record_field(record, "trajectory")
    try:
        t = np.asarray(traj if len(traj) else np.zeros((0, 4)), dtype=np.float64).reshape(-1, 4)
    except (TypeError, ValueError):
        raise ValueError("episode record's trajectory must be a list of [x, y, yaw, floor] rows") from None
    if not np.isfinite(t).all():
        raise ValueError("episode record's trajectory holds a non-finite pose")
    return t


def _record_field(record, key: str):
    if not isinstance(record, dict) or key not in record:
        have = sorted(record) if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"episode record lacks {key!r}; it has {have}")
    return record[key]

