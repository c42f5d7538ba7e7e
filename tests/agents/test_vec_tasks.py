"""Every CVM-* task (ManiSkill's registry) builds and steps as a VecEnv on the CPU sim with 1, 2 and 4
envs in both vector modes (issue: bimanual Dict action spaces failed with more than one CPU env).

Cost control (2 shared cores; each async worker imports ManiSkill in a fresh process): every task
at N=2 sync; sync N=1, 4 and async N=2 for one bimanual task (Dict actions) and one navigation task
(Discrete actions). An async worker runs the same wrapper stack whatever N, so async N=1 and N=4 add
only worker start-ups; 4 async workers are stepped in tests/agents/test_vec_seeding.py and
tests/agents/test_determinism.py.
"""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.envs import GymVecEnv, build_vec_env
from cvm_bench.tasks import LAZY_TASKS, task_ids

TASKS = sorted(LAZY_TASKS)  # the static table: no SAPIEN at collection (checked against the registry below)
GRID_TASKS = ("CVM-Grasp-v1", "CVM-RoomCoverage-Easy-v1")
# sync N=2 runs for every task below; both action-space kinds get every sync size and one async one
GRID = [(t, v, n) for t in GRID_TASKS for v, n in (("sync", 1), ("sync", 4), ("async", 2))]
STEPS = 4


def _step_a_few(task: str, vector: str, num_envs: int) -> None:
    env = build_vec_env(task, num_envs=num_envs, vector=vector, env_kwargs={"max_episode_steps": 3}, seed=0)
    try:
        assert env.kind == vector and isinstance(env, GymVecEnv)
        obs = env.reset()
        spec = env.spec
        assert env.discrete or len(spec.action_shape) == 1  # Dict (bimanual) actions arrive flat
        assert spec.num_envs == num_envs and spec.domain == ("navigation" if "RoomCoverage" in task else "manipulation")
        g = torch.Generator().manual_seed(0)
        for _ in range(STEPS):  # crosses the 3-step time limit: one auto-reset per env
            if env.discrete:
                action = torch.randint(0, spec.num_actions, (num_envs,), generator=g)
            else:
                action = torch.rand((num_envs, *spec.action_shape), generator=g) * 2 - 1
            res = env.step(action)
            for key, shape in spec.obs_shapes.items():
                assert res.obs[key].shape == res.final_obs[key].shape == (num_envs, *shape) == obs[key].shape
            assert res.reward.shape == (num_envs,) and torch.isfinite(res.reward).all()
            # the declared metrics' info keys, one (N,) value each
            assert set(res.info) == {m.info_key for m in env.metrics}
            assert all(v.shape == (num_envs,) for v in res.info.values())
        assert env.episode_counters.tolist() == [1] * num_envs
    finally:
        env.close()


def test_every_cvm_task_is_registered():
    assert len(TASKS) >= 6 and TASKS == sorted(t for t in task_ids() if t.startswith("CVM-"))
    assert set(GRID_TASKS) <= set(TASKS)


@pytest.mark.parametrize("task", TASKS)
def test_every_task_steps_with_two_sync_envs(task):
    _step_a_few(task, "sync", 2)


@pytest.mark.parametrize("task, vector, num_envs", GRID)
def test_task_grid(task, vector, num_envs):
    _step_a_few(task, vector, num_envs)
