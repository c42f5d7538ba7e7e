"""The ManiSkill rover's egocentric depth off the CPU (RoomCoverageEnv._device_depth: TorchCamera on the env device)
against the CPU sim's open3d casts (``_host_depth``: ColumnDepth on single-floor plans, the per-pixel mesh raycast
on Hard), and the forward scan of the torch coverage against the open3d one.

The device path is what a GPU sim runs; ``emulate_accelerator()`` makes the CPU sim take it, so both paths run here
on the same env and the same poses. Measured (benchmarks/depth_agreement.py, S = 128, 60 poses per layout): max
|difference| where both hit 1.4e-6 m (Easy), 1.9e-6 m (Medium), 1.2e-5 m (Hard), the same hit/no-hit pixels; the
scan within 1 float32 ulp (9.5e-7 m). The bound asserted is 1 mm; the int16 mm images then differ by at most 1 mm,
only where a depth sits within those micrometres of a half millimetre.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import cvm_bench.tasks.room_coverage  # noqa: F401  (registers the ids)
from cvm_bench.coverage.backend import make_coverage
from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.devices import emulate_accelerator
from cvm_bench.tasks.rover_sensing import probe_poses

S = 64
TIERS = {"Easy": ("CVM-RoomCoverage-Easy-v1", "1F6R-easy"), "Medium": ("CVM-RoomCoverage-Medium-v1", "1F9R-medium"),
         "Hard": ("CVM-RoomCoverage-Hard-v1", "2F18R-hard")}


def rover_poses(plan: FloorPlan, rng, count: int) -> list[tuple[float, float, float, float]]:
    """Body poses in random rooms of every floor (0.25 m from the walls) and, every third, on a ramp."""
    return probe_poses(plan, rng, count, margin=0.25)


@pytest.mark.parametrize("tier", list(TIERS))
def test_the_device_depth_is_within_1mm_of_the_open3d_depth(tier):
    env = gym.make(TIERS[tier][0], num_envs=1, sim_backend="cpu", obs_mode="depth", image_size=S, layout_seed=1)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        plan = u.plans[0]
        assert u._column_depth.exact == (tier != "Hard")  # Hard: the per-pixel cast on both sides
        assert u._depth_camera is None  # the CPU sim's reset and obs never built the torch camera
        worst, zs, ramps, hit = 0.0, [], 0, 0.0
        for pose in rover_poses(plan, np.random.default_rng(5), 15):
            u.agent.set_base_pose(torch.tensor([pose], dtype=torch.float32))
            ref, ref_mm = u._host_depth(), u._raycast_depth()  # the CPU sim's open3d path
            with emulate_accelerator():  # the GPU sim's path, on the same env and pose
                d, mm = u._device_depth(mm=False), u._raycast_depth()
            d = d.numpy()
            assert d.shape == ref.shape == (1, S, S) and d.dtype == np.float32
            assert mm.shape == ref_mm.shape == (1, S, S, 1) and mm.dtype == torch.int16
            np.testing.assert_array_equal(d > 0, ref > 0)  # the same pixels see something within depth_far
            both = ref > 0
            worst = max(worst, float(np.abs(d - ref)[both].max(initial=0.0)))
            assert np.array_equal(mm[..., 0].numpy(), np.rint(d * 1000.0).astype(np.int16))
            assert int((mm.int() - ref_mm.int()).abs().max()) <= 1  # rounding of micrometre differences
            hit += both.mean() / 15
            zs.append(pose[2])
            ramps += any(r.rect[0] < pose[0] < r.rect[2] and r.rect[1] < pose[1] < r.rect[3] for r in plan.ramps)
        assert worst <= 1e-3, worst
        assert 0.3 < hit < 0.97, hit  # real pictures: walls and floors, and sky over the walls or beyond depth_far
        if tier == "Hard":  # poses on the ramp and on the upper floor were among them
            assert ramps >= 4 and sum(z > 2.0 for z in zs) >= 2, (ramps, zs)
    finally:
        env.close()


@pytest.mark.parametrize("tier", list(TIERS))
def test_the_device_scan_is_within_1mm_of_the_open3d_scan(tier):
    """The torch coverage (the GPU sim's "auto" backend, built as there) against the open3d reference: the scan
    of the state modes (360 degrees) and of the egocentric ones (the camera's 90), alone and with the reveal."""
    plans = [FloorPlan.generate(TIERS[tier][1], s) for s in range(6)]
    ref = make_coverage(plans, device=None)
    with emulate_accelerator():
        dev = make_coverage(plans, device="cpu")
    rng = np.random.default_rng(2)
    for _ in range(4):
        poses = np.array([rover_poses(p, rng, 1)[0] for p in plans])  # (N, 4) x, y, z, yaw
        floor = np.array([min(round(z / p.floor_height), p.num_floors - 1) for z, p in zip(poses[:, 2], plans)])
        x, y, yaw = poses[:, 0], poses[:, 1], poses[:, 3]
        for fov in (360.0, 90.0):
            a = ref.scan(x, y, yaw, floor, num_rays=32, fov_deg=fov, max_range=5.0)
            _, a2 = ref.reveal_and_scan(x, y, yaw, floor, num_rays=32, scan_fov_deg=fov, scan_max_range=5.0)
            t = [torch.as_tensor(v) for v in (x, y, yaw, floor)]
            with emulate_accelerator():
                b = dev.scan(*t, num_rays=32, fov_deg=fov, max_range=5.0)
                _, b2 = dev.reveal_and_scan(*t, num_rays=32, scan_fov_deg=fov, scan_max_range=5.0)
            assert np.abs(b.numpy() - a).max() <= 1e-3 and np.abs(b2.numpy() - a2).max() <= 1e-3
            assert (a < 5.0).any()


@pytest.mark.gpu
def test_on_the_gpu_sim_the_depth_is_cast_on_the_device():
    from cvm_bench.coverage.raycast import PlanRaycaster
    from cvm_bench.tasks.rover import CAMERA_HEIGHT
    from cvm_bench.tasks.rover_sensing import CAMERA_FORWARD

    env = gym.make(TIERS["Hard"][0], num_envs=4, sim_backend="physx_cuda", obs_mode="depth", image_size=S)
    try:
        u = env.unwrapped
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(env.action_space.sample())
        depth = obs["sensor_data"]["rover_camera"]["depth"]
        assert depth.device.type == "cuda" and depth.dtype == torch.int16 and u._depth_camera is not None
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")  # any host sync in the cast raises
        try:
            d = u._device_depth(mm=False)
        finally:
            torch.cuda.set_sync_debug_mode("default")
        p = u.agent.base_pose().cpu().double().numpy()
        x, y = p[:, 0] + CAMERA_FORWARD * np.cos(p[:, 3]), p[:, 1] + CAMERA_FORWARD * np.sin(p[:, 3])
        d = d.cpu().numpy()
        for i, plan in enumerate(u.plans):  # one scene per env: no float32 z-stacking in the reference
            ref = PlanRaycaster([plan]).depth_image(x[i:i + 1], y[i:i + 1], p[i:i + 1, 2] + CAMERA_HEIGHT,
                                                    p[i:i + 1, 3], width=S, height=S, max_range=u.depth_far)[0]
            both = (ref > 0) & (d[i] > 0)
            assert ((ref > 0) != (d[i] > 0)).sum() <= 2 and np.abs(d[i] - ref)[both].max() <= 1e-3
    finally:
        env.close()
