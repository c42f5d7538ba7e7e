"""Seeded episodes of the VecEnv on the real CPU sim: same seed -> same numbers in every vector
mode, auto-resets included; state_dict/load_state_dict continue bit-exactly; ignore_terminations."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from cvm_bench.agents.env_worker import PrivateRng, episode_seed
from cvm_bench.agents.envs import VecEnv, build_vec_env

HORIZON = 20  # short episodes: the runs below span many auto-resets
STEPS = 200


def _actions(env: VecEnv, steps: int, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    if env.discrete:
        return [torch.randint(0, env.num_actions, (env.num_envs,), generator=g) for _ in range(steps)]
    return [torch.rand((env.num_envs, *env.action_shape), generator=g) * 2 - 1 for _ in range(steps)]


def _play(env: VecEnv, actions: list[torch.Tensor], obs=None) -> list[torch.Tensor]:
    """One row per step: next obs, final obs, reward, terminated, truncated (all (N, ...) floats)."""
    rows = [] if obs is None else [obs["state"].clone()]
    for a in actions:
        r = env.step(a)
        rows.append(torch.cat([r.obs["state"], r.final_obs["state"], r.reward[:, None],
                               r.terminated[:, None].float(), r.truncated[:, None].float()], dim=1))
    return rows


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


def test_episode_seed_is_a_pure_function_with_distinct_streams():
    assert episode_seed(3, "train", 1, 7) == episode_seed(3, "train", 1, 7)
    grid = episode_seed(3, "train", np.arange(4)[:, None], np.arange(50)[None, :])
    assert grid.shape == (4, 50) and grid[2, 9] == episode_seed(3, "train", 2, 9)
    assert len(np.unique(grid)) == grid.size and grid.min() >= 0 and grid.max() < 2**31
    others = {episode_seed(4, "train", 2, 9), episode_seed(3, "eval", 2, 9), episode_seed(-3, "train", 2, 9)}
    assert grid[2, 9] not in others and len(others) == 3
    with pytest.raises(ValueError, match=r"unknown purpose 'test'; valid values: train, eval"):
        episode_seed(0, "test", 0, 0)
    with pytest.raises(ValueError, match="episode=-1"):
        episode_seed(0, "train", 0, -1)


def test_private_rng_isolates_the_process_generators():
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    a, b = PrivateRng(7), PrivateRng(7)
    with a.active():
        drawn_a = (torch.rand(2), np.random.rand(2), random.random())
    with b.active():
        drawn_b = (torch.rand(2), np.random.rand(2), random.random())
    # the outer stream is untouched by the envs' draws (and by creating them)
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]) and got[2] == expected[2]
    assert torch.equal(drawn_a[0], drawn_b[0]) and np.array_equal(drawn_a[1], drawn_b[1]) and drawn_a[2] == drawn_b[2]
    with a.active():  # and each env's own stream continues where it stopped
        assert not torch.equal(torch.rand(2), drawn_a[0])


@pytest.mark.parametrize("num_envs", [2])  # async workers in training: test_determinism's runs
def test_same_seed_same_numbers_in_sync_and_async_across_auto_resets(num_envs):
    kw = dict(num_envs=num_envs, env_kwargs={"max_episode_steps": HORIZON}, seed=11)
    cut = 2 * HORIZON + 7  # mid-episode, after two auto-resets
    runs, states = {}, {}
    for name, vector in (("sync_a", "sync"), ("sync_b", "sync"), ("async", "async")):
        env = build_vec_env("PushCube-v1", vector=vector, **kw)
        acts = _actions(env, STEPS, 0)
        obs = env.reset()
        runs[name] = _play(env, acts[:cut], obs=obs)
        states[name] = env.state_dict()
        runs[name] += _play(env, acts[cut:])
        assert env.episode_counters.tolist() == [STEPS // HORIZON] * num_envs  # every auto-reset counted
        if name == "async":
            # the sync run's state, rebuilt inside the async workers (replay via set_attr/call), in envs
            # whose own history differs: continues exactly as the sync run did
            obs = env.load_state_dict(states["sync_a"])
            assert torch.equal(obs["state"], runs["sync_a"][cut][:, : obs["state"].shape[1]])
            assert _same(_play(env, acts[cut:]), runs["sync_a"][cut + 1:])
        env.close()
    assert _same(runs["sync_a"], runs["sync_b"])
    assert _same(runs["sync_a"], runs["async"])  # the workers' generators are private: modes agree
    assert states["sync_a"]["episode"] == [2] * num_envs and all(len(a) == 7 for a in states["sync_a"]["actions"])
    assert all(torch.equal(a, b) for a, b in zip(states["sync_a"]["actions"], states["async"]["actions"]))
    # the runs really were random and spanned resets: the reset observations differ per env and episode
    first = torch.stack([runs["sync_a"][t][:, :35] for t in range(HORIZON, STEPS + 1, HORIZON)])
    assert first[:, :, 25:35].flatten(0, 1).unique(dim=0).shape[0] == first.shape[0] * num_envs
    env = build_vec_env("PushCube-v1", vector="sync", **{**kw, "seed": 12})
    other = _play(env, _actions(env, 5, 0), obs=env.reset())
    env.close()
    assert not torch.equal(other[0], runs["sync_a"][0])


@pytest.mark.parametrize("vector, num_envs, task", [
    ("sync", 4, "PushCube-v1"), ("auto", 1, "PushCube-v1"),
    ("sync", 2, "CVM-RoomCoverage-Easy-v1"),
])
def test_state_dict_then_fresh_env_continues_identically(vector, num_envs, task):
    env_kwargs, obs_mode = {"max_episode_steps": HORIZON}, "state"
    if "RoomCoverage" in task:  # egocentric depth: dict observations come back from the workers
        env_kwargs.update(layout_seed=0, reward_mode="dense", image_size=32)
        obs_mode = "depth"
    kw = dict(num_envs=num_envs, vector=vector, obs_mode=obs_mode, env_kwargs=env_kwargs, seed=5)
    env = build_vec_env(task, **kw)
    acts = _actions(env, 2 * HORIZON + 40, 1)
    cut = HORIZON + 7  # mid-episode, after an auto-reset
    env.reset()
    _play(env, acts[:cut])
    state = env.state_dict()
    assert state["episode"] == [1] * num_envs and all(len(a) == 7 for a in state["actions"])
    rest = _play(env, acts[cut:])
    env.close()
    fresh = build_vec_env(task, **kw)
    obs = fresh.load_state_dict(state)
    assert fresh.spec is not None and set(obs) == set(fresh.spec.obs_shapes)
    assert all(v.shape == (num_envs, *fresh.spec.obs_shapes[k]) for k, v in obs.items())
    again = _play(fresh, acts[cut:])
    fresh.close()
    assert _same(rest, again)
    with pytest.raises(ValueError, match="state has seed=5, this env has seed=6"):
        build_vec_env(task, **{**kw, "seed": 6}).load_state_dict(state)


def test_reset_episode_counters_replays_the_same_episodes():
    env = build_vec_env("PushCube-v1", num_envs=2, vector="sync", env_kwargs={"max_episode_steps": 5}, seed=2, purpose="eval")
    acts = _actions(env, 12, 3)
    first = _play(env, acts, obs=env.reset())
    assert env.episode_counters.tolist() == [2, 2]
    env.reset_episode_counters()
    second = _play(env, acts, obs=env.reset())
    env.close()
    assert _same(first, second)


@pytest.mark.parametrize("vector, num_envs", [("auto", 1), ("sync", 2)])
def test_ignore_terminations_keeps_rewards_and_success_but_not_the_ending(vector, num_envs):
    # a goal radius that covers the whole floor: success after one held step, from the first step on
    easy = {"max_episode_steps": 6, "layout_seed": 0, "success_radius": 1000.0, "success_hold_steps": 1}
    results = {}
    for ignore in (False, True):
        env = build_vec_env("CVM-RoomCoverage-Easy-v1", num_envs=num_envs, vector=vector, env_kwargs=easy, seed=1,
                     ignore_terminations=ignore)
        env.reset()
        results[ignore] = [env.step(torch.ones(num_envs, dtype=torch.long)) for _ in range(12)]
        env.close()
    kept, cut = results[True], results[False]
    for r in kept + cut:
        assert r.info["success"].all() and (r.reward == 1.0).all()  # sparse: 1.0 at success, in both modes
    assert all(r.terminated.all() for r in cut)  # success ends every episode ...
    assert not any(r.terminated.any() for r in kept)  # ... unless terminations are ignored:
    assert [bool(r.truncated.all()) for r in kept] == [t % 6 == 5 for t in range(12)]  # time limit only
    torch.testing.assert_close(kept[0].final_obs["state"], cut[0].final_obs["state"], rtol=0, atol=0)


def test_batch_partial_reset_path_is_seeded_per_env_on_the_cpu_sim():
    # the GPU batch's per-env partial reset, run on a one-env CPU batch: the same (env, episode)
    # always starts the same way, another episode starts differently
    env = build_vec_env("PushCube-v1", num_envs=1, env_kwargs={"max_episode_steps": 5}, seed=8)
    env.reset()
    idx, starts = np.array([0]), []
    for k in (3, 4, 3):
        env._episode[:] = k
        starts.append(torch.as_tensor(env._partial_reset(torch.tensor([0]), idx)).clone())
        assert env.env.base_env._episode_seed[0] == episode_seed(8, "train", 0, k)
        env.step(torch.rand(1, 8))  # the sim moves on between resets
    env.close()
    assert torch.equal(starts[0], starts[2]) and not torch.equal(starts[0], starts[1])


@pytest.mark.parametrize("task, vector, num_envs", [
    ("CVM-RoomCoverage-Easy-v1", "auto", 1), ("CVM-Grasp-v1", "auto", 1), ("PushCube-v1", "sync", 2),
])
def test_envs_never_draw_from_the_callers_generators(task, vector, num_envs):
    # evaluation envs live in the trainer's process: their resets and steps must not move its streams
    env = build_vec_env(task, num_envs=num_envs, vector=vector, env_kwargs={"max_episode_steps": 4}, seed=1)
    random.seed(1)
    np.random.seed(1)
    torch.manual_seed(1)
    before = (random.getstate(), np.random.get_state()[1].copy(), torch.get_rng_state().clone())
    env.reset()
    for _ in range(9):  # two auto-resets
        env.step(torch.zeros(num_envs, dtype=torch.long) if env.discrete else torch.zeros(num_envs, *env.action_shape))
    counters = env.episode_counters
    env.close()
    assert counters.tolist() == [2] * num_envs
    assert random.getstate() == before[0] and np.array_equal(np.random.get_state()[1], before[1])
    assert torch.equal(torch.get_rng_state(), before[2])


@pytest.mark.gpu
def test_gpu_batch_resets_draw_a_new_seeded_state_per_env_and_episode():
    kw = dict(num_envs=16, sim_backend="physx_cuda", env_kwargs={"max_episode_steps": 5}, seed=4)
    firsts = []
    for _ in range(2):
        env = build_vec_env("PushCube-v1", **kw)
        assert env.kind == "maniskill"
        obs = [env.reset()["state"]]
        for _ in range(15):
            res = env.step(torch.zeros(16, *env.action_shape, device=env.device))
            if bool(res.truncated.all()):
                obs.append(res.obs["state"])
        assert env.episode_counters.tolist() == [3] * 16
        env.close()
        firsts.append(torch.stack(obs).cpu())
    scene = firsts[0][:, :, 25:35].flatten(0, 1)
    assert scene.unique(dim=0).shape[0] == scene.shape[0]  # no two (env, episode) starts alike
    torch.testing.assert_close(firsts[0], firsts[1], atol=1e-4, rtol=0)  # resets are seeded
