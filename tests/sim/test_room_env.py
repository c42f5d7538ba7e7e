"""The torch room-coverage simulator as a user meets it: gym.make, the same task as the ManiSkill env, batching.

The ManiSkill comparisons build one CPU env per tier (a few seconds each); everything else runs the torch
simulator alone, with N > 1 envs.
"""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import cvm_bench  # noqa: F401  (registers the ids)
from cvm_bench.agents.env_worker import episode_seed as host_episode_seed
from cvm_bench.seeding import episode_seed, uniforms

TIERS = ("CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1")


def torch_env(task="CVM-RoomCoverage-Easy-v1", **kw):
    kw.setdefault("device", "cpu")
    return gym.make(task, sim_backend="torch", **kw)


def shapes(o):
    return {k: shapes(v) for k, v in o.items()} if isinstance(o, dict) else (tuple(o.shape[1:]), o.dtype)


# ------------------------------------------------------------------ seeds
def test_device_episode_seeds_equal_the_host_function():
    rng = np.random.default_rng(0)
    for run in (0, 7, 2**31 - 1):
        for purpose in ("train", "eval"):
            i, k = rng.integers(0, 10_000, 300), rng.integers(0, 10**7, 300)
            dev = episode_seed(run, purpose, torch.from_numpy(i), torch.from_numpy(k)).numpy()
            assert np.array_equal(dev, host_episode_seed(run, purpose, i, k))


def test_uniforms_are_pure_functions_of_the_seed():
    s = torch.tensor([3, 3, 9])
    u = uniforms(s, 6)
    assert torch.equal(u[0], u[1]) and not torch.equal(u[0], u[2])
    assert torch.equal(uniforms(s[2:], 6)[0], u[2])  # whichever seeds draw beside it
    big = uniforms(torch.arange(20000), 2)
    assert 0.0 <= float(big.min()) and float(big.max()) < 1.0 and abs(float(big.mean()) - 0.5) < 0.01


# ------------------------------------------------------------------ the same task as ManiSkill
@pytest.mark.parametrize("task", TIERS)
def test_same_layout_start_goal_obs_and_info_as_maniskill(task):
    """One torch batch of 3 envs against a ManiSkill env reset with each env's seed: the same plan, start,
    heading, goal, observation structure and info keys."""
    t = torch_env(task, num_envs=3, obs_mode="depth", image_size=32, reconfiguration_freq=1)  # layouts from the seeds
    ot, it = t.reset(seed=11)
    tu = t.unwrapped
    seeds = tu.episode_seeds.tolist()
    assert seeds[0] == 11
    m = gym.make(task, obs_mode="depth", image_size=32, sim_backend="cpu")
    try:
        for i in (0, 2):
            om, im = m.reset(seed=seeds[i])
            mu = m.unwrapped
            assert mu.plans[0].to_dict() == tu.plans[i].to_dict()
            assert torch.allclose(mu._start[0], tu._start[i]) and torch.allclose(mu._goal[0], tu._goal[i])
            assert abs(float(mu._pose[0, 2]) - float(tu._pose[i, 2])) < 1e-6  # the start heading
            assert abs(float(im["coverage"][0]) - float(it["coverage"][i])) < 1e-6  # the first view
            sm, st = shapes(om), shapes(ot)
            assert sm == st
        _, _, _, _, im = m.step(m.action_space.sample())
        _, _, _, _, it = t.step(t.action_space.sample())
        assert set(im) <= set(it) and {k for k in it if "final" not in k} == set(im)
    finally:
        m.close()


def test_state_observation_matches_maniskill_layout():
    t = torch_env(obs_mode="state", layout_seed=0)
    m = gym.make("CVM-RoomCoverage-Easy-v1", obs_mode="state", layout_seed=0, sim_backend="cpu")
    try:
        om, _ = m.reset(seed=4)
        ot, _ = t.reset(seed=4)
        assert om.shape == ot.shape == (1, 46)
        # pose (5) and goal vector (4) agree at the start; velocities are zero in both
        assert torch.allclose(om[:, :5], ot[:, :5], atol=1e-4) and torch.allclose(om[:, 9:13], ot[:, 9:13], atol=1e-4)
        assert torch.allclose(om[:, 13:], ot[:, 13:], atol=2e-3)  # floor and the 360-degree scan
    finally:
        m.close()


