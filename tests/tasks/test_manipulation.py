"""Tests of the manipulation tasks (CVM-Grasp-v1, CVM-Handover-v1, CVM-TargetedHandover-v1).

Real CPU simulation and lavapipe rendering with small cameras; the solver runs on one or two seeds
per task (the 20-episode success rates are measured with ``cvm-bench solve``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import cvm_bench  # noqa: F401  (registers the task ids)
from cvm_bench.tasks import LAZY_TASKS

# the static table (no SAPIEN at collection); tests/test_foundation.py holds it equal to ManiSkill's registry
MANIP = [t for t in ("CVM-Grasp-v1", "CVM-Handover-v1", "CVM-TargetedHandover-v1") if t in LAZY_TASKS]
CAM = 32  # small cameras keep rendering cheap


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path_factory.getbasetemp() / "cvm_cache"))


def _make(task, **kw):
    kw.setdefault("obs_mode", "state")
    return gym.make(task, camera_size=CAM, **kw)


def _random_actions(env, n, seed):
    space = env.unwrapped.single_action_space
    space.seed(seed)
    return [space.sample() for _ in range(n)]


def test_grasp_registered():
    from cvm_bench.tasks import task_ids

    assert len(MANIP) == 3 and set(MANIP) <= set(task_ids()) and "CVM-Grasp-v1" in gym.registry


# The visual modes of every task are stepped in test_visual_obs_carry_no_object_pose (rgb+depth, per
# task) and tests/tasks/test_conformance.py (rgb per task, every mode on Grasp); rendering is slow on the
# CPU, so the flattened camera stack (3 cameras, channel-concatenated) is checked here on one task.
OBS_CASES = [(t, m) for t in MANIP for m in ("state", "state_dict")] + [("CVM-Grasp-v1", "rgb+depth")]


@pytest.mark.parametrize("task,obs_mode", OBS_CASES)
def test_obs_modes_step(task, obs_mode):
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper, FlattenRGBDObservationWrapper

    env = _make(task, obs_mode=obs_mode)
    if obs_mode in ("rgb", "depth", "rgb+depth"):
        env = FlattenRGBDObservationWrapper(env, rgb="rgb" in obs_mode, depth="depth" in obs_mode, state=True)
    env = FlattenActionSpaceWrapper(env)
    assert env.action_space.shape[-1] == 16  # two arms x (7 joint deltas + gripper)
    obs, _ = env.reset(seed=0)
    for _ in range(2):
        obs, reward, *_ = env.step(env.action_space.sample())
    assert torch.isfinite(reward).all()
    if obs_mode == "state":
        assert obs.ndim == 2 and obs.shape[0] == 1 and torch.isfinite(obs).all()
    elif obs_mode == "state_dict":
        extra = obs["extra"]
        assert {"left_tcp_pose", "right_tcp_pose", "object_poses", "target_onehot"} <= set(extra)
        assert set(obs["agent"]) == {"panda_wristcam-0", "panda_wristcam-1"}
    else:  # three cameras: top-down + two wrists, channel-concatenated
        if "rgb" in obs_mode:
            assert obs["rgb"].shape == (1, CAM, CAM, 9) and obs["rgb"].dtype == torch.uint8
            assert obs["rgb"].float().std() > 1  # an actual image, not a blank buffer
        if "depth" in obs_mode:
            assert obs["depth"].shape == (1, CAM, CAM, 3)
            assert obs["depth"].float().max() > 0
        assert obs["state"].ndim == 2
    env.close()


@pytest.mark.parametrize("task", MANIP)
def test_info_reports_success_and_the_grasp_flags(task):
    """(Seeded resets, state round trips and the reward modes of every task: tests/tasks/test_conformance.py.)"""
    env = _make(task, reward_mode="normalized_dense")
    env.reset(seed=3)
    for a in _random_actions(env, 2, seed=1):
        _, r, _, _, info = env.step(a)
        assert {"success", "is_grasped_left", "is_grasped_right", "lifted"} <= set(info)
        assert all(info[k].shape == (1,) and info[k].dtype == torch.bool for k in ("success", "lifted"))
    env.close()


@pytest.mark.parametrize("task", MANIP)
def test_bad_actions_and_kwargs(task):
    env = _make(task)
    env.reset(seed=0)
    good = _random_actions(env, 1, seed=0)[0]
    bad = {k: v.copy() for k, v in good.items()}
    bad["panda_wristcam-0"][2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    short = dict(good, **{"panda_wristcam-1": np.zeros(5, dtype=np.float32)})
    with pytest.raises(ValueError, match=r"shape \(5,\); expected one of \[\(8,\), \(1, 8\)\]"):
        env.step(short)
    inf = {k: np.full_like(v, np.inf) for k, v in good.items()}
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(inf)
    with pytest.raises(ValueError, match="robot uids"):
        env.step({"panda_wristcam-0": good["panda_wristcam-0"]})
    with pytest.raises(ValueError, match="dict action"):
        env.step(np.zeros(16, dtype=np.float32))
    env.close()
    with pytest.raises(ValueError, match="num_distractors"):
        gym.make(task, num_distractors=-1)
    with pytest.raises(ValueError, match="num_distractors"):
        gym.make(task, num_distractors=(5, 3))
    with pytest.raises(ValueError, match="camera_size"):
        gym.make(task, camera_size=3)
    with pytest.raises(TypeError, match="not_a_kwarg"):
        gym.make(task, not_a_kwarg=1)
    with pytest.raises(ValueError, match=r"unsupported robot_uids 'panda'; supported: \('panda_wristcam'"):
        gym.make(task, robot_uids="panda")


def test_the_cpu_camera_option_is_the_same_task_seen_by_the_top_camera_alone():
    """robot_uids=("panda", "panda"): the same arms without wrist cameras. rgb holds the top camera only, and the
    privileged state is the default robots' exactly (datasets, solvers and learners carry over)."""
    a = gym.make("CVM-Grasp-v1", obs_mode="rgb", robot_uids=["panda", "panda"], camera_size=16)
    obs, _ = a.reset(seed=3)
    assert list(obs["sensor_data"]) == ["top_camera"] and obs["sensor_data"]["top_camera"]["rgb"].shape == (1, 16, 16, 3)
    a.close()
    states = []
    for uids in (("panda", "panda"), ("panda_wristcam", "panda_wristcam")):
        env = gym.make("CVM-Grasp-v1", obs_mode="state", robot_uids=uids)
        states.append(env.reset(seed=3)[0])
        env.close()
    assert torch.equal(states[0], states[1])
    with pytest.raises(ValueError, match=r"unsupported robot_uids \('panda', 'panda_wristcam'\)"):
        gym.make("CVM-Grasp-v1", robot_uids=("panda", "panda_wristcam"))


