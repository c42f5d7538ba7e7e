"""Room-coverage tasks, the cvm_rover robot and the explorer solver (real PhysX CPU rollouts)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SimConfig

import cvm_bench.tasks.rover as rover

RAMP_DEG = 15.0
RAMP_LEN = 3.0


@register_env("CVMTest-RoverTestbed-v0", max_episode_steps=1000)
class RoverTestbed(BaseEnv):
    """A 4 m x 4 m walled room (wall boxes 0.1 m thick) with a 15-degree ramp onto a raised slab."""

    SUPPORTED_ROBOTS = ["cvm_rover"]
    SUPPORTED_REWARD_MODES = ["none"]

    def __init__(self, *args, robot_uids="cvm_rover", **kwargs):
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=10)

    def _load_agent(self, options):
        super()._load_agent(options, sapien.Pose())

    def _box(self, name, half, pos, quat=(1, 0, 0, 0)):
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=half)
        b.add_box_visual(half_size=half)
        b.initial_pose = sapien.Pose(pos, quat)
        return b.build_static(name)

    def _load_scene(self, options):
        self._box("wall_px", [0.05, 2.1, 0.5], [2.05, 0, 0.5])
        self._box("wall_nx", [0.05, 2.1, 0.5], [-2.05, 0, 0.5])
        self._box("wall_py", [2.1, 0.05, 0.5], [0, 2.05, 0.5])
        self._box("wall_ny", [2.1, 0.05, 0.5], [0, -2.05, 0.5])
        ang, th = math.radians(RAMP_DEG), 0.1
        self.ramp_rise = RAMP_LEN * math.sin(ang)
        self.ramp_y = -1.4
        quat = [math.cos(-ang / 2), 0, math.sin(-ang / 2), 0]  # slope rises along +x
        self._box("ramp", [RAMP_LEN / 2, 0.4, th / 2],
                  [th / 2 * math.sin(ang), self.ramp_y, self.ramp_rise / 2 - th / 2 * math.cos(ang)], quat)
        top_x = RAMP_LEN / 2 * math.cos(ang)
        self._box("slab", [1.0, 0.4, 0.05], [top_x + 1.0, self.ramp_y, self.ramp_rise - 0.05])

    def _initialize_episode(self, env_idx, options):
        self.agent.set_base_pose(torch.zeros(len(env_idx), 4))


def _drive(env, action, steps):
    poses = []
    for _ in range(steps):
        env.step(action)
        poses.append(env.unwrapped.agent.base_pose()[0].clone())
    return torch.stack(poses)


@pytest.fixture(scope="module")
def testbed():
    env = gym.make("CVMTest-RoverTestbed-v0", obs_mode="state", control_mode="se2_vel")
    env.reset(seed=0)
    yield env
    env.close()


def test_rover_full_speed_stops_at_wall(testbed):
    testbed.reset(seed=0)
    poses = _drive(testbed, np.array([1.0, 0.0], np.float32), 40)
    x = poses[:, 0]
    # 1 m/s at 10 Hz: 0.1 m per control step until the wall
    assert abs(float(x[5] - x[4]) - rover.MAX_LINEAR / 10) < 0.01
    stop = 2.0 - rover.ROVER_RADIUS  # inner wall face at x = 2.0
    assert float(x.max()) < stop + 0.01, "the body entered the wall"
    assert float(x[-1]) > stop - 0.02, "the body stopped short of the wall"
    assert float(poses[:, 1].abs().max()) < 1e-3 and float(poses[:, 2].abs().max()) < 1e-3


def test_rover_climbs_ramp_and_comes_down(testbed):
    testbed.reset(seed=0)
    u = testbed.unwrapped
    u.agent.set_base_pose(torch.tensor([[-1.7, u.ramp_y, 0.0, 0.0]]))
    up = _drive(testbed, np.array([1.0, 0.0], np.float32), 40)
    assert abs(float(up[-1, 2]) - u.ramp_rise) < 0.03, up[-1]  # standing on the slab
    assert float(up[-1, 0]) > 1.7
    down = _drive(testbed, np.array([-1.0, 0.0], np.float32), 40)
    assert float(down[-1, 2]) < 0.02 and float(down[-1, 0]) < -1.5  # back on the floor


def test_rover_discrete_actions():
    env = gym.make("CVMTest-RoverTestbed-v0", obs_mode="state", control_mode="se2_discrete")
    try:
        assert env.action_space == gym.spaces.Discrete(7)
        env.reset(seed=0)
        left = _drive(env, np.array([3]), 10)  # turn left 1 s at pi/2 rad/s
        assert abs(float(left[-1, 3]) - math.pi / 2) < 0.05
        assert float(left[-1, :2].abs().max()) < 0.01
        fwd = _drive(env, np.array([1]), 5)  # forward, now facing +y
        assert abs(float(fwd[-1, 1]) - 0.5) < 0.03 and abs(float(fwd[-1, 0])) < 0.01
        held = _drive(env, np.array([0]), 5)  # stop
        assert float((held[-1] - fwd[-1]).abs().max()) < 0.01
    finally:
        env.close()


# ---------------------------------------------------------------------- the tasks
import json  # noqa: E402

from cvm_bench.coverage import FloorPlan  # noqa: E402

TASKS = ("CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1")
ROOM = FloorPlan.single_room(4.0, 4.0)


def _make(task="CVM-RoomCoverage-Easy-v1", **kw):
    return gym.make(task, num_envs=1, sim_backend="cpu", obs_mode=kw.pop("obs_mode", "state"), **kw)


def _teleport(env, x, y, yaw, z=0.0):
    u = env.unwrapped
    u.agent.set_base_pose(torch.tensor([[x, y, z, yaw]], dtype=torch.float32))
    u._pose = u._pose_floor()


@pytest.mark.parametrize("task", TASKS)
def test_task_spaces_plan_and_goal(task):
    import cvm_bench  # noqa: F401  (registers the ids)
    from cvm_bench.tasks import TASK_IDS

    assert task in TASK_IDS
    env = _make(task, max_episode_steps=5)
    try:
        u = env.unwrapped
        obs, info = env.reset(seed=3)
        assert env.action_space == gym.spaces.Discrete(7)
        assert obs.shape == (1, 5 + 4 + 4 + 1 + u.scan_rays) and obs.dtype == torch.float32
        plan = u.plans[0]
        tier = u.TIER
        assert plan.tier == tier and plan.num_rooms == {"1F6R-easy": 6, "1F9R-medium": 9, "2F18R-hard": 18}[tier]
        start, goal = u._start[0].tolist(), u.goal[0].tolist()
        r_s = int(plan.room_at(start[0], start[1], int(start[2])))
        r_g = int(plan.room_at(goal[0], goal[1], int(goal[2])))
        assert r_s != r_g and plan.rooms[r_s].kind == "room" and plan.rooms[r_g].kind == "room"
        if tier == "2F18R-hard":  # far: at least half the start room's eccentricity in door hops
            hops = plan.room_hops()
            ecc = max(hops[r_s, j] for j in plan.room_indices("room"))
            assert hops[r_s, r_g] >= math.ceil(0.5 * ecc)
        scan = obs[0, -u.scan_rays:]
        assert float(scan.min()) > 0 and float(scan.max()) <= 1.0
        assert 0 < float(info["coverage"][0]) < 0.5 and float(info["revealed_area_m2"][0]) > 0
        for _ in range(5):
            _, _, term, trunc, info = env.step(env.action_space.sample())
        assert bool(trunc[0]) and not bool(term[0])  # horizon from max_episode_steps
    finally:
        env.close()


def test_seeded_resets_are_identical_and_seed_picks_the_plan():
    env = _make(control_mode="se2_vel")
    try:
        u = env.unwrapped
        first = u.plans[0].to_dict()
        runs = []
        for seed in (7, 7, 8):
            obs, _ = env.reset(seed=seed)
            traj = [obs]
            for k in range(8):
                obs, *_ = env.step(np.array([1.0, 0.5 if k % 2 else -0.5], np.float32))
                traj.append(obs)
            runs.append((torch.cat(traj), u.plans[0].to_dict(), u._start.clone(), u.goal.clone()))
        assert torch.equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
        assert torch.equal(runs[0][2], runs[1][2]) and torch.equal(runs[0][3], runs[1][3])
        # one env, procedural layouts: every reset reconfigures (reconfiguration_freq 1, as ManiSkill's
        # object-set tasks default to), and the layout is the one of the episode seed
        assert u.reconfiguration_freq == 1 and runs[0][1] != runs[2][1] != first
        assert runs[0][1] == FloorPlan.generate("1F6R-easy", 7).to_dict()
        assert runs[2][1] == FloorPlan.generate("1F6R-easy", 8).to_dict()
    finally:
        env.close()


def test_bad_actions_and_kwargs_raise():
    env = _make(control_mode="se2_vel")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="NaN"):
            env.step(np.array([np.nan, 0.0], np.float32))
    finally:
        env.close()
    env = _make(layout_seed=1)
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="range"):
            env.step(np.array([7]))
    finally:
        env.close()
    with pytest.raises(ValueError, match="valid tiers"):
        FloorPlan.generate("3F-nope", 0)
    with pytest.raises(ValueError, match="floor_plan"):
        _make(floor_plan=42)


def test_single_room_wall_stop_and_full_turn_coverage():
    env = _make(floor_plan=ROOM, control_mode="se2_vel", max_episode_steps=200)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        _teleport(env, 2.0, 2.0, 0.0)
        u._coverage.reset()
        cov = []
        for _ in range(40):  # one full turn in place: 40 steps x 0.1 s x pi/2 rad/s = 2 pi
            _, _, _, _, info = env.step(np.array([0.0, 1.0], np.float32))
            cov.append(float(info["coverage"][0]))
        assert all(b >= a for a, b in zip(cov, cov[1:])), "coverage decreased"
        # the 5 m range reaches the corners (2.83 m): the whole 16 m^2 floor is seen
        assert cov[-1] > 0.97 and abs(float(info["revealed_area_m2"][0]) - 16.0) < 0.6
        assert 0.2 < cov[0] < 0.4  # the first 90-degree view: about a quarter
        _teleport(env, 2.0, 2.0, 0.0)
        xs = []
        for _ in range(40):  # full speed into the east wall (inner face x = 4)
            env.step(np.array([1.0, 0.0], np.float32))
            xs.append(float(u.agent.base_pose()[0, 0]))
        assert max(xs) < 4.0 - rover.ROVER_RADIUS + 0.01 and xs[-1] > 4.0 - rover.ROVER_RADIUS - 0.02
    finally:
        env.close()


def test_success_after_hold_steps_and_episode_record():
    env = _make(floor_plan=ROOM, max_episode_steps=50)
    try:
        u = env.unwrapped
        env.reset(seed=1)
        gx, gy = u.goal[0, :2].tolist()
        _teleport(env, gx + 0.3, gy, 0.0)
        hold = u.success_hold_steps
        for k in range(hold):
            _, rew, term, _, info = env.step(np.array([0]))  # stop
            assert bool(info["success"][0]) == (k == hold - 1) and bool(term[0]) == (k == hold - 1)
        assert float(rew[0]) == 1.0  # sparse reward
        final_cov = float(info["coverage"][0])
        assert u.last_episode_records() == [None]  # recorded at the next reset
        env.reset()
        rec = u.last_episode_records()[0]
        json.dumps(rec)
        assert rec["success"] and len(rec["trajectory"]) == hold + 1
        assert rec["task"] == "CVM-RoomCoverage-Easy-v1"
        assert abs(rec["coverage"] - final_cov) < 1e-6 and rec["revealed_area_m2"] > 0
        assert FloorPlan.from_dict(rec["plan"]).to_dict() == ROOM.to_dict()
        assert rec["trajectory"][-1][:2] == pytest.approx([gx + 0.3, gy], abs=0.02)
        assert rec["goal"][:2] == pytest.approx([gx, gy]) and rec["fov_deg"] == 90.0
    finally:
        env.close()


def test_hard_ramp_reaches_upper_floor():
    env = _make("CVM-RoomCoverage-Hard-v1", layout_seed=3, control_mode="se2_vel", max_episode_steps=300)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        plan = u.plans[0]
        (lx, ly), (hx, hy) = plan.ramps[0].end_points()
        heading = math.atan2(hy - ly, hx - lx)
        _teleport(env, lx - 0.8 * math.cos(heading), ly - 0.8 * math.sin(heading), heading)
        for _ in range(110):
            _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
        pose = u.agent.base_pose()[0]
        assert abs(float(pose[2]) - plan.floor_height) < 0.03  # standing on the upper slab
        assert float(u._pose[0, 3]) == 1.0  # coverage and the goal check use floor 1
        assert float(np.asarray(u.coverage_map.revealed_cells)[0, 1]) > 0
    finally:
        env.close()


def test_depth_image_matches_scan():
    env = _make(floor_plan=ROOM, obs_mode="depth", image_size=16)
    try:
        from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper

        env = FlattenRGBDObservationWrapper(env, rgb=False, depth=True)
        u = env.unwrapped
        env.reset(seed=0)
        _teleport(env, 1.0, 2.0, 0.0)
        obs, *_ = env.step(np.array([0]))
        assert set(obs) == {"state", "depth"} and obs["depth"].shape == (1, 16, 16, 1)
        assert obs["depth"].dtype == torch.int16
        # the centre pixels look at the east wall (x = 4) from the camera at x = 1 + 0.17 m
        centre = obs["depth"][0, 7:9, 7:9, 0].float() / 1000.0
        assert torch.allclose(centre, torch.full_like(centre, 4.0 - 1.17), atol=0.02)
        # egocentric state: velocity (4), then the forward scan over the camera's 90 degrees
        assert obs["state"].shape == (1, 4 + u.scan_rays + 3)
        scan = obs["state"][0, 4:4 + u.scan_rays] * u.max_range  # rays k/2 -+ 1 straddle the heading
        assert abs(float(scan[u.scan_rays // 2 - 1: u.scan_rays // 2 + 1].mean()) - 3.0) < 0.02
        assert float(scan[0]) == pytest.approx(float(scan[-1]), abs=0.02) and float(scan[0]) < 3.0 * 1.42
    finally:
        env.close()


def test_explorer_solver_covers_and_reaches_goal():
    from cvm_bench.tasks.solutions import get_solver

    solve, kwargs = get_solver("CVM-RoomCoverage-Easy-v1")
    assert kwargs == {"control_mode": "se2_discrete"}
    plan = FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 4), (0, 4, 4, 7)])
    env = _make(floor_plan=plan, max_episode_steps=1500, **kwargs)
    try:
        out = solve(env, 3)
        assert out["success"] and out["coverage"] >= 0.9, out
        assert out["steps"] < 1500  # reaching the goal ended the episode
        rec = env.unwrapped.last_episode_records()[0]
        assert rec is None or rec["success"]  # the solved episode is recorded at the next reset
        env.reset()
        rec = env.unwrapped.last_episode_records()[0]
        assert rec["success"] and abs(rec["coverage"] - out["coverage"]) < 1e-6
        assert len(rec["trajectory"]) == out["steps"] + 1
    finally:
        env.close()


@pytest.mark.gpu
def test_gpu_batch_of_envs_with_their_own_plans():
    env = gym.make("CVM-RoomCoverage-Easy-v1", num_envs=4, sim_backend="physx_cuda", obs_mode="state",
                   max_episode_steps=30)
    try:
        u = env.unwrapped
        obs, info = env.reset(seed=0)
        assert obs.shape[0] == 4 and obs.device.type == "cuda"
        assert len({json.dumps(p.to_dict()) for p in u.plans}) == 4  # one layout per env
        for _ in range(20):
            obs, _, _, _, info = env.step(env.action_space.sample())
        assert info["coverage"].shape == (4,) and bool((info["coverage"] > 0).all())
        pose = u.agent.base_pose()
        assert torch.allclose(u._pose[:, :2], pose[:, :2])  # the per-step update saw this step's state
        env.reset(options=dict(env_idx=torch.tensor([1], device=u.device)))
        recs = u.last_episode_records()
        assert recs[1] is not None and len(recs[1]["trajectory"]) == 21
        assert recs[0] is None and recs[2] is None
    finally:
        env.close()


def test_records_outgrow_the_trajectory_buffer():
    env = _make(floor_plan=ROOM, max_episode_steps=30)
    try:
        u = env.unwrapped
        u.TRAJECTORY_CAPACITY = 8
        u._traj = None
        u._alloc_buffers()
        env.reset(seed=0)
        for _ in range(30):
            _, _, term, trunc, _ = env.step(np.array([3]))  # turn in place: never reaches the goal
        assert bool(trunc[0]) and not bool(term[0])
        env.reset(seed=0)
        traj = u.last_episode_records()[0]["trajectory"]
        assert len(traj) == 31 and u._traj.shape[1] >= 31
        yaws = np.unwrap([r[2] for r in traj])
        assert np.allclose(np.diff(yaws), math.pi / 2 * 0.1, atol=0.02)  # one row per control step
    finally:
        env.close()


def test_rgb_camera_observation():
    from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper

    env = FlattenRGBDObservationWrapper(_make(floor_plan=ROOM, obs_mode="rgb", image_size=32), rgb=True, depth=False)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        _teleport(env, 1.0, 2.0, 0.0)
        obs, *_ = env.step(np.array([0]))
        assert set(obs) == {"state", "rgb"} and obs["rgb"].shape == (1, 32, 32, 3) and obs["rgb"].dtype == torch.uint8
        img = obs["rgb"][0].float()
        assert float(img.std()) > 5.0  # walls and floor, not a blank frame
        _teleport(env, 1.0, 2.0, math.pi)  # facing the near west wall: the view changes
        obs2, *_ = env.step(np.array([0]))
        assert float((obs2["rgb"][0].float() - img).abs().mean()) > 5.0
        assert u.agent.robot.get_qpos().shape == (1, 4)
    finally:
        env.close()


# ---------------------------------------------------------------------- ManiSkill conformance (issue 15)
def test_domain_reward_modes_and_float_sparse_reward():
    from cvm_bench.tasks.room_coverage import RoomCoverageEnv

    assert RoomCoverageEnv.domain == "navigation"
    rewards = {}
    for mode in ("sparse", "dense", "normalized_dense", "none"):
        env = _make(floor_plan=ROOM, reward_mode=mode, control_mode="se2_vel", max_episode_steps=50)
        try:
            u = env.unwrapped
            env.reset(seed=1)
            _teleport(env, 1.5, 2.0, 0.0)
            u.set_goal(torch.tensor([[3.0, 2.0, 0.0]]))  # 1.5 m east, straight ahead
            env.step(np.array([0.0, 0.0], np.float32))  # reveal the view from here first
            got = []
            for _ in range(3):  # full speed toward the goal: 0.1 m progress per step
                _, rew, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
                assert rew.dtype == torch.float32 and rew.shape == (1,)
                got.append(float(rew[0]))
            for _ in range(u.success_hold_steps + 8):  # arrive and hold
                _, rew, term, _, info = env.step(np.array([1.0 if float(info["distance_to_goal"][0]) > 0.2
                                                           else 0.0, 0.0], np.float32))
                if bool(term[0]):
                    break
            assert bool(info["success"][0])
            got.append(float(rew[0]))
            rewards[mode] = got
        finally:
            env.close()
    assert rewards["sparse"] == [0.0, 0.0, 0.0, 1.0] and rewards["none"] == [0.0] * 4
    # closeness 1 - tanh(d / 5) at d = 1.4, 1.3, 1.2 m (the turn-free drive reveals little), then success
    near = [1.0 - math.tanh(d / 5.0) for d in (1.4, 1.3, 1.2)]
    assert all(n - 0.01 <= r <= n + 0.2 for r, n in zip(rewards["dense"][:3], near)), rewards["dense"]
    assert rewards["dense"][0] < rewards["dense"][1] < rewards["dense"][2] and rewards["dense"][3] == 3.0
    assert rewards["normalized_dense"] == pytest.approx([r / 3.0 for r in rewards["dense"]], abs=1e-5)


def test_flat_state_round_trip():
    env = _make(floor_plan=ROOM)
    try:
        u = env.unwrapped
        env.reset(seed=0)
        for _ in range(3):
            env.step(np.array([5]))
        flat, sd = u.get_state(), u.get_state_dict()
        obs = u.get_obs()
        goal = u.goal.clone()
        for _ in range(5):
            env.step(np.array([1]))
        u.set_goal(goal + torch.tensor([[0.5, 0.0, 0.0]]))
        u.set_state(flat)  # ManiSkill's own set_state raises KeyError here (no dynamic actors)
        assert torch.allclose(u.get_state(), flat) and torch.equal(u.goal, goal)
        assert torch.allclose(u.get_obs(), obs, atol=1e-5)
        env.step(np.array([1]))
        u.set_state_dict(sd)
        assert torch.allclose(u.get_state(), flat)
        with pytest.raises(ValueError, match="entries"):
            u.set_state(flat[:, :-1])
    finally:
        env.close()


def test_record_episode_video_and_trajectory(tmp_path):
    import h5py
    from mani_skill.utils.wrappers.record import RecordEpisode

    from cvm_bench.tasks.wrappers import BoxActionWrapper

    # the plan as its dict: RecordEpisode writes the env kwargs to JSON
    env = _make(floor_plan=ROOM.to_dict(), render_mode="rgb_array", max_episode_steps=6, image_size=32,
                human_render_camera_configs=dict(width=64, height=64))
    env.reset(seed=0)
    # the sensors render in the state modes too (render_mode="sensors" uses this)
    assert env.unwrapped.render_sensors().shape == (1, 32, 64, 3)  # rgb and depth side by side
    env = RecordEpisode(BoxActionWrapper(env), str(tmp_path), save_trajectory=True, save_video=True,
                        trajectory_name="traj", video_fps=10)
    env.reset(seed=0)
    env.action_space.seed(0)
    taken = []
    for _ in range(6):
        taken.append(env.action_space.sample())  # the Discrete index as a 1-float Box
        env.step(taken[-1])
    env.close()
    with h5py.File(tmp_path / "traj.h5") as f:
        assert f["traj_0"]["actions"].shape == (6, 1) and f["traj_0"]["rewards"].dtype == np.float32
    # read back with ManiSkill's own tools, as for every task in test_conformance.py
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset
    from mani_skill.utils.io_utils import load_json

    data = ManiSkillTrajectoryDataset(str(tmp_path / "traj.h5"))
    meta = load_json(str(tmp_path / "traj.json"))
    assert data.env_id == meta["env_info"]["env_id"] == "CVM-RoomCoverage-Easy-v1"
    assert meta["env_info"]["env_kwargs"]["floor_plan"] == ROOM.to_dict()
    assert [ep["elapsed_steps"] for ep in meta["episodes"]] == [6] and len(data) == 6
    assert np.allclose(data.actions, np.stack(taken).astype(np.float32))
    import imageio.v3 as iio

    (video,) = tmp_path.glob("*.mp4")
    try:
        import av  # noqa: F401

        frames = iio.imread(video, plugin="pyav")
    except ImportError:
        frames = iio.imread(video)
    assert len(frames) == 7  # the reset frame, then one per step


def test_bad_robot_and_bad_actions_named():
    with pytest.raises(ValueError, match="unsupported robot_uids 'panda'.*cvm_rover"):
        _make(robot_uids="panda")
    with pytest.raises(ValueError, match="at most one of"):
        _make(layout_seed=1, floor_plan=ROOM)
    env = _make(floor_plan=ROOM, control_mode="se2_vel")
    try:
        env.reset(seed=0)
        for bad in (np.array([np.inf, 0.0], np.float32), np.array([0.0, -np.inf], np.float32)):
            with pytest.raises(ValueError, match="NaN or inf"):
                env.step(bad)
        for bad in (np.zeros(3, np.float32), np.zeros((1, 1), np.float32), np.zeros((2, 2), np.float32)):
            with pytest.raises(ValueError, match="shape"):
                env.step(bad)
        env.step(np.array([[0.5, 0.0]], np.float32))  # (N, 2) is fine
    finally:
        env.close()
    env = _make(floor_plan=ROOM)
    try:
        env.reset(seed=0)
        for bad in (np.array([[1, 2]]), np.array([[1]]), np.array([1, 1])):
            with pytest.raises(ValueError, match="shape"):
                env.step(bad)
        with pytest.raises(ValueError, match="range"):
            env.step(np.array([-1]))
        env.step(3)
        env.step(np.array([3]))
    finally:
        env.close()


def test_torch_coverage_path_matches_the_reference_in_the_env():
    """coverage_device="cpu" runs the coverage helper's torch path inside the env (GPU sim's default)."""

    runs = []
    for dev in (None, "cpu"):
        env = _make(layout_seed=2, obs_mode="depth", image_size=16, coverage_device=dev, max_episode_steps=80)
        try:
            u = env.unwrapped
            assert (u.coverage_map.device is None) == (dev is None)
            env.reset(seed=4)
            rng = np.random.default_rng(0)
            cov, seen = [], []
            for a in rng.integers(0, 7, 60):
                obs, _, _, _, info = env.step(np.array([a]))
                cov.append(float(info["coverage"][0]))
                seen.append(obs["extra"]["goal_seen"].clone())
            runs.append((np.array(cov), torch.cat(seen), u.agent.base_pose().clone()))
        finally:
            env.close()
    (c0, s0, p0), (c1, s1, p1) = runs
    assert torch.equal(p0, p1)  # coverage never feeds back into the dynamics
    assert np.abs(c0 - c1).max() <= 0.005 and c0[-1] > c0[0]
    assert torch.equal(s0, s1)


@pytest.mark.parametrize("task", ["CVM-RoomCoverage-Easy-v1",
                                  pytest.param("CVM-RoomCoverage-Medium-v1", marks=pytest.mark.slow),
                                  pytest.param("CVM-RoomCoverage-Hard-v1", marks=pytest.mark.slow)])
def test_gpu_subscenes_are_spaced_apart(task):
    """ManiSkill's GPU sim puts sub-scene k at ((k % g) - g // 2, (k // g) - g // 2) x spacing, g = ceil(sqrt(N)),
    in one PhysX scene: the env's spacing exceeds every plan of its tier (checked over 64 seeds here; 200 were checked when the bounds were set), and in a 64-env
    layout of 64 different plans no wall box of one sub-scene meets another sub-scene's."""
    import math

    from cvm_bench.coverage.floorplan import FloorPlan
    from cvm_bench.tasks.room_task import SUBSCENE_MARGIN_M, plan_extent

    env = gym.make(task, obs_mode="state").unwrapped
    spacing, tier, bound = env.sim_config.spacing, env.TIER, env.MAX_PLAN_EXTENT_M
    env.close()
    extents = [plan_extent(FloorPlan.generate(tier, s)) for s in range(64)]  # the 64 plans of the layout below
    assert max(extents) < bound and spacing >= bound + SUBSCENE_MARGIN_M > 5.0  # ManiSkill's default: 5 m
    n, g = 64, math.ceil(math.sqrt(64))
    boxes = []  # (env, x0, y0, x1, y1) of every wall box, in the shared PhysX scene
    for k in range(n):
        ox, oy = (k % g - g // 2) * spacing, (k // g - g // 2) * spacing
        for x0, y0, _, x1, y1, _ in FloorPlan.generate(tier, k).wall_boxes():
            boxes.append((k, x0 + ox, y0 + oy, x1 + ox, y1 + oy))
    b = np.array(boxes)
    env_of, lo, hi = b[:, 0], b[:, 1:3], b[:, 3:5]
    # a box of env i overlaps one of env j != i (with the rover's margin): none
    for i in range(n):
        mine, other = env_of == i, env_of != i
        sep = (lo[other][None] > hi[mine][:, None] + 0.5) | (hi[other][None] < lo[mine][:, None] - 0.5)
        assert sep.any(-1).all(), f"env {i}'s walls meet another sub-scene's"
    # a config a user passes is kept
    env = gym.make(task, obs_mode="state", sim_config={"spacing": 40}).unwrapped
    assert env.sim_config.spacing == 40
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_the_rover_is_built_clear_of_every_wall_of_every_subscene(task):
    """Before the first episode places it (when the GPU sim initialises), the body sits at its root, Rover.ROOT_XY:
    farther than its radius from every wall box and ramp of the tier's plans (200 seeds), and from the neighbouring
    sub-scenes' in the GPU layout of 64 envs. The first episode then puts it at its start, in world coordinates."""
    import math

    from cvm_bench.coverage.floorplan import FloorPlan
    from cvm_bench.tasks.room_task import plan_extent

    env = gym.make(task, obs_mode="state", layout_seed=0)
    u = env.unwrapped
    try:
        rx, ry = rover.Rover.ROOT_XY
        assert u.agent.root_xy == (rx, ry)
        assert np.allclose(u.agent.robot.initial_pose.p.numpy()[0], [rx, ry, 0.0])
        env.reset(seed=0)
        start = u._start[0]
        assert torch.allclose(u.agent.base_pose()[0, :2], start[:2], atol=1e-5)  # world, not root-relative
        assert torch.allclose(u.agent.world_qpos()[0, :2], start[:2], atol=1e-5)
        spacing = u.sim_config.spacing
    finally:
        env.close()

    def clearance(boxes, x, y):
        """Distance from (x, y) to the nearest box (x0, y0, x1, y1)."""
        b = np.asarray(boxes, np.float64)
        gap = np.maximum(np.maximum(b[:, :2] - [x, y], [x, y] - b[:, 2:4]), 0.0)
        return float(np.linalg.norm(gap, axis=1).min())

    tier = u.TIER
    plans = [FloorPlan.generate(tier, s) for s in range(200)]
    for p in plans:
        boxes = [(x0, y0, x1, y1) for x0, y0, _, x1, y1, _ in p.wall_boxes()] + [rp.rect for rp in p.ramps]
        assert clearance(boxes, rx, ry) > rover.ROVER_RADIUS + 0.5
    g = math.ceil(math.sqrt(64))  # ManiSkill's grid of sub-scenes; the rover of sub-scene k against all 64 plans
    boxes = []
    for k in range(64):
        ox, oy = (k % g - g // 2) * spacing, (k // g - g // 2) * spacing
        boxes += [(x0 + ox, y0 + oy, x1 + ox, y1 + oy) for x0, y0, _, x1, y1, _ in plans[k].wall_boxes()]
    for k in range(64):
        ox, oy = (k % g - g // 2) * spacing, (k // g - g // 2) * spacing
        assert clearance(boxes, rx + ox, ry + oy) > rover.ROVER_RADIUS + 0.5, k
    assert max(plan_extent(p) for p in plans) < spacing


def test_a_goal_set_outside_reset_is_pushed_to_the_gpu_buffers(monkeypatch):
    """On the GPU sim a pose set outside reset reaches the simulation only when applied: set_goal and
    set_state_dict push it (and fetch back); the CPU sim needs nothing."""
    env = gym.make("CVM-RoomCoverage-Easy-v1", obs_mode="state", layout_seed=0).unwrapped
    env.reset(seed=0)
    calls = []
    monkeypatch.setattr(env.scene, "_gpu_apply_all", lambda: calls.append("apply"))
    monkeypatch.setattr(env.scene, "_gpu_fetch_all", lambda: calls.append("fetch"))
    state = env.get_state_dict()
    env.set_goal(env.goal.clone())
    assert calls == []  # the CPU sim: nothing to push
    monkeypatch.setattr(type(env), "gpu_sim_enabled", property(lambda self: True))
    env.set_goal(env.goal.clone())
    assert calls == ["apply", "fetch"]
    calls.clear()
    from mani_skill.envs.sapien_env import BaseEnv

    monkeypatch.setattr(BaseEnv, "set_state_dict", lambda self, *a, **k: None)  # ManiSkill's own part (GPU only)
    env.set_state_dict(state)
    assert calls[-2:] == ["apply", "fetch"]
    env.close()