# ------------------------------------------------------------------ batching, resets, seeds
def test_auto_reset_is_masked_and_each_episode_follows_its_seed():
    n = 4
    env = torch_env(num_envs=n, max_episode_steps=7, layout_seed=1)
    u = env.unwrapped
    env.reset(seed=5, options=dict(purpose="eval"))
    expect = host_episode_seed(5, "eval", np.arange(n), np.zeros(n, dtype=np.int64))
    assert u.episode_seeds.tolist() == expect.tolist()
    starts = [u._start.clone()]
    for t in range(7 * 3):
        obs, rew, term, trunc, info = env.step(torch.zeros(n, dtype=torch.long))  # stand still
        if (t + 1) % 7 == 0:
            assert bool(trunc.all()) and torch.equal(info["_final_info"], trunc | term)
            starts.append(u._start.clone())
        else:
            assert not bool(trunc.any())
    assert u.episode_counters.tolist() == [3] * n
    assert u.episode_seeds.tolist() == host_episode_seed(5, "eval", np.arange(n), np.full(n, 3)).tolist()
    assert not torch.equal(starts[0], starts[1])  # new episodes, new starts
    recs = u.last_episode_records()
    assert all(r is not None and len(r["trajectory"]) == 8 for r in recs)  # start row + 7 steps
    some = u.last_episode_records([n - 1, 0])  # only the envs asked for are built (the evaluator's finishing ids)
    assert some[0] == recs[0] and some[n - 1] == recs[n - 1] and all(r is None for r in some[1:n - 1])


def test_cpu_index_resets_equal_the_device_masked_writes():
    """On the CPU the ended envs' maps and records are rewritten by index; on an accelerator by masked writes
    over all N (no host sync). Forced onto the masked path, a CPU env must play and record the same."""
    runs = []
    for sync_free in (True, False):
        env = torch_env(num_envs=5, max_episode_steps=9, layout_seed=2)
        u = env.unwrapped
        env.reset(seed=3)
        u._sync_free = sync_free
        g = torch.Generator().manual_seed(0)
        out = []
        for t in range(40):
            if t == 4:  # staggered episodes: env 2 alone starts over mid-way
                env.reset(options=dict(env_idx=torch.tensor([2])))
            obs, rew, term, trunc, info = env.step(torch.randint(0, 7, (5,), generator=g))
            out.append((obs.clone(), rew.clone(), info["coverage"].clone(), u.coverage_map.fog.clone()))
        runs.append((out, u.last_episode_records()))
    (a, rec_a), (b, rec_b) = runs
    assert all(all(torch.equal(x, y) for x, y in zip(sa, sb)) for sa, sb in zip(a, b))
    assert rec_a == rec_b and all(r is not None for r in rec_a)


def test_partial_reset_touches_only_its_envs():
    env = torch_env(num_envs=3, layout_seed=0)
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(5):
        env.step(torch.tensor([1, 3, 1]))
    pose, cov = u._pose.clone(), u.coverage_map.fraction.clone()
    env.reset(options=dict(env_idx=torch.tensor([1])))
    assert torch.equal(u._pose[[0, 2]], pose[[0, 2]]) and torch.equal(u.coverage_map.fraction[[0, 2]], cov[[0, 2]])
    assert u.elapsed_steps.tolist() == [5, 0, 5]
    with pytest.raises(RuntimeError, match="partial reset and reconfigure"):
        env.reset(options=dict(env_idx=[0], reconfigure=True))


def test_env_i_plays_the_same_whatever_the_batch_size():
    """Env i's episodes depend on (seed, i, k) only: a batch of 2 reproduces the first 2 envs of a batch of 5."""
    def run(n):
        env = torch_env(num_envs=n, max_episode_steps=20, obs_mode="depth", image_size=16)
        obs, _ = env.reset(seed=3, options=dict(purpose="train"))
        g = torch.Generator().manual_seed(0)
        acts = torch.randint(0, 7, (45, 5), generator=g)
        out = []
        for t in range(45):
            obs, rew, term, trunc, info = env.step(acts[t, :n])
            out.append((obs["extra"]["scan"][:2].clone(), info["coverage"][:2].clone()))
        return out
    for (sa, ca), (sb, cb) in zip(run(2), run(5)):
        assert torch.equal(sa, sb) and torch.equal(ca, cb)


def test_state_dict_round_trip_continues_bit_for_bit():
    env = torch_env(num_envs=3, max_episode_steps=15, obs_mode="depth", image_size=16, layout_pool=[0, 1, 2],
                    reconfiguration_freq=1)
    u = env.unwrapped
    env.reset(seed=2, options=dict(purpose="train"))
    acts = torch.randint(0, 7, (40, 3), generator=torch.Generator().manual_seed(1))
    for t in range(10):
        env.step(acts[t])
    snap = u.get_state_dict()
    first = [env.step(acts[t])[0]["extra"]["scan"].clone() for t in range(10, 40)]
    u.set_state_dict(snap)
    again = [env.step(acts[t])[0]["extra"]["scan"].clone() for t in range(10, 40)]
    assert all(torch.equal(a, b) for a, b in zip(first, again))


def test_rewards_per_mode():
    out = {}
    for mode in ("sparse", "dense", "normalized_dense", "none"):
        env = torch_env(num_envs=4, reward_mode=mode, layout_seed=0)
        env.reset(seed=1)
        rs = torch.stack([env.step(torch.full((4,), 3))[1] for _ in range(10)])  # turning reveals floor
        out[mode] = rs
    assert out["none"].abs().sum() == 0 and out["sparse"].dtype == torch.float32 and out["sparse"].sum() == 0
    assert float(out["dense"].min()) >= 0 and float(out["dense"].max()) <= 2.0 and float(out["dense"].sum()) > 0
    assert torch.allclose(out["normalized_dense"], out["dense"] / 3.0)