def test_the_left_wrist_camera_option_adds_the_grasping_hands_camera_to_the_top_one():
    """robot_uids=("panda_wristcam", "panda"): the top camera and the left (grasping) hand's camera; the same
    privileged state as the default robots' and the same action layout."""
    env = gym.make("CVM-Grasp-v1", obs_mode="rgb", robot_uids=["panda_wristcam", "panda"], camera_size=16)
    obs, _ = env.reset(seed=3)
    assert list(obs["sensor_data"]) == ["top_camera", "panda_wristcam-0-hand_camera"]
    assert all(v["rgb"].shape == (1, 16, 16, 3) for v in obs["sensor_data"].values())
    assert list(obs["agent"]) == ["panda_wristcam-0", "panda-1"]
    shape = env.action_space.shape
    env.close()
    states = []
    for uids in (("panda_wristcam", "panda"), ("panda_wristcam", "panda_wristcam")):
        env = gym.make("CVM-Grasp-v1", obs_mode="state", robot_uids=uids)
        states.append(env.reset(seed=3)[0])
        assert env.action_space.shape == shape
        env.close()
    assert torch.equal(states[0], states[1])


@pytest.mark.parametrize("task", ["CVM-Grasp-v1", "CVM-Handover-v1"])
def test_camera_view_close_moves_the_top_camera_in_and_changes_nothing_else(task):
    """camera_view="close": the top camera nearer and narrower over the task's workspace (Grasp its own view), so the
    pepper covers more pixels; the same scene and state. A bad view is named with the valid ones."""
    kw = dict(robot_uids=["panda", "panda"], camera_size=32)
    pixels, states = {}, {}
    for view in ("table", "close"):
        env = gym.make(task, obs_mode="rgb+segmentation", camera_view=view, **kw)
        obs, _ = env.reset(seed=1)
        cam = obs["sensor_data"]["top_camera"]
        pepper_ids = [int(i) for i in env.unwrapped.pepper.per_scene_id]
        pixels[view] = int(torch.isin(cam["segmentation"][0, ..., 0].long(), torch.tensor(pepper_ids)).sum())
        eye = env.unwrapped._sensor_configs["top_camera"].pose.raw_pose[0, :3].tolist()
        assert eye == pytest.approx(list(type(env.unwrapped).CAMERA_VIEWS[view][0]), abs=1e-6)
        env.close()
        env = _make(task, camera_view=view)
        states[view] = env.reset(seed=1)[0]
        env.close()
    assert pixels["close"] >= 2 * pixels["table"] > 0, pixels
    assert torch.equal(states["close"], states["table"])
    with pytest.raises(ValueError, match=r"camera_view must be one of \['table', 'close'\], got 'wrist'"):
        gym.make(task, camera_view="wrist")


