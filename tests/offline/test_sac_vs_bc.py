"""On a small dataset of one task, SAC+BC's evaluation success is at least BC's (and BC's is not 0).

The dataset holds the solver's demonstrations of exactly the episodes the evaluation plays
(CVM-Grasp-v1, state observations), so a few hundred gradient updates suffice for the test to
separate a learner that works from one that does not within the test-time budget.

``slow`` (minutes on 2 cores; ``make test-slow``, and CI's second pytest run): the default run covers the
same learners cheaply, on hand-built inputs (tests/offline/test_sac.py: SAC+BC and BC each learn what they
should, every term of the losses) and end to end on Grasp (tests/offline/test_offline_train.py).
"""

import pytest

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.env_worker import episode_seed
from cvm_bench.offline.datasets import collect
from cvm_bench.offline.train import offline_defaults
from cvm_bench.training import train

SEED, EPISODES, UPDATES, NOISE, REPEATS = 0, 4, 3000, 0.01, 8


@pytest.fixture(scope="module")
def eval_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "grasp-eval-seeds"
    seeds = [episode_seed(SEED, "eval", 0, k) for k in range(EPISODES)] * REPEATS
    card = collect("CVM-Grasp-v1", out_dir=out, episode_seeds=seeds, action_noise=NOISE, progress=False)
    assert card["success_rate"] >= 0.9 and card["seeds"] == seeds
    return out


def _success(dataset, algo, out):
    cfg = TrainConfig.from_dict({"regime": "offline", "dataset": str(dataset), "method": "ppo", "seed": SEED,
                                 "total_steps": UPDATES, "num_steps": UPDATES // 2, "eval_episodes": EPISODES,
                                 "eval_every": 2, "tensorboard": False, "offline_kwargs": {"algo": algo},
                                 **offline_defaults(dataset)})
    return train(cfg, out, progress=False)["success_rate"]


@pytest.mark.slow
def test_sac_bc_at_least_bc(eval_demos, tmp_path):
    bc = _success(eval_demos, "bc", tmp_path / "bc")
    sac = _success(eval_demos, "sac_bc", tmp_path / "sac")
    print(f"success: BC {bc}, SAC+BC {sac}")
    assert bc > 0, "behaviour cloning reproduces none of the demonstrated episodes"
    assert sac >= bc, f"SAC+BC {sac} < BC {bc}"
