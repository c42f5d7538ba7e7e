"""ManiSkill conformance of every cvm-bench task id (issue 15), on the CPU sim with tiny cameras.

The checks follow what ManiSkill's own ``tests/test_envs.py`` and ``tests/test_wrappers.py`` ask of
its tasks (written here for ours): seeded resets, every obs mode with and without ``CPUGymWrapper``,
control modes, flat and dict state round trips, reconfiguration, time limits, reward modes, render
modes, gymnasium vector envs, ``RecordEpisode`` (through ``cvm_bench.tasks.wrappers.BoxActionWrapper``;
the rover's in tests/tasks/test_room_coverage.py)
read back with ManiSkill's trajectory utilities, and a clear error for an unsupported robot.

Cost: every env that renders (a visual obs mode, a render mode, a video) sets up SAPIEN's renderer,
seconds of CPU each with lavapipe. The tasks of a family share one implementation (the bimanual
scene; the rover and its plan-built scene), so the rendering checks run in full on one task per
family, ``FULL`` (CVM-Grasp-v1, CVM-RoomCoverage-Easy-v1), and reduced on the others: the paper's
obs mode (manipulation ``rgb``) or the non-rendering ones (navigation ``depth`` is raycast), the
render modes' pictures from one env per task, a video for one task with clutter; the async vector env
runs once per action space kind (Dict, Discrete). Everything that does not render runs on all six ids.

Parametrised over the static table ``cvm_bench.tasks.LAZY_TASKS`` (no SAPIEN at collection);
``test_task_ids_from_registry`` holds it and the per-task facts below equal to ManiSkill's registry.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from cvm_bench.tasks import LAZY_TASKS

TASKS = sorted(LAZY_TASKS)
NAV_OBS_MODES = ("state", "state_dict", "none", "rgb", "depth", "rgbd")  # RoomCoverageEnv.SUPPORTED_OBS_MODES
REWARD_MODES = ("sparse", "dense", "normalized_dense", "none")
TINY = 16  # camera width = height (px)


def _registered(task: str):
    """ManiSkill's spec of ``task`` (imports the task modules: inside tests only, never at collection)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cvm_bench.tasks import load_task_modules

    load_task_modules()
    return REGISTERED_ENVS[task]


def _box_action_wrapper(env):
    from cvm_bench.tasks.wrappers import BoxActionWrapper

    return BoxActionWrapper(env)


def _is_nav(task: str) -> bool:
    return "RoomCoverage" in task


def _make(task: str, **kw):
    """gym.make with tiny cameras (sensor and human-render ones) and the state obs mode by default."""
    kw.setdefault("obs_mode", "state")
    kw.setdefault("image_size" if _is_nav(task) else "camera_size", TINY)
    if "render_mode" in kw:
        kw.setdefault("human_render_camera_configs", dict(width=32, height=32))
    return gym.make(task, **kw)


FULL = ("CVM-Grasp-v1", "CVM-RoomCoverage-Easy-v1")  # one task per family gets every rendering check


def _obs_modes(task: str) -> list[str]:
    if _is_nav(task):
        modes = list(NAV_OBS_MODES)
        return modes if task in FULL else [m for m in modes if m in ("state", "state_dict", "none", "depth")]
    # sensor_data = rgb + depth + segmentation + position, so rgbd and any texture mix are covered by it
    visual = ["rgb", "depth", "sensor_data", "pointcloud"] if task in FULL else ["rgb"]
    return ["state", "state_dict", "none", *visual]