@pytest.mark.parametrize("control_mode", ["pd_joint_delta_pos", "pd_joint_pos", "pd_ee_delta_pose"])
def test_control_modes(control_mode):
    env = _make("CVM-Grasp-v1", control_mode=control_mode)
    env.reset(seed=0)
    shapes = {k: v.shape for k, v in env.unwrapped.single_action_space.items()}
    assert shapes == {k: (7 if control_mode == "pd_ee_delta_pose" else 8,) for k in shapes}
    for a in _random_actions(env, 2, seed=0):
        env.step(a)
    env.close()


def test_target_identity_in_state():
    env = _make("CVM-Grasp-v1", obs_mode="state_dict", num_distractors=3)
    obs, _ = env.reset(seed=2)
    base, extra = env.unwrapped, obs["extra"]
    onehot = extra["target_onehot"]
    assert onehot.shape == (1, 1 + base.MAX_DISTRACTORS) and onehot.sum().item() == 1
    assert extra["object_present"].sum().item() == 4  # pepper + 3 distractors on the table
    poses = extra["object_poses"].reshape(1, -1, 7)
    assert torch.allclose(poses[0, onehot[0].argmax()], base.pepper.pose.raw_pose[0])
    assert torch.equal(extra["target_pose"], base.pepper.pose.raw_pose)  # and the target's pose itself
    env.close()
    env = _make("CVM-Grasp-v1", obs_mode="state_dict")  # no distractors: the one object's pose is the target's
    obs, _ = env.reset(seed=2)
    assert "target_pose" not in obs["extra"] and obs["extra"]["object_poses"].shape == (1, 7)
    env.close()


def test_state_objects_target_is_the_scene_without_distractors_layout():
    """state_objects="target": the pepper alone in the state (Handover's 65-d layout), the same scene and draws as
    the default, and the same values as the default's target block; a bad value is named with the valid ones."""
    obs, bases = {}, {}
    for mode in ("all", "target"):
        env = _make("CVM-TargetedHandover-v1", obs_mode="state_dict", state_objects=mode)
        obs[mode], _ = env.reset(seed=4)
        bases[mode] = env.unwrapped
        obs[mode]["flat"] = _make("CVM-TargetedHandover-v1", state_objects=mode).reset(seed=4)[0]
    handover = _make("CVM-Handover-v1").reset(seed=4)[0]
    assert obs["target"]["flat"].shape == handover.shape == (1, 65) and obs["all"]["flat"].shape == (1, 144)
    tgt, full = obs["target"]["extra"], obs["all"]["extra"]
    assert list(tgt) == list(_make("CVM-Handover-v1", obs_mode="state_dict").reset(seed=4)[0]["extra"])
    assert torch.equal(tgt["object_poses"], full["target_pose"])  # the pepper's own pose
    assert torch.equal(tgt["object_present"], torch.ones(1, 1)) and torch.equal(tgt["target_onehot"], torch.ones(1, 1))
    for k in ("left_tcp_pose", "right_tcp_pose", "left_tcp_to_target", "right_tcp_to_target"):
        assert torch.equal(tgt[k], full[k]), k
    assert torch.equal(obs["target"]["agent"]["panda_wristcam-0"]["qpos"], obs["all"]["agent"]["panda_wristcam-0"]["qpos"])
    # the same scene: distractors placed alike (the observation choice draws nothing)
    assert torch.equal(bases["target"].distractor_active, bases["all"].distractor_active)
    for a, b in zip(bases["target"].distractors, bases["all"].distractors):
        assert torch.equal(a.pose.raw_pose, b.pose.raw_pose)
    with pytest.raises(ValueError, match=r"state_objects must be one of \['all', 'target'\], got 'pepper'"):
        _make("CVM-TargetedHandover-v1", state_objects="pepper")


