"""Floor plans, raycast coverage maps and their images (paper eq. 28).

    from cvm_bench.coverage import FloorPlan, CoverageMap
    plan = FloorPlan.generate("1F6R-easy", seed=0)
    cov = CoverageMap(plan, cell_size=0.05, fov_deg=90.0, max_range=5.0)
    cov.reveal(x, y, yaw, floor=0)                                  # -> newly revealed m^2
    cov.fraction, cov.revealed_area_m2, cov.total_area_m2
    maps = make_coverage(plans, device=None)                        # N envs: the host reference (+ C)
    maps = make_coverage(plans, device="cuda")                      # N envs: the torch path
"""

from cvm_bench.coverage.backend import Coverage, make_coverage
from cvm_bench.coverage.coverage_map import CoverageMap
from cvm_bench.coverage.floorplan import TIERS, CellClass, Door, FloorPlan, Ramp, Room, TierSpec
from cvm_bench.coverage.fog import BatchedCoverage, NativeCoverage, ReferenceCoverage, grid_frame
from cvm_bench.coverage.pictures import coverage_image, episode_gif, episode_image
from cvm_bench.coverage.raycast import PlanRaycaster
from cvm_bench.coverage.render import save_png

__all__ = ["TIERS", "BatchedCoverage", "CellClass", "Coverage", "CoverageMap", "Door", "FloorPlan", "NativeCoverage",
           "PlanRaycaster", "Ramp", "ReferenceCoverage", "Room", "TierSpec", "coverage_image", "episode_gif",
           "episode_image", "grid_frame", "make_coverage", "save_png"]