def _leaves(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _leaves(v)
    else:
        yield tree


def _assert_equal(a, b, atol: float = 0.0):
    """Same observation tree; exactly, or within atol (a restored state recomputes link poses by FK)."""
    la, lb = list(_leaves(a)), list(_leaves(b))
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = torch.as_tensor(x), torch.as_tensor(y)
        assert x.shape == y.shape and (torch.equal(x, y) or torch.allclose(x.double(), y.double(), atol=atol))


def _actions(env, n: int, seed: int):
    space = env.action_space
    space.seed(seed)
    return [space.sample() for _ in range(n)]


def test_task_ids_from_registry():
    from cvm_bench.tasks import task_ids

    assert len(TASKS) == 6 and sorted(task_ids()) == TASKS and all(uid in gym.registry for uid in TASKS), TASKS
    for task in TASKS:  # the static facts the parametrisation uses
        cls = _registered(task).cls
        assert _is_nav(task) == (getattr(cls, "domain", "manipulation") == "navigation"), task
        if _is_nav(task):
            assert tuple(cls.SUPPORTED_OBS_MODES) == NAV_OBS_MODES, task


# ------------------------------------------------------------------------------ obs modes
def _check_visual(base, obs, batch: tuple[int, ...]):
    vis = base.obs_mode_struct.visual
    if base.obs_mode == "pointcloud":
        xyzw = obs["pointcloud"]["xyzw"]
        assert xyzw.shape[: len(batch)] == batch and xyzw.shape[-1] == 4 and xyzw.shape[-2] > 0
        return
    assert obs["sensor_data"], "a visual obs mode without camera data"
    if base.obs_mode == "sensor_data":  # ManiSkill's raw textures (Color, PositionSegmentation, ...)
        assert all(data and all(x.shape[: len(batch)] == batch for x in _leaves(data))
                   for data in obs["sensor_data"].values())
        return
    for cam, data in obs["sensor_data"].items():
        size = (*batch, TINY, TINY)
        if vis.rgb:
            assert tuple(data["rgb"].shape) == (*size, 3) and data["rgb"].dtype in (torch.uint8, np.uint8), cam
        if vis.depth:
            assert tuple(data["depth"].shape) == (*size, 1) and data["depth"].dtype in (torch.int16, np.int16), cam
        if vis.segmentation:
            assert tuple(data["segmentation"].shape) == (*size, 1), cam


@pytest.mark.parametrize("task,obs_mode", [(t, m) for t in TASKS for m in _obs_modes(t)])
def test_obs_modes_with_and_without_cpu_gym_wrapper(task, obs_mode):
    env = _make(task, obs_mode=obs_mode, max_episode_steps=5)
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    obs, rew, terminated, truncated, info = env.step(env.action_space.sample())
    assert all(isinstance(x, torch.Tensor) for x in _leaves(obs))
    assert isinstance(rew, torch.Tensor) and rew.dtype.is_floating_point and rew.shape == (1,)
    assert terminated.dtype == torch.bool and truncated.dtype == torch.bool and terminated.shape == (1,)
    if obs_mode == "state":
        assert obs.ndim == 2 and obs.shape[0] == 1 and torch.isfinite(obs).all()
    elif obs_mode == "state_dict":
        assert {"agent", "extra"} <= set(obs)
    elif obs_mode == "none":
        assert not list(_leaves(obs))
    else:
        _check_visual(base, obs, (1,))

    from mani_skill.utils.wrappers import CPUGymWrapper

    cpu = CPUGymWrapper(env)  # numpy in, numpy / Python scalars out, no batch axis (same env, no new reset)
    obs, rew, terminated, truncated, info = cpu.step(cpu.action_space.sample())
    assert all(isinstance(x, (np.ndarray, bool, float, int)) for x in _leaves(obs))
    assert isinstance(rew, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    assert all(isinstance(x, (np.ndarray, bool, float, int)) for x in _leaves(info))
    if obs_mode == "state":
        assert obs.ndim == 1
    elif obs_mode not in ("state_dict", "none"):
        _check_visual(base, obs, ())
    env.close()


# --------------------------------------------------- seeding, states, reconfiguration
@pytest.mark.parametrize("task", TASKS)
def test_seeded_resets_state_round_trips_and_reconfiguration(task):
    env = _make(task, max_episode_steps=4)
    base = env.unwrapped
    actions = _actions(env, 9, seed=1)
    obs, _ = env.reset(seed=2000)
    for a in actions[:3]:
        env.step(a)
    _assert_equal(obs, env.reset(seed=2000)[0])
    env.reset()
    _assert_equal(obs, env.reset(seed=2000)[0])
    assert not torch.equal(obs, env.reset(seed=2001)[0])

    # A seeded sequence across time-limit resets replays exactly. Unseeded resets draw from torch's
    # global generator unless enhanced_determinism (ManiSkill's rule; cvm-bench's VecEnv seeds every reset).
    seq = _make(task, max_episode_steps=4, enhanced_determinism=True)

    def play():
        out = [seq.reset(seed=7)[0]]
        for a in actions:
            o, _, terminated, truncated, _ = seq.step(a)
            out.append(o)
            if (terminated | truncated).any():
                out.append(seq.reset()[0])
        return out

    # Exact for every task but CVM-TargetedHandover-v1: there PhysX keeps contact-pair state of the
    # clutter from one episode to the next, so a replayed seeded episode's steps drift with the scene's
    # history (~1e-5 to 1e-3 after a few steps). Its reset observations are still exact.
    clutter = bool(getattr(base, "distractors", None))
    first_play, second_play = play(), play()
    assert len(first_play) == len(actions) + 1 + len(actions) // 4
    resets = {0, 5, 10}  # indices of the reset observations (max_episode_steps=4)
    for i, (o1, o2) in enumerate(zip(first_play, second_play, strict=True)):
        if not clutter or i in resets:
            _assert_equal(o1, o2)
    seq.close()

    env.reset(seed=5)
    for a in actions[:2]:
        env.step(a)
    flat, state_dict, before = base.get_state(), base.get_state_dict(), base.get_obs()
    assert isinstance(flat, torch.Tensor) and flat.ndim == 2 and flat.shape[0] == 1
    for a in actions[2:6]:
        env.step(a)
    base.set_state(flat)
    _assert_equal(before, base.get_obs(), atol=1e-5)
    for a in actions[2:6]:
        env.step(a)
    base.set_state_dict(state_dict)
    _assert_equal(before, base.get_obs(), atol=1e-5)

    first, info = env.reset(seed=3, options=dict(reconfigure=True))
    assert info["reconfigure"] is True
    env.step(actions[0])
    again, info = env.reset(seed=3, options=dict(reconfigure=True))
    assert info["reconfigure"] is True
    _assert_equal(first, again)
    env.close()

    env = _make(task, reconfiguration_freq=1)  # a fresh scene on every reset
    o1, info = env.reset(seed=11)
    assert info["reconfigure"] is True
    env.reset(seed=12)
    o2, info = env.reset(seed=11)
    assert info["reconfigure"] is True
    _assert_equal(o1, o2)
    env.close()


# ---------------------------------------------------------------------- control modes
def _control_modes(task: str) -> list[str]:
    if _is_nav(task):
        return ["se2_discrete", "se2_vel"]
    if task == "CVM-Grasp-v1":  # the Panda's full list (the same arms in all three tasks)
        return ["pd_joint_delta_pos", "pd_joint_pos", "pd_ee_delta_pos", "pd_ee_delta_pose", "pd_ee_pose",
                "pd_joint_target_delta_pos", "pd_ee_target_delta_pos", "pd_ee_target_delta_pose",
                "pd_joint_vel", "pd_joint_pos_vel", "pd_joint_delta_pos_vel"]
    return ["pd_joint_pos"]


@pytest.mark.parametrize("task", TASKS)
def test_control_modes(task):
    for mode in _control_modes(task):
        env = _make(task, control_mode=mode)
        base = env.unwrapped
        env.reset(seed=0)
        space = base.single_action_space
        if _is_nav(task):
            assert base.control_mode == mode
            assert isinstance(space, gym.spaces.Discrete if mode == "se2_discrete" else gym.spaces.Box)
        else:
            assert set(base.control_mode.values()) == {mode}
            assert isinstance(space, gym.spaces.Dict) and len(space) == 2
            if mode == "pd_joint_pos":  # the suites' mode: absolute targets, 7 joints + gripper per arm
                assert all(s.shape == (8,) for s in space.values())
        for a in _actions(env, 2, seed=0):
            _, rew, *_ = env.step(a)
            assert torch.isfinite(rew).all()
        env.close()


# -------------------------------------------------------------- rewards and time limits
@pytest.mark.parametrize("task,reward_mode", [(t, m) for t in TASKS for m in REWARD_MODES])
def test_reward_modes_and_time_limit(task, reward_mode):
    env = _make(task, reward_mode=reward_mode, max_episode_steps=3)
    env.reset(seed=0)
    for i, a in enumerate(_actions(env, 3, seed=0), start=1):
        _, rew, terminated, truncated, _ = env.step(a)
        assert isinstance(rew, torch.Tensor) and rew.dtype.is_floating_point and rew.shape == (1,), rew
        assert torch.isfinite(rew).all()
        if reward_mode == "normalized_dense":
            assert 0 <= rew.item() <= 1
        elif reward_mode == "sparse":
            assert rew.item() in (0.0, 1.0)
        elif reward_mode == "none":
            assert rew.item() == 0
        assert truncated.dtype == torch.bool and bool(truncated.item()) == (i == 3)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_default_time_limit_is_the_registered_one(task):
    registered = _registered(task).max_episode_steps
    assert gym.spec(task).max_episode_steps == registered
    env = _make(task)
    assert env.get_wrapper_attr("_max_episode_steps") == registered  # ManiSkill's batched TimeLimitWrapper
    env.close()


# ---------------------------------------------------------------------- render modes
@pytest.mark.parametrize("task", TASKS)
def test_render_modes(task):
    """Each render mode's picture from one env: render() of "all" (the rgb_array and sensors pictures in
    one), and the "rgb_array" and "sensors" pictures that render() returns in those modes (ManiSkill's render() only
    dispatches on render_mode to these methods), without a renderer set up per mode."""
    env = _make(task, render_mode="all")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    base = env.unwrapped
    pictures = {"all": env.render(), "rgb_array": base.render_rgb_array(), "sensors": base.render_sensors()}
    for mode, img in pictures.items():
        assert isinstance(img, torch.Tensor) and img.dtype == torch.uint8, (mode, type(img))
        assert img.ndim == 4 and img.shape[0] == 1 and img.shape[-1] == 3 and min(img.shape[1:3]) >= TINY, mode
        assert img.float().std() > 0, mode  # a picture, not a blank buffer
    env.close()


# ------------------------------------------------------------------- vector envs
# async: spawned workers cost ~10 s of imports each here, so once per action space kind (Dict, Discrete)
VECTOR_CASES = [(t, "sync") for t in TASKS] + [("CVM-Grasp-v1", "async"), ("CVM-RoomCoverage-Easy-v1", "async")]


@pytest.mark.parametrize("task,kind", VECTOR_CASES)
def test_gymnasium_vector_envs(task, kind):
    kwargs = dict(obs_mode="state", max_episode_steps=3, **{"image_size" if _is_nav(task) else "camera_size": TINY})

    def make_one():  # pickled by value (cloudpickle) into the spawned workers, hence the import inside
        import gymnasium as gym
        from mani_skill.utils.wrappers import CPUGymWrapper

        import cvm_bench  # noqa: F401  (registers the task ids in the worker)

        return CPUGymWrapper(gym.make(task, **kwargs))

    fns = [make_one, make_one]
    vec = gym.vector.SyncVectorEnv(fns) if kind == "sync" else gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, _ = vec.reset(seed=[0, 1])
        assert isinstance(obs, np.ndarray) and obs.shape[0] == 2 and not np.array_equal(obs[0], obs[1])
        for _ in range(3):
            obs, rew, terminated, truncated, _ = vec.step(vec.action_space.sample())
            assert obs.shape[0] == 2 and rew.shape == (2,) and np.issubdtype(rew.dtype, np.floating)
        assert truncated.all()  # third step: the time limit, in both workers
    finally:
        vec.close()


# ---------------------------------------------------------------- RecordEpisode
# Dict actions with clutter (the bimanual scene's fullest case; Grasp and Handover record through the same
# wrapper); the Discrete rover's recording is tests/tasks/test_room_coverage.py's (its plan as JSON kwargs too).
@pytest.mark.parametrize("task", ["CVM-TargetedHandover-v1"])
def test_record_episode_video_and_trajectory(task, tmp_path):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset
    from mani_skill.utils.io_utils import load_json
    from mani_skill.utils.wrappers import RecordEpisode

    env = _make(task, render_mode="rgb_array", max_episode_steps=3)
    env = RecordEpisode(_box_action_wrapper(env), output_dir=str(tmp_path), trajectory_name="traj",
                        save_video=True, save_trajectory=True, video_fps=10, info_on_video=False)
    env.reset(seed=0)
    taken = []
    for a in _actions(env, 5, seed=0):
        taken.append(a)
        _, _, terminated, truncated, _ = env.step(a)
        if (terminated | truncated).any():
            env.reset()
    env.close()

    data = ManiSkillTrajectoryDataset(str(tmp_path / "traj.h5"))
    meta = load_json(str(tmp_path / "traj.json"))
    assert data.env_id == meta["env_info"]["env_id"] == task
    lengths = [ep["elapsed_steps"] for ep in meta["episodes"]]
    assert sum(lengths) == len(data) == 5 and lengths[0] == 3
    assert np.allclose(data.actions, np.stack(taken).astype(np.float32))
    videos = sorted(tmp_path.glob("*.mp4"))
    assert len(videos) == len(lengths) and all(v.stat().st_size > 0 for v in videos)
    import imageio.v3 as iio

    frames = iio.imread(videos[0], plugin="pyav") if _has_pyav() else iio.imread(videos[0])
    assert len(frames) == lengths[0] + 1  # the reset frame, then one per step


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


# -------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("task", TASKS)
def test_unsupported_robot_uids_is_a_clear_error(task):
    with pytest.raises(ValueError, match=r"unsupported robot_uids 'panda'; supported: "):
        gym.make(task, robot_uids="panda")


@pytest.mark.parametrize("task", TASKS)
def test_bad_actions_are_value_errors(task):
    env = _make(task)
    env.reset(seed=0)
    space = env.unwrapped.single_action_space
    good = _actions(env, 1, seed=0)[0]
    if isinstance(space, gym.spaces.Dict):
        nan = {k: np.full_like(v, np.nan) for k, v in good.items()}
        inf = {k: np.full_like(v, np.inf) for k, v in good.items()}
        wrong = {k: np.zeros(3, dtype=np.float32) for k in good}
    elif isinstance(space, gym.spaces.Discrete):
        nan, inf, wrong = np.float32(np.nan), np.float32(np.inf), np.zeros(3, dtype=np.int64)
        for bad in (space.n, -1, 2.5):
            with pytest.raises(ValueError, match="not an integer in range"):
                env.step(bad)
    else:
        nan, inf = np.full(space.shape, np.nan, np.float32), np.full(space.shape, np.inf, np.float32)
        wrong = np.zeros(space.shape[0] + 1, dtype=np.float32)
    for bad in (nan, inf):
        with pytest.raises(ValueError, match="NaN or inf|not an integer"):
            env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(wrong)
    flat = _box_action_wrapper(env)
    with pytest.raises(ValueError, match="BoxActionWrapper.*NaN or inf"):
        flat.step(np.full(flat.single_action_space.shape, np.nan, np.float32))
    env.close()


@pytest.mark.parametrize("task", ["CVM-Grasp-v1", "CVM-RoomCoverage-Easy-v1"])
def test_box_action_wrapper_drives_the_same_actions(task):
    """The flat action through the wrapper and the native action give the same step."""
    native, flat = _make(task), _box_action_wrapper(_make(task))
    native.reset(seed=0)
    flat.reset(seed=0)
    space = native.unwrapped.single_action_space
    for a in _actions(flat, 3, seed=0):
        if isinstance(space, gym.spaces.Dict):
            n = {"panda_wristcam-0": a[:8], "panda_wristcam-1": a[8:]}
        else:
            n = np.array([int(np.rint(a[0]))])
        o1, r1, *_ = native.step(n)
        o2, r2, *_ = flat.step(a)
        assert torch.equal(o1, o2) and torch.equal(r1, r2)
    native.close()
    flat.close()