@pytest.mark.parametrize("task", MANIP)
def test_proprio_qpos_drops_the_joint_velocities_and_nothing_else(task):
    """proprio="qpos": each arm's joint positions alone (the paper's proprio vector); the flat state is the
    default's with the two qvel blocks cut out, the same scene and the same next observation after one step; a bad
    value is named with the valid ones."""
    dicts, flats = {}, {}
    for mode in ("qpos+qvel", "qpos"):
        env = _make(task, obs_mode="state_dict", proprio=mode)
        dicts[mode] = env.reset(seed=5)[0]
        flat_env = _make(task, proprio=mode)
        flat0 = flat_env.reset(seed=5)[0]
        flat1 = flat_env.step(_random_actions(flat_env, 1, 0)[0])[0]
        flats[mode] = (flat0, flat1)
        env.close()
        flat_env.close()
    for uid, arm in dicts["qpos+qvel"]["agent"].items():
        assert list(arm) == ["qpos", "qvel"] and list(dicts["qpos"]["agent"][uid]) == ["qpos"]
        assert torch.equal(dicts["qpos"]["agent"][uid]["qpos"], arm["qpos"])
    for full, cut in zip(*flats.values()):
        d = full.shape[1]
        keep = torch.cat([torch.arange(0, 9), torch.arange(18, 27), torch.arange(36, d)])
        assert cut.shape == (1, d - 18) and torch.equal(cut, full[:, keep])
    with pytest.raises(ValueError, match=r"proprio must be one of \['qpos\+qvel', 'qpos'\], got 'qvel'"):
        _make(task, proprio="qvel")


def test_clutter_layout():
    """4-8 distractors around the pepper each episode, the rest parked far off the table."""
    env = _make("CVM-TargetedHandover-v1")
    base, counts = env.unwrapped, set()
    for seed in range(6):
        env.reset(seed=seed)
        active = base.distractor_active[0]
        counts.add(int(active.sum()))
        pepper_xy = base.pepper.pose.p[0, :2]
        for d, on_table in zip(base.distractors, active):
            dist = torch.linalg.norm(d.pose.p[0, :2] - pepper_xy).item()
            assert (dist < 0.2) if on_table else (dist > 1.0), (seed, dist, bool(on_table))
    assert counts <= set(range(4, 9)) and len(counts) > 1
    env.close()


def test_objects_deterministic_and_cached(tmp_path, monkeypatch):
    from cvm_bench.tasks import objects as objs

    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path))
    a = objs.pepper_asset(5)
    assert all(str(tmp_path) in f for f, _ in a.visual)
    meta_1 = dict(a.meta)
    b = objs.pepper_asset(5)  # read back from the cache
    assert b.meta == meta_1
    assert 0.12 <= a.meta["length"] <= 0.15 and a.rest_z < 0.03  # fits the Panda gripper
    regenerated = objs._pepper_geometry(5)[1]
    import trimesh

    cached = trimesh.load(a.visual[0][0], force="mesh")
    assert np.allclose(np.sort(cached.vertices, axis=0), np.sort(regenerated.vertices, axis=0), atol=1e-5)
    assert objs.pepper_asset(6).meta != meta_1
    kinds = {objs.distractor_asset(v).kind for v in range(40)}
    assert kinds == set(objs.DISTRACTOR_KINDS)
    for f in a.collision_files:
        assert trimesh.load(f, force="mesh").is_convex
    with pytest.raises(ValueError, match="variant"):
        objs.pepper_asset(-1)