def test_success_when_the_goal_is_under_the_rover():
    env = torch_env(num_envs=2, layout_seed=0, success_hold_steps=3)
    u = env.unwrapped
    env.reset(seed=0)
    goal = torch.cat([u._pose[:, :2], u._pose[:, 3:4]], 1)
    goal[1, 0] += 3.0  # env 1's goal is far away
    u.set_goal(goal)
    for _t in range(3):
        _, rew, term, _, info = env.step(torch.zeros(2, dtype=torch.long))
    assert term.tolist() == [True, False] and rew.tolist() == [1.0, 0.0]
    assert u.last_episode_records()[0]["success"] is True  # auto-reset recorded it


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs, match", [
    (dict(sim_backend="bogus"), "unknown sim_backend 'bogus'"),
    (dict(sim_backend="torch", obs_mode="pointcloud"), "unknown obs_mode 'pointcloud'.*valid: state"),
    (dict(sim_backend="torch", device="cuda:7"), "device 'cuda:7' does not exist.*valid"),
    (dict(sim_backend="torch", device="warp-drive"), "not a torch device"),
    (dict(sim_backend="torch", num_envs=0), "num_envs=0; must be an integer >= 1"),
    (dict(sim_backend="torch", sensor_configs={}), "unsupported argument.*sensor_configs"),
    (dict(sim_backend="torch", reward_mode="shaped"), "unknown reward_mode 'shaped'"),
])
def test_bad_arguments_get_named_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("CVM-RoomCoverage-Easy-v1", **kwargs)


def test_manipulation_on_the_torch_backend_is_refused():
    with pytest.raises(ValueError, match="room-coverage tasks only.*CVM-Grasp-v1"):
        gym.make("CVM-Grasp-v1", sim_backend="torch")


def test_bad_actions_get_named_errors():
    env = torch_env(num_envs=2, layout_seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="not an integer in range"):
        env.step(torch.tensor([0, 9]))
    cont = torch_env(num_envs=2, layout_seed=0, control_mode="se2_vel")
    cont.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        cont.step(torch.tensor([[0.0, math.nan], [0.0, 0.0]]))


def test_time_limit_from_gym_make():
    env = torch_env(num_envs=2, layout_seed=0, max_episode_steps=4)
    assert env.unwrapped.max_episode_steps == 4
    env.reset(seed=0)
    truncs = [bool(env.step(torch.zeros(2, dtype=torch.long))[3].all()) for _ in range(4)]
    assert truncs == [False, False, False, True]


def test_imports_neither_sapien_nor_maniskill():
    code = ("import sys, torch, gymnasium as gym, cvm_bench\n"
            "e = gym.make('CVM-RoomCoverage-Hard-v1', num_envs=2, sim_backend='torch', device='cpu', obs_mode='rgbd', "
            "image_size=16)\n"
            "o, _ = e.reset(seed=0)\n"
            "e.step(torch.tensor([1, 2]))\n"
            "assert o['sensor_data']['rover_camera']['rgb'].dtype == torch.uint8\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('sapien', 'mani_skill')]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)


@pytest.mark.gpu
def test_cuda_batch_steps_without_host_syncs():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    env = gym.make("CVM-RoomCoverage-Easy-v1", num_envs=256, sim_backend="torch", device="cuda", obs_mode="depth",
                   image_size=32, max_episode_steps=16, layout_seed=0)
    env.reset(seed=0)
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(40):  # crosses two auto-resets of the whole batch
            obs, rew, term, trunc, info = env.step(torch.randint(0, 7, (256,), device="cuda"))
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert obs["sensor_data"]["rover_camera"]["depth"].device.type == "cuda"
    assert float(info["coverage"].mean()) > 0


def test_partial_resets_do_not_grow_the_trajectory_buffers(monkeypatch):
    """Envs reset one at a time (a GPU batch's partial resets): the host-side length bound overstates, but the
    buffers grow only for an episode that is really that long."""
    from cvm_bench.tasks.room_records import EpisodeRecords

    monkeypatch.setattr(EpisodeRecords, "TRAJECTORY_CAPACITY", 8)
    env = gym.make("CVM-RoomCoverage-Easy-v1", num_envs=2, sim_backend="torch", device="cpu", auto_reset=False,
                   layout_seed=0, obs_mode="state").unwrapped
    env.reset(seed=0)
    for t in range(40):
        env.step(torch.zeros(2, dtype=torch.long))
        if t % 3 == 2:
            env.reset(options={"env_idx": [t % 2]})  # one env at a time: never both
    assert env._traj.shape[1] == 8 and int(env._traj_len.max()) < 8  # episodes of at most 6 steps
    for _ in range(12):  # one really long episode: the buffer grows for it
        env.step(torch.zeros(2, dtype=torch.long))
    longest = int(env._traj_len.max())  # about 17 rows now
    assert longest < env._traj.shape[1] <= 2 * longest and len(env.last_episode_records() or []) == 2
    env.close()
