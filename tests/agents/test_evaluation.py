"""Evaluation: the automatic episode budget, its stated cost, and evaluations that change nothing else."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.evaluation import Evaluator, describe_eval_schedule, eval_schedule
from cvm_bench.agents.ppo import PPOTrainer


def test_automatic_budget_costs_at_most_the_training_steps():
    # the first run: 4096 steps of room coverage (3000-step episodes, 32 iterations of 128 steps)
    cfg = TrainConfig.for_task("CVM-RoomCoverage-Easy-v1", total_steps=4096)
    assert cfg.eval_episodes is None and cfg.num_iterations == 32
    assert eval_schedule(cfg, 3000) == (1, [32])  # one episode, at the end only (was 4 x 10 x 3000 steps)
    assert "1 episodes x up to 3000 steps = up to 3000 env steps, at the end" in describe_eval_schedule(cfg, 3000)
    # a long run affords the ceiling of 10 episodes at each of the ~4 evaluations
    long = TrainConfig.for_task("PushCube-v1", total_steps=100_000)
    n, its = eval_schedule(long, 50)
    assert n == 10 and its == [500, 1000, 1500, 2000] and n * len(its) * 50 <= long.total_steps
    # in between: as many as the budget allows
    mid = TrainConfig.for_task("PushCube-v1", total_steps=1000, num_steps=50)  # 20 iterations, E = 4
    assert eval_schedule(mid, 50) == (5, [5, 10, 15, 20])


def test_explicit_episodes_and_cadence_are_honoured():
    cfg = TrainConfig.for_task("PushCube-v1", total_steps=500, num_steps=50, eval_episodes=3, eval_every=3)
    assert eval_schedule(cfg, 50) == (3, [3, 6, 9, 10])  # the last iteration is always evaluated
    off = TrainConfig.for_task("PushCube-v1", eval_episodes=0)
    assert eval_schedule(off, 50) == (0, []) and "off" in describe_eval_schedule(off, 50)
    with pytest.raises(ValueError, match="eval_episodes"):
        TrainConfig(eval_episodes=-1)


def test_evaluation_is_repeatable_and_leaves_the_global_rngs_alone(capsys):
    """A real in-process PushCube eval env (built lazily inside ``play``, which reseeds torch)."""
    cfg = TrainConfig.for_task("PushCube-v1", num_envs=1, hidden_dim=16, hidden_layers=1, eval_episodes=2,
                               eval_deterministic=False, tensorboard=False, sim_backend="cpu",
                               env_kwargs={"max_episode_steps": 20})
    trainer = PPOTrainer(cfg)
    evaluator = Evaluator(cfg)
    try:
        before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
        first, _ = evaluator.play(trainer.actor, 3, iteration=4, progress=True)
        assert torch.equal(torch.get_rng_state(), before[0])
        assert np.array_equal(np.random.get_state()[1], before[1]) and random.getstate() == before[2]
        assert evaluator.env is not trainer.env and evaluator.env.purpose == "eval"
        assert first["eval/episodes"] == 3 and first["eval/episode_len"] == 20.0
        again, _ = evaluator.play(trainer.actor, 3, iteration=4)
        assert again == first  # the same episodes and the same action noise
        other, _ = evaluator.play(trainer.actor, 3, iteration=5)
        assert other["eval/return"] != first["eval/return"]  # sampling noise is seeded per evaluation
    finally:
        evaluator.close()
        trainer.close()
    assert "eval @ it 4" in capsys.readouterr().err  # the progress bar, on stderr


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=pytest.mark.slow)])  # cpu: ManiSkill's env
def test_evaluation_coverage_is_read_at_the_horizon_whatever_the_success(backend):
    """A goal reached at once (success radius 100 m) still gets its coverage read after the whole horizon:
    the same coverage and length as episodes that can never succeed, over the same random actions and
    episode seeds; success counts once per episode. On both room-coverage simulators (ManiSkill's CPU env
    and the torch simulator, 2 envs)."""
    horizon = 40
    out = {}
    for radius in (100.0, 1e-6):
        cfg = TrainConfig.for_task("CVM-RoomCoverage-Easy-v1", num_envs=2, sim_backend=backend, eval_episodes=3,
                                   tensorboard=False, device="cpu",
                                   env_kwargs={"max_episode_steps": horizon, "layout_seed": 0,
                                               "success_radius": radius, "success_hold_steps": 2})
        evaluator = Evaluator(cfg)
        try:
            out[radius], records = evaluator.play(None, 3, uniform_random=True)
        finally:
            evaluator.close()
        assert [len(r["trajectory"]) for r in records] == [horizon + 1] * 3  # each record: the whole episode
        assert [r["success"] for r in records] == [radius > 1] * 3
    won, never = out[100.0], out[1e-6]
    assert won["eval/success_once"] == 1.0 and never["eval/success_once"] == 0.0
    assert won["eval/episode_len"] == never["eval/episode_len"] == horizon
    assert won["eval/coverage"] == never["eval/coverage"] > 0.05  # read at step 40, not at the success (step 2)