def test_collision_pieces_are_gpu_compatible_and_rest_where_the_meshes_do():
    """PhysX's GPU collision takes convex pieces of at most 64 vertices and 64 polygons; larger ones are
    re-simplified there (the CPU and the GPU sim would collide different shapes). Cooked by SAPIEN, as the
    scene builder loads them: every distractor piece has <= 64 vertices and <= 64 triangles (so <= 64 polygons)
    or is a hull left as it was (boxes, cylinders, random hulls: the mesh's own hull, <= 64 of both); spheres and
    capsules, 75-137 vertices before, are cut down; every piece's lowest point is its mesh's (the same resting
    height); the pepper's pieces cook to <= 64 vertices."""
    import sapien
    import trimesh

    from cvm_bench.tasks import objects as objs

    material = sapien.physx.PhysxMaterial(0.5, 0.5, 0.0)

    def cooked(f):
        shape = sapien.physx.PhysxCollisionShapeConvexMesh(f, np.ones(3), material)
        return len(shape.vertices), len(shape.triangles)

    reduced = set()
    for v in range(96):
        a = objs.distractor_asset(v)
        (piece,) = a.collision_files
        mesh, hull = trimesh.load(a.visual[0][0], force="mesh"), trimesh.load(piece, force="mesh")
        n_vert, n_tri = cooked(piece)
        own = trimesh.convex.convex_hull(mesh.vertices)
        if len(hull.vertices) == len(own.vertices):  # left as it was: GPU-compatible already
            assert a.kind in ("box", "cylinder", "hull") and n_vert <= 64 and objs._polygons(own) <= 64, (v, a.kind)
        else:
            reduced.add(a.kind)
            assert n_vert <= objs.GPU_HULL_POINTS and n_tri <= 64, (v, a.kind, n_vert, n_tri)
        assert hull.is_convex and hull.bounds[0, 2] == pytest.approx(mesh.bounds[0, 2], abs=1e-7), v
        assert a.rest_z == pytest.approx(-hull.bounds[0, 2], abs=1e-7)
    assert reduced == {"sphere", "capsule"}
    for v in range(0, 256, 16):
        assert all(cooked(f)[0] <= 64 for f in objs.pepper_asset(v).collision_files), v


def test_gpu_hull_keeps_small_hulls_and_cuts_large_ones_deterministically():
    import trimesh

    from cvm_bench.tasks.objects import gpu_hull

    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    assert np.allclose(np.sort(gpu_hull(box).vertices, axis=0), np.sort(box.vertices, axis=0))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.02)  # 642 vertices
    a, b = gpu_hull(ball), gpu_hull(ball.copy())
    assert len(a.vertices) == 32 and len(a.faces) <= 60 and a.is_convex
    assert np.array_equal(a.vertices, b.vertices)  # deterministic
    assert a.vertices[:, 2].min() == pytest.approx(ball.vertices[:, 2].min())  # the lowest vertex kept
    assert np.isin(a.vertices.round(9), ball.vertices.round(9)).all()  # a subset of the mesh's points
    # farthest-point sampling spreads them: the sphere sticks out of the piece by at most 15% of r (3 mm of 2 cm),
    # and the piece keeps over 80% of the volume
    outside = (ball.vertices @ a.face_normals.T - (a.triangles[:, 0] * a.face_normals).sum(axis=1)).max(axis=1)
    assert outside.max() < 0.15 * 0.02 and a.volume > 0.8 * ball.volume


@pytest.mark.parametrize(
    "task,seeds",
    [("CVM-Grasp-v1", [0, 1]), ("CVM-Handover-v1", [0]), ("CVM-TargetedHandover-v1", [0])],
)
def test_solver_succeeds(task, seeds):
    from cvm_bench.tasks.solutions import get_solver

    solve, env_kwargs = get_solver(task)
    env = gym.make(task, obs_mode="state", **env_kwargs)
    for seed in seeds:
        result = solve(env, seed)
        assert result["success"], (task, seed, result)
        # the one-pass CPU grasp check agrees with ManiSkill's Panda.is_grasping (here: one hand holds)
        base = env.unwrapped
        flags = base._grasp_flags([base.pepper])[:, 0, 0]
        reference = torch.cat(
            [base.left_agent.is_grasping(base.pepper), base.right_agent.is_grasping(base.pepper)]
        )
        assert torch.equal(flags, reference) and flags.any()
    env.close()


