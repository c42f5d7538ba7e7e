"""Room coverage's visual obs modes hold only what the rover senses (issue: egocentric sensing).

Real CPU sim and real raycasts: the goal detection is checked against geometry worked out by hand
(a two-room plan with a door), and the visual-mode observations against goal moves out of view.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.utils import common

import cvm_bench.tasks.room_coverage  # noqa: F401  (registers the ids)
from cvm_bench.coverage import FloorPlan

TASK = "CVM-RoomCoverage-Easy-v1"
CAM = 0.17  # camera ahead of the body centre (rover.urdf)
# two 4 m x 4 m rooms side by side; the door in the shared wall x = 4 is centred at y = 2, 0.9 m wide
TWO_ROOMS = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4)])


def _make(obs_mode, **kw):
    kw.setdefault("floor_plan", TWO_ROOMS)
    return gym.make(TASK, num_envs=1, sim_backend="cpu", obs_mode=obs_mode, max_episode_steps=50, **kw)


def _put(env, x, y, yaw):
    u = env.unwrapped
    u.agent.set_base_pose(torch.tensor([[x, y, 0.0, yaw]], dtype=torch.float32))
    u.set_state_dict(u.get_state_dict())  # refresh pose, scan and goal detection from the sim


def _goal(env, x, y):
    env.unwrapped.set_goal(torch.tensor([[x, y, 0.0]]))


def _flat(obs) -> torch.Tensor:
    return torch.cat([v.float().reshape(-1) for v in common.flatten_dict_keys(obs).values()])


def test_plan_has_the_door_the_geometry_assumes():
    (door,) = TWO_ROOMS.doors
    assert (door.normal, door.x, door.y, door.width) == ("x", 4.0, 2.0, 0.9)


def test_visual_modes_hold_only_sensed_quantities():
    env = _make("depth", image_size=16)
    try:
        u = env.unwrapped
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"agent", "extra", "sensor_param", "sensor_data"}
        assert set(obs["agent"]) == {"velocity"} and obs["agent"]["velocity"].shape == (1, 4)
        assert set(obs["extra"]) == {"scan", "goal_seen", "goal"}
        assert obs["extra"]["scan"].shape == (1, u.scan_rays) and obs["extra"]["goal"].shape == (1, 2)
        assert set(obs["sensor_param"]["rover_camera"]) == {"intrinsic_cv"}  # no extrinsics: no global pose
        assert set(obs["sensor_data"]["rover_camera"]) == {"depth"}
        # the scan covers the camera's 90 degrees only: from (1, 2) facing east every ray ends on the
        # east wall face (x = 3.95) or, through the door, further; none looks back at the west wall
        _put(env, 1.0, 2.0, 0.0)
        scan = u.get_obs()["extra"]["scan"][0] * u.max_range
        assert float(scan.min()) >= 2.0
    finally:
        env.close()
    env = _make("state")
    try:  # the privileged variant keeps pose, goal vector and the 360-degree scan
        obs = env.unwrapped.get_obs(unflattened=True)
        assert {"pose", "velocity"} <= set(obs["agent"]) and {"goal", "floor", "scan"} <= set(obs["extra"])
    finally:
        env.close()


def test_goal_detection_fov_range_and_walls():
    env = _make("depth", image_size=16)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        _put(env, 1.0, 2.0, 0.0)  # facing east, camera at (1.17, 2)

        def detect():
            e = u.get_obs()["extra"]
            return float(e["goal_seen"][0, 0]), e["goal"][0].tolist()

        _goal(env, 3.0, 2.5)  # ahead, left of the axis
        seen, (bearing, dist) = detect()
        assert seen == 1.0
        assert bearing == pytest.approx(math.atan2(0.5, 3.0 - 1.0 - CAM), abs=1e-4)
        assert dist == pytest.approx(math.hypot(3.0 - 1.0 - CAM, 0.5), abs=1e-4)
        _goal(env, 6.0, 2.0)  # in the next room, through the door, 4.83 m away
        assert detect()[0] == 1.0
        _goal(env, 6.0, 1.0)  # in the next room behind the wall (the ray crosses x = 4 at y = 1.41)
        assert detect() == (0.0, [0.0, 0.0])
        _goal(env, 1.5, 3.5)  # in the room but 71 degrees to the left: outside the 90-degree FOV
        assert detect() == (0.0, [0.0, 0.0])
        _put(env, 0.5, 2.0, 0.0)
        _goal(env, 7.5, 2.0)  # straight through the door but 6.8 m away: beyond max_range (5 m)
        assert detect() == (0.0, [0.0, 0.0])
        _goal(env, 5.5, 2.0)
        assert detect()[0] == 1.0
    finally:
        env.close()


@pytest.mark.parametrize("obs_mode", ["depth", "rgbd"])
def test_moving_an_unseen_goal_changes_nothing(obs_mode):
    env = _make(obs_mode, image_size=16)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        got = []
        for gx, gy in ((0.5, 0.5), (0.5, 3.5), (6.0, 1.0), (3.0, 2.5)):  # behind, behind, hidden, in view
            _put(env, 1.0, 2.0, 0.0)
            _goal(env, gx, gy)
            obs, *_ = env.step(np.array([3]))  # the same turn from the same pose
            got.append((_flat(obs), u._goal.clone()))
        assert torch.equal(got[0][0], got[1][0]) and torch.equal(got[0][0], got[2][0])
        assert not torch.equal(got[0][0], got[3][0])  # the goal came into view: the detection changed
        assert not torch.equal(got[0][1], got[1][1])  # (the goal really moved)
        if obs_mode == "rgbd":  # the goal post is a red marker in the camera image
            rgb = obs["sensor_data"]["rover_camera"]["rgb"][0].int()
            red = (rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
            assert int(red.sum()) >= 2
            _put(env, 1.0, 2.0, 0.0)
            _goal(env, 0.5, 0.5)
            obs, *_ = env.step(np.array([3]))
            rgb = obs["sensor_data"]["rover_camera"]["rgb"][0].int()
            assert int(((rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)).sum()) == 0
    finally:
        env.close()


def test_column_depth_matches_the_full_mesh_raycast():
    """The depth image by columns (single floor, no ramps) against one open3d ray per pixel."""
    from cvm_bench.tasks.rover import CAMERA_HEIGHT

    for task, seed in (("CVM-RoomCoverage-Easy-v1", 1), ("CVM-RoomCoverage-Medium-v1", 2)):
        env = gym.make(task, num_envs=1, sim_backend="cpu", obs_mode="depth", layout_seed=seed, image_size=32)
        try:
            u = env.unwrapped
            env.reset(seed=0)
            assert u._column_depth.exact
            rng = np.random.default_rng(seed)
            pts = u._spawn.pts[0][u._spawn.valid[0]].reshape(-1, 2).numpy()
            off = total = sky = 0
            for _ in range(150):  # random poses near the rooms' spawn points, any heading
                x, y = pts[rng.integers(len(pts))] + rng.normal(0.0, 0.3, 2)
                pose = [torch.tensor([v], dtype=torch.float32) for v in (x, y, CAMERA_HEIGHT, rng.uniform(-3.14, 3.14))]
                fast = u._column_depth(u._coverage.raycaster, *pose)
                ref = np.asarray(u._coverage.raycaster.depth_image(*pose, width=32, height=32, hfov_deg=90.0,
                                                                   max_range=u.depth_far))
                off += int((np.abs(fast - ref) > 0.005).sum())
                total += ref.size
                sky += int((ref == 0).sum())
            assert off / total <= 0.005, off / total
            assert 0.01 < sky / total < 0.5  # over the wall tops: nothing (0), as the reference
        finally:
            env.close()
    env = gym.make("CVM-RoomCoverage-Hard-v1", num_envs=1, sim_backend="cpu", obs_mode="depth", layout_seed=3,
                   image_size=16)
    try:  # two floors and a ramp: one ray per pixel
        assert not env.unwrapped._column_depth.exact
    finally:
        env.close()
