"""The intrinsic bonus over a dataset: every paper method, right shapes, finite, per-trajectory."""

import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.offline.train import OfflineTrainer, offline_defaults

PAPER_METHODS = ["rnd", "rle", "ride", "eme", "e3b", "metra", "hilp", "cvm"]


def _trainer(dataset, method, **offline):
    cfg = TrainConfig.from_dict({"regime": "offline", "dataset": str(dataset), "method": method, "total_steps": 2,
                                 "num_steps": 1, "offline_kwargs": {"bonus_updates": 3, **offline},
                                 **offline_defaults(dataset)})
    return OfflineTrainer(cfg)


@pytest.mark.parametrize("method", PAPER_METHODS)
def test_bonus_shape_and_finite_on_both_domains(grasp_dataset, nav_dataset, method):
    for ds in (grasp_dataset, nav_dataset):
        tr = _trainer(ds, method)
        b = tr.bonus = tr.compute_bonus()
        assert b.shape == (tr.data.num_transitions,) and b.dtype == torch.float32
        assert bool(torch.isfinite(b).all()), f"{method} on {ds.name}: non-finite bonus"
        assert float(b.abs().sum()) > 0, f"{method} on {ds.name}: the bonus is identically 0"
        r = tr.rewards()
        assert r.shape == b.shape and bool(torch.isfinite(r).all())


def test_cvm_sigma_runs_along_each_trajectory(grasp_dataset):
    """Trajectory j's CVM bonus does not depend on the other trajectories (fresh Sigma per trajectory),
    and its first step is scored against Sigma_0 = ridge * I."""
    tr = _trainer(grasp_dataset, "cvm")
    b = tr.compute_bonus()
    d = tr.data
    batch, mask = d.padded(torch.tensor([2]))
    alone = tr.intrinsic.score_trajectories(batch)[:, 0][mask[:, 0]]
    s, n = int(d.starts[2]), int(d.lengths[2])
    torch.testing.assert_close(b[s:s + n], alone.float())
    assert not torch.allclose(b[s:s + n], b[int(d.starts[3]):int(d.starts[3]) + n])


def test_plain_method_has_no_bonus(grasp_dataset):
    tr = _trainer(grasp_dataset, "ppo")
    tr.bonus = tr.compute_bonus()
    assert float(tr.bonus.abs().sum()) == 0
    torch.testing.assert_close(tr.rewards(), tr.data.rewards)


@pytest.mark.parametrize("method", ["cvm", "eme"])
def test_reward_free_modules_never_see_the_datasets_rewards(grasp_dataset, method):
    """The dataset's rewards x0 or x1000: a reward-free run's module trains and scores bit-identically (it
    sees zeros, as online); without reward_free the same two runs differ (the module does read them)."""
    def run(scale, reward_free):
        cfg = TrainConfig.from_dict({"regime": "offline", "dataset": str(grasp_dataset), "method": method,
                                     "total_steps": 2, "num_steps": 1, "reward_free": reward_free,
                                     "offline_kwargs": {"bonus_updates": 3}, **offline_defaults(grasp_dataset)})
        tr = OfflineTrainer(cfg)
        assert float(tr.data.rewards.abs().sum()) > 0  # the demos' rewards are real
        tr.data.rewards = tr.data.rewards * scale
        bonus = tr.compute_bonus()
        return bonus, {k: v.clone() for k, v in tr.intrinsic.state_dict().items() if torch.is_tensor(v)}

    (b0, s0), (b1, s1) = run(0.0, True), run(1000.0, True)
    assert torch.equal(b0, b1) and s0.keys() == s1.keys()
    for k in s0:
        assert torch.equal(s0[k], s1[k]), k
    (c0, _), (c1, _) = run(0.0, False), run(1000.0, False)
    assert not torch.equal(c0, c1)