@pytest.mark.slow
def test_the_handover_solver_retries_a_missed_grasp_under_noise():
    """Closed loop: with the datasets' 1% action noise (episode 0 of `solve --seed 5000 --action-noise 0.01`; solver version 2)
    the right hand's first grasp misses; the solver sees it (the env's grasp flag), backs off, re-plans from
    the pepper's pose then and succeeds on the second try."""
    from cvm_bench.offline.datasets import NoisyActions
    from cvm_bench.tasks.solutions import get_solver

    solve, env_kwargs = get_solver("CVM-Handover-v1")
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

    env = FlattenActionSpaceWrapper(gym.make("CVM-Handover-v1", obs_mode="state", **env_kwargs))  # as solve does
    result = solve(NoisyActions(env, 0.01, seed=5000, first_episode=0), 5000)
    env.close()
    assert result["success"] and result["grasp_attempts_left"] == 1 and result["grasp_attempts_right"] == 2, result


@pytest.mark.gpu
@pytest.mark.parametrize("task", MANIP)
def test_gpu_batched(task):
    """num_envs=1024 on physx_cuda: reset, step, and a partial reset touches only its rows."""
    env = gym.make(task, num_envs=1024, sim_backend="physx_cuda", obs_mode="state")
    obs, _ = env.reset(seed=0)
    assert obs.shape[0] == 1024 and torch.isfinite(obs).all()
    for _ in range(3):
        obs, r, *_ = env.step(env.action_space.sample())
    assert torch.isfinite(r).all()
    base = env.unwrapped
    before = base.pepper.pose.p.clone()
    idx = torch.arange(0, 1024, 2, device=base.device)
    base.reset(options={"env_idx": idx})
    after = base.pepper.pose.p
    odd = torch.arange(1, 1024, 2, device=base.device)
    assert torch.allclose(before[odd], after[odd])
    assert not torch.allclose(before[idx], after[idx])
    env.close()


