"""The coverage backends' one interface (:class:`Coverage`) and the one place that picks a backend
(:func:`make_coverage`).

    cov = make_coverage(plans, cell_size=0.05, fov_deg=90.0, max_range=5.0)            # host: numpy
    cov = make_coverage(plans, device="cuda")                                          # torch, on the GPU
    new_area, scan = cov.reveal_and_scan(x, y, yaw, floor, num_rays=32)
    cov.fraction, cov.revealed_area_m2, cov.fog, cov.classes

Three implementations, the same fog of war (paper eq. 28):

- :class:`~cvm_bench.coverage.fog.ReferenceCoverage`: numpy and open3d on the host, the test oracle;
- :class:`~cvm_bench.coverage.fog.NativeCoverage`: the reference with its per-cell loops in C (the
  same results bit for bit), what ``device=None`` gives when the kernels build;
- :class:`~cvm_bench.coverage.fog_torch.TorchCoverage`: torch on a device (no host sync per step on
  CUDA; the same cells as the reference up to float32 rounding at cell edges).

``cov.device`` says which side a caller is on: None for the host backends (their state and
metrics are numpy arrays; inputs may be numpy or torch, outputs follow ``x``), a
``torch.device`` for the torch path (tensors on that device in and out).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, Union, runtime_checkable

import numpy as np

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.fog import NativeCoverage, ReferenceCoverage, check_sensor
from cvm_bench.coverage.geometry import check_size
from cvm_bench.coverage.native import load as load_native
from cvm_bench.coverage.raycast import PlanRaycaster

if TYPE_CHECKING:
    import torch

__all__ = ["Array", "Coverage", "make_coverage"]

Array = Union[np.ndarray, "torch.Tensor"]
"""numpy on the host backends (``device is None``), a tensor on ``device`` for the torch path."""


@runtime_checkable
class Coverage(Protocol):
    """What every coverage backend offers: N fog-of-war maps, one plan per env, updated for all envs per call.

    Shapes: N envs, F = the most floors of any plan, H x W = the largest grid (cells); env i uses
    floors below ``num_floors[i]`` and rows/cols below ``shapes[i]``, from ``origins[i]``. Arrays
    are :data:`Array`: numpy when ``device`` is None, tensors on ``device`` otherwise (the host
    metadata ``origins``, ``shapes``, ``num_floors`` is numpy on every backend). Poses: x, y (N,)
    metres, yaw (N,) radians (0 = +x, counter-clockwise), floor (N,) int (None: all 0). Metrics
    are float64 numpy on the host backends, float32 tensors on the torch path.
    """

    @property
    def device(self) -> torch.device | None:
        """None: host (numpy) state; else the torch device the state lives on."""

    @property
    def plans(self) -> list[FloorPlan]: ...

    @property
    def num_envs(self) -> int: ...

    @property
    def cell_size(self) -> float:
        """Metres per map cell."""

    @property
    def fov_deg(self) -> float:
        """The sensor's default horizontal field of view, degrees."""

    @property
    def max_range(self) -> float:
        """The sensor's default range, metres (also the default scan clip)."""

    @property
    def cell_area_m2(self) -> float: ...

    @property
    def origins(self) -> np.ndarray:
        """(N, 2) float64 world x, y of each grid's corner."""

    @property
    def shapes(self) -> np.ndarray:
        """(N, 2) int64 each grid's (H_i, W_i)."""

    @property
    def num_floors(self) -> np.ndarray:
        """(N,) int64."""

    @property
    def classes(self) -> Array:
        """(N, F, H, W) uint8 :class:`~cvm_bench.coverage.parts.CellClass` (0-padded past each plan)."""

    @property
    def floor_mask(self) -> Array:
        """(N, F, H, W) bool cells of class FLOOR (what coverage counts)."""

    @property
    def fog(self) -> Array:
        """(N, F, H, W) uint8: 2 unseen floor, 1 unseen stairwell, 0 seen or nothing to see (do not write)."""

    @property
    def revealed(self) -> Array:
        """(N, F, H, W) bool floor and stairwell cells seen so far."""

    @property
    def unseen(self) -> Array:
        """(N, F, H, W) bool floor and stairwell cells not seen yet."""

    @property
    def revealed_cells(self) -> Array:
        """(N, F) int64 floor cells seen, per floor."""

    @property
    def total_cells(self) -> Array:
        """(N, F) int64 floor cells, per floor."""

    @property
    def raycaster(self) -> PlanRaycaster:
        """The host open3d raycaster of the plans (depth images)."""

    def reset(self, env_idx=None) -> None:
        """Clear the maps of envs ``env_idx`` ((k,) ints, (N,) bool mask, or None: all)."""

    def set_plans(self, plans: Sequence[FloorPlan], env_idx=None) -> None:
        """New plans for envs ``env_idx`` (None: all, then len(plans) == N); their maps are cleared."""

    def reveal(self, x, y, yaw, floor=None, fov_deg: float | None = None, max_range: float | None = None):
        """Reveal what each env's sensor sees -> (N,) float32 newly revealed floor m^2."""

    def reveal_and_scan(self, x, y, yaw, floor=None, num_rays: int = 32, scan_fov_deg: float = 360.0,
                        scan_max_range: float | None = None):
        """:meth:`reveal` and a depth scan in one wall cast -> (new_area (N,) float32 m^2,
        scan (N, num_rays) float32 metres clipped to scan_max_range, default max_range)."""

    def scan(self, x, y, yaw, floor=None, num_rays: int = 32, fov_deg: float = 360.0,
             max_range: float | None = None):
        """(N, num_rays) float32 horizontal wall distances, clipped to max_range."""

    def goal_visible(self, gx, gy, gfloor, x, y, yaw, floor=None, fov_deg: float | None = None,
                     max_range: float | None = None):
        """Whether env i's sensor sees point (gx, gy) on floor gfloor -> (visible (N,) bool, bearing (N,)
        float32 radians from the heading, distance (N,) float32 metres)."""

    @property
    def fraction(self) -> Array:
        """(N,) coverage in [0, 1] over all floors (eq. 28)."""

    @property
    def fraction_per_floor(self) -> Array:
        """(N, F); NaN for floors a plan does not have."""

    @property
    def revealed_area_m2(self) -> Array:
        """(N,) revealed floor area."""

    @property
    def total_area_m2(self) -> Array:
        """(N,) floor area."""

    @property
    def revealed_area_per_floor_m2(self) -> Array: ...

    @property
    def total_area_per_floor_m2(self) -> Array: ...


