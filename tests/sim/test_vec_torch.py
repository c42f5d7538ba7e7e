"""The torch simulator behind the trainers: the TorchVecEnv kind, a training run, evaluation and records."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cvm_bench.agents.envs import build_vec_env
from cvm_bench.seeding import host_episode_seed

EASY = "CVM-RoomCoverage-Easy-v1"


def vec(n=3, **kw):
    kw.setdefault("env_kwargs", dict(layout_seed=0, max_episode_steps=12))
    return build_vec_env(EASY, num_envs=n, sim_backend="torch", device="cpu", seed=4, **kw)


def test_contract_shapes_metrics_and_counters():
    v = vec(obs_mode="egocentric")
    assert v.kind == "torch" and v.discrete and v.num_actions == 7 and v.max_episode_steps == 12
    obs = v.reset()
    assert set(obs) == {"state"} and obs["state"].shape == (3, 4 + 32 + 1 + 2)
    assert [m.name for m in v.metrics] == ["success_once", "success_at_end", "coverage", "revealed_area_m2"]
    for _ in range(12):
        res = v.step(torch.ones(3, dtype=torch.long))
    assert bool(res.truncated.all()) and set(res.info) == {"success", "coverage", "revealed_area_m2"}
    assert res.info["success"].dtype == torch.bool and res.info["coverage"].dtype == torch.float32
    # final_obs is the finished episode's last observation, obs the next episode's first
    assert not torch.equal(res.final_obs["state"], res.obs["state"])
    assert v.episode_counters.tolist() == [1, 1, 1]
    recs = v.episode_records()
    assert len(recs) == 3 and all(r["task"] == EASY and len(r["trajectory"]) == 13 for r in recs)


def test_episode_seeds_follow_the_run_schedule():
    v = vec(purpose="eval")
    v.reset()
    seeds = v.env.episode_seeds.tolist()
    assert seeds == host_episode_seed(4, "eval", np.arange(3), np.zeros(3, dtype=np.int64)).tolist()


def test_same_start_and_goal_as_the_maniskill_cpu_vector_env():
    """(seed, env, episode) fixes the episode on both backends: the records of the first episodes agree."""
    kw = dict(env_kwargs=dict(layout_seed=0, max_episode_steps=3))
    t = build_vec_env(EASY, num_envs=2, sim_backend="torch", device="cpu", seed=9, **kw)
    m = build_vec_env(EASY, num_envs=2, sim_backend="cpu", vector="sync", seed=9, **kw)
    try:
        for venv in (t, m):
            venv.reset()
            for _ in range(3):
                venv.step(torch.zeros(2, dtype=torch.long))
        for rt, rm in zip(t.episode_records(), m.episode_records()):
            assert rt["start"] == pytest.approx(rm["start"], abs=1e-5)
            assert rt["goal"] == pytest.approx(rm["goal"], abs=1e-5)
            assert rt["coverage"] == pytest.approx(rm["coverage"], abs=0.01)  # standing still: the same views
    finally:
        m.close()


def test_state_dict_resumes_bit_for_bit():
    v = vec(obs_mode="depth", env_kwargs=dict(layout_seed=0, max_episode_steps=9, image_size=16))
    v.reset()
    acts = torch.randint(0, 7, (30, 3), generator=torch.Generator().manual_seed(0))
    for a in acts[:7]:
        v.step(a)
    state = v.state_dict()
    first = [v.step(a) for a in acts[7:]]
    w = vec(obs_mode="depth", env_kwargs=dict(layout_seed=0, max_episode_steps=9, image_size=16))
    w.load_state_dict(state)
    again = [w.step(a) for a in acts[7:]]
    for a, b in zip(first, again):
        assert torch.equal(a.obs["depth"], b.obs["depth"]) and torch.equal(a.reward, b.reward)
        assert torch.equal(a.info["coverage"], b.info["coverage"])
    with pytest.raises(ValueError, match="num_envs"):
        vec(n=2).load_state_dict(state)


def test_bad_inputs_at_the_boundary():
    with pytest.raises(ValueError, match="room-coverage tasks only"):
        build_vec_env("CVM-Grasp-v1", sim_backend="torch", device="cpu")
    with pytest.raises(ValueError, match="unknown obs_mode"):
        vec(obs_mode="pointcloud")
    with pytest.raises(ValueError, match="unsupported argument.*camera_size"):
        vec(env_kwargs=dict(camera_size=64))


def test_training_run_on_the_torch_simulator(tmp_path):
    """A real (tiny) PPO+CVM run: final.json, evaluation records on the torch envs, the same numbers twice."""
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.training import train

    cfg = TrainConfig.from_dict(dict(task=EASY, method="cvm", seed=1, total_steps=2 * 16 * 8, num_envs=16,
                                     num_steps=8, sim_backend="torch", device="cpu", obs_mode="egocentric",
                                     eval_episodes=2, hidden_dim=64, update_epochs=1,
                                     env_kwargs=dict(layout_seed=0, max_episode_steps=20)))
    a = train(cfg, tmp_path / "a", progress=False)
    b = train(cfg, tmp_path / "b", progress=False)
    assert a["env_steps"] == 256 and a["eval/coverage"] > 0
    assert {k: v for k, v in a.items() if "time" not in k and k != "sps"} == \
        {k: v for k, v in b.items() if "time" not in k and k != "sps"}
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["sim_backend"] == "torch"
    assert any((tmp_path / "a" / "eval").glob("episode_*.json"))  # records for coverage-map