def _leaves(tree, prefix=""):
    """{"a/b/c": tensor} for a nested observation dict."""
    out = {}
    for k, v in tree.items():
        out.update(_leaves(v, f"{prefix}{k}/") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


@pytest.mark.parametrize("task", MANIP)
def test_visual_obs_carry_no_object_pose(task):
    """Egocentric modes: cameras + proprio only. Shifting every object changes the images, nothing else.

    Two envs play the same seeded episode; in one every object is moved 4 cm along x before both take
    the same (hold-still) step, which also syncs the moved poses to the renderer. rgb+depth: both visual
    modes' images in one pair of envs (the state part is the same in every visual mode).
    """
    obs_mode = "rgb+depth"
    envs = [_make(task, obs_mode=obs_mode) for _ in range(2)]
    for env in envs:
        env.reset(seed=4)
    moved = envs[1].unwrapped
    for actor in [moved.pepper, *moved.distractors]:
        p = actor.pose
        actor.set_pose(type(p).create_from_pq(p=p.p + torch.tensor([0.04, 0.0, 0.0]), q=p.q))
    hold = {uid: np.zeros(8, dtype=np.float32) for uid in moved.single_action_space.keys()}
    before, after = (_leaves(env.step(hold)[0]) for env in envs)
    cams = {"top_camera", "panda_wristcam-0-hand_camera", "panda_wristcam-1-hand_camera"}
    assert {k.split("/")[1] for k in before if k.startswith("sensor_data/")} == cams
    assert {k for k in before if k.startswith(("agent/", "extra/"))} == {
        *(f"agent/panda_wristcam-{i}/{q}" for i in (0, 1) for q in ("qpos", "qvel")),
        "extra/left_tcp_pose",
        "extra/right_tcp_pose",
    }
    assert before["agent/panda_wristcam-0/qpos"].shape == (1, 9)  # 7 joints + 2 gripper fingers
    for key, value in before.items():
        if not key.startswith("sensor_data/"):
            assert torch.equal(value, after[key]), f"{key} depends on the object poses"
    for image in ("rgb", "depth"):  # the objects did move, in view of the top camera
        top = f"sensor_data/top_camera/{image}"
        assert not torch.equal(before[top], after[top]), top
    for env in envs:
        env.close()


@pytest.mark.parametrize("task", ["CVM-Grasp-v1", pytest.param("CVM-TargetedHandover-v1", marks=pytest.mark.slow)])
def test_a_reset_clears_velocities_through_the_merged_objects_alone(task):
    """ManiSkill's _clear_sim_state writes every per-env actor (2 masked writes, host syncs on the GPU sim, per
    object per env: 18 N for TargetedHandover); ours writes the merged objects and the two arms, whatever N, and
    still leaves nothing moving after a reset."""
    import re

    env = gym.make(task, camera_size=CAM, obs_mode="state").unwrapped
    try:
        env.reset(seed=0)
        touched = env._velocity_cleared()
        names = [o.name for o in touched]
        assert len(touched) == 1 + len(env.distractors) + 2 and not any(re.search(r"-\d+$", n) for n in names[:-2])
        per_env = [k for k, a in env.scene.actors.items() if a.px_body_type == "dynamic"]
        assert len(per_env) == 1 + len(env.distractors)  # what ManiSkill's loop writes, times N on the GPU sim
        for _ in range(5):
            env.step(env.action_space.sample())
        env.reset(seed=1)
        for obj in [env.pepper, *env.distractors]:
            assert float(obj.linear_velocity.abs().max()) == 0.0 and float(obj.angular_velocity.abs().max()) == 0.0
        for art in env.scene.articulations.values():
            assert float(art.qvel.abs().max()) == 0.0
    finally:
        env.close()


@pytest.mark.parametrize("task", ["CVM-TargetedHandover-v1",
                                  pytest.param("CVM-RoomCoverage-Hard-v1", marks=pytest.mark.slow)])
def test_a_scene_build_makes_one_render_material_per_colour(task, monkeypatch):
    import sapien

    made = []
    real = sapien.render.RenderMaterial

    def counting(*a, **k):
        made.append(tuple(k.get("base_color", ())))
        return real(*a, **k)

    monkeypatch.setattr(sapien.render, "RenderMaterial", counting)
    kw = {"camera_size": CAM} if "Handover" in task else {"image_size": 16, "layout_seed": 0}
    env = gym.make(task, obs_mode="state", **kw)
    env.reset(seed=0)
    env.close()
    ours = [c for c in made if c]  # (the robots' own materials come from their URDF loader, not from here)
    assert ours and len(ours) == len(set(ours))  # never the same colour twice


def test_objects_are_built_apart_in_the_parking_row_off_the_table():
    """Before the first episode places them (when the GPU sim initialises), the pepper and the 8 distractor slots
    sit in the parking row on the floor: each farther from the next than their two radii (measured on every
    variant's collision hulls), clear of the table's footprint and of the arms' bases."""
    import trimesh

    from cvm_bench.tasks.bimanual import PARK_ROW_DX, BimanualPepperEnv, parked_xy
    from cvm_bench.tasks.objects import distractor_asset, pepper_asset

    def radius(asset):
        pts = np.concatenate([trimesh.load(f).vertices for f in asset.collision_files])
        return float(np.linalg.norm(pts[:, :2], axis=1).max())

    r_pepper = max(radius(pepper_asset(v)) for v in range(0, BimanualPepperEnv.PEPPER_VARIANTS, 8))
    r_dist = max(radius(distractor_asset(v)) for v in range(0, BimanualPepperEnv.DISTRACTOR_VARIANTS, 32))
    assert r_pepper + r_dist < PARK_ROW_DX and 2 * r_dist < PARK_ROW_DX

    env = gym.make("CVM-TargetedHandover-v1", obs_mode="state")
    try:
        u = env.unwrapped
        objects = [u.pepper, *u.distractors]
        assert len(objects) == 1 + u.MAX_DISTRACTORS
        xyz = np.array([a.initial_pose.p.numpy()[0] for a in objects])
        assert np.allclose(xyz[:, :2], [parked_xy(s) for s in range(-1, u.MAX_DISTRACTORS)], atol=1e-6)
        gaps = np.linalg.norm(xyz[:, None, :2] - xyz[None, :, :2], axis=-1) + np.eye(len(objects)) * 9
        assert gaps.min() >= PARK_ROW_DX - 1e-6  # no two overlap
        floor = -u.table_scene.table_height
        assert (xyz[:, 2] > floor).all() and (xyz[:, 2] < floor + 0.1).all()  # resting on the floor
        table = u.table_scene.table.get_first_collision_mesh(to_world_frame=True).bounds
        assert (xyz[:, 1] - r_pepper > table[1, 1] + 0.5).all()  # beyond the table's far edge
        for agent in u.agent.agents:
            base = agent.robot.initial_pose.p.numpy()[0]
            assert np.linalg.norm(xyz[:, :2] - base[:2], axis=1).min() > 1.5
    finally:
        env.close()