def make_coverage(plans: Sequence[FloorPlan], cell_size: float = 0.05, fov_deg: float = 90.0,
                  max_range: float = 5.0, sensor_height: float = 0.5, device=None, native: bool = True,
                  compile: bool = False, dense: bool | None = None) -> Coverage:
    """N coverage maps, one per plan, on the backend ``device`` and ``native`` pick.

    plans: N :class:`FloorPlan`. cell_size: metres per cell; fov_deg, max_range: the sensor's defaults
    (Habitat's fog of war: 90 deg, 5 m); sensor_height: metres above the floor of the rays.

    device None: the host reference, numpy arrays: :class:`~cvm_bench.coverage.fog.NativeCoverage` when
    ``native`` and the C kernels build (a warning says why they do not, once), else
    :class:`~cvm_bench.coverage.fog.ReferenceCoverage`. A device (``"cpu"``, ``"cuda"``, a
    ``torch.device``): :class:`~cvm_bench.coverage.fog_torch.TorchCoverage` there, with the C kernels on
    the CPU when ``native``; ``compile``: ``torch.compile`` its cast where the kernels do not run;
    ``dense``: pad every bearing bin to its longest cell list (default: off the CPU). Bad arguments
    raise ValueError on every backend alike.
    """
    cell_size = check_size("cell_size", cell_size)
    check_sensor(fov_deg, max_range)
    plans = list(plans)
    PlanRaycaster.check_plans(plans, sensor_height)
    kw = dict(cell_size=cell_size, fov_deg=float(fov_deg), max_range=float(max_range), sensor_height=sensor_height)
    if device is None:
        if compile or dense is not None:
            raise ValueError("compile and dense are options of the torch path: give a device")
        kernels = load_native() if native else None
        return ReferenceCoverage(plans, **kw) if kernels is None else NativeCoverage(plans, **kw, kernels=kernels)
    from cvm_bench.coverage.fog_torch import TorchCoverage  # torch only for the torch path

    return TorchCoverage(plans, **kw, device=device, dense=dense, compile=compile, native=native)
