"""The ManiSkill rover's depth and scan off the CPU against the CPU sim's open3d casts: how far apart they are.

    python benchmarks/depth_agreement.py                       # Easy, Medium, Hard; S = 128; 3 layouts x 60 poses
    python benchmarks/depth_agreement.py --tiers Hard --size 64 --poses 20 --json
    python benchmarks/depth_agreement.py --device cuda         # the device cast also on a GPU (TorchCamera there)

Depth: one CPU-sim env per layout; per pose (random rooms of every floor, 0.3 m from the walls; every third on a
ramp where the plan has one; random heading) the env's open3d depth (``RoomCoverageEnv._host_depth``: ColumnDepth
on single-floor plans, the per-pixel mesh raycast on Hard) and its device depth (``_device_depth(mm=False)``, taken
under ``emulate_accelerator()``: the GPU sim's code on the CPU). Printed per tier: the largest |difference| (m)
where both hit, the pixels where one hits and the other not, and the int16 mm observations' largest difference
and how many pixels differ. Scan: the torch coverage (the GPU sim's "auto" backend) against the open3d reference,
360 and 90 degrees, 32 rays, over the same layouts and poses. With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os

TIERS = {"Easy": ("CVM-RoomCoverage-Easy-v1", 3), "Medium": ("CVM-RoomCoverage-Medium-v1", 3),
         "Hard": ("CVM-RoomCoverage-Hard-v1", 4)}


def poses(plan, rng, count: int) -> list[tuple[float, float, float, float]]:
    """Body poses (x, y, z, yaw): random rooms of every floor and, every third, a ramp (z as the env sets it)."""
    from cvm_bench.tasks.rover_sensing import probe_poses

    return probe_poses(plan, rng, count, margin=0.3)


def tier_row(tier: str, size: int, count: int, device: str | None) -> dict:
    import gymnasium as gym
    import numpy as np
    import torch

    import cvm_bench.tasks.room_coverage  # noqa: F401
    from cvm_bench.coverage.backend import make_coverage
    from cvm_bench.devices import emulate_accelerator
    from cvm_bench.sim.camera import TorchCamera
    from cvm_bench.tasks.rover import CAMERA_HEIGHT, Rover
    from cvm_bench.tasks.rover_sensing import CAMERA_FORWARD

    task, layouts = TIERS[tier]
    r = {"tier": tier, "S": size, "poses": 0, "pixels": 0, "max_abs_m": 0.0, "mask_diff": 0, "mm_max": 0,
         "mm_diff_pixels": 0, "scan_max_abs_m": 0.0, "ramp_poses": 0, "upper_floor_poses": 0}
    if device:
        r["cuda_max_abs_m"], r["cuda_mask_diff"] = 0.0, 0
    for seed in range(layouts):
        env = gym.make(task, num_envs=1, sim_backend="cpu", obs_mode="depth", image_size=size, layout_seed=seed)
        u = env.unwrapped
        env.reset(seed=0)
        plan = u.plans[0]
        ref_cov = make_coverage([plan], device=None)
        with emulate_accelerator():
            dev_cov = make_coverage([plan], device="cpu")
        gpu = TorchCamera([plan], image_size=size, hfov_deg=Rover.camera_fov_deg, depth_far=u.depth_far,
                          device=device) if device else None
        for pose in poses(plan, np.random.default_rng(seed), count):
            u.agent.set_base_pose(torch.tensor([pose], dtype=torch.float32))
            ref, ref_mm = u._host_depth(), u._raycast_depth()[..., 0].numpy().astype(np.int64)
            with emulate_accelerator():
                d, mm = u._device_depth(mm=False).numpy(), u._raycast_depth()[..., 0].numpy().astype(np.int64)
            both = (ref > 0) & (d > 0)
            r["poses"] += 1
            r["pixels"] += ref.size
            r["max_abs_m"] = max(r["max_abs_m"], float(np.abs(d - ref)[both].max(initial=0.0)))
            r["mask_diff"] += int(((ref > 0) != (d > 0)).sum())
            r["mm_max"] = max(r["mm_max"], int(np.abs(mm - ref_mm).max()))
            r["mm_diff_pixels"] += int((mm != ref_mm).sum())
            r["ramp_poses"] += any(p.rect[0] < pose[0] < p.rect[2] and p.rect[1] < pose[1] < p.rect[3]
                                   for p in plan.ramps)
            r["upper_floor_poses"] += pose[2] > plan.floor_height / 2 + 0.5
            if gpu is not None:
                p = u.agent.base_pose()
                x = p[:, 0] + CAMERA_FORWARD * torch.cos(p[:, 3])
                y = p[:, 1] + CAMERA_FORWARD * torch.sin(p[:, 3])
                g = gpu.depth(*(t.to(device) for t in (x, y, p[:, 2] + CAMERA_HEIGHT, p[:, 3]))).cpu().numpy()
                hit = (ref > 0) & (g > 0)
                r["cuda_max_abs_m"] = max(r["cuda_max_abs_m"], float(np.abs(g - ref)[hit].max(initial=0.0)))
                r["cuda_mask_diff"] += int(((ref > 0) != (g > 0)).sum())
            floor = min(round(pose[2] / plan.floor_height), plan.num_floors - 1)
            for fov in (360.0, 90.0):
                a = ref_cov.scan([pose[0]], [pose[1]], [pose[3]], [floor], num_rays=32, fov_deg=fov, max_range=5.0)
                t = [torch.tensor([v], dtype=torch.float64) for v in (pose[0], pose[1], pose[3], floor)]
                with emulate_accelerator():
                    b = dev_cov.scan(*t, num_rays=32, fov_deg=fov, max_range=5.0)
                r["scan_max_abs_m"] = max(r["scan_max_abs_m"], float(np.abs(b.numpy() - a).max()))
        env.close()
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiers", default="Easy,Medium,Hard")
    ap.add_argument("--size", type=int, default=128, help="image_size S")
    ap.add_argument("--poses", type=int, default=60, help="poses per layout")
    ap.add_argument("--device", default=None, help="also cast with TorchCamera on this device (e.g. cuda)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    rows = [tier_row(t.strip(), a.size, a.poses, a.device) for t in a.tiers.split(",")]
    for r in rows:
        extra = (f", on {a.device}: max {r['cuda_max_abs_m']:.2g} m, {r['cuda_mask_diff']} mask"
                 if a.device else "")
        print(f"{r['tier']:<7} S={r['S']} {r['poses']} poses ({r['ramp_poses']} on a ramp, {r['upper_floor_poses']} "
              f"upper floor): depth max |diff| {r['max_abs_m']:.2g} m, {r['mask_diff']} of {r['pixels']} pixels hit "
              f"on one side only; mm max {r['mm_max']}, {r['mm_diff_pixels']} pixels differ; scan max |diff| "
              f"{r['scan_max_abs_m']:.2g} m{extra}", flush=True)
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
