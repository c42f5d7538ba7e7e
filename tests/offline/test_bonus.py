"""The intrinsic bonus over a dataset: every paper method, right shapes, finite, per-trajectory."""

import copy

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


def test_cvm_sigma_is_carried_across_the_trajectories_in_collection_order(grasp_dataset):
    """CVM's offline bonus is one stream over the dataset, Sigma carried from trajectory to trajectory (as
    online across episodes): trajectory 2's bonus equals the stream's scan of trajectories 0..2 from
    Sigma_0 = ridge * I, not a fresh start of its own; an episodic CVM restarts at every trajectory."""
    from cvm_bench.agents.intrinsic.covariance import CVMBonus

    tr = _trainer(grasp_dataset, "cvm")
    b = tr.compute_bonus()
    d, mod = tr.data, tr.intrinsic
    s, n = int(d.starts[2]), int(d.lengths[2])
    stream = tr._stream()
    dphi = mod.displacements(stream)  # (L, 1, n)
    ref = CVMBonus(mod.phi_dim, beta=mod.cov.beta, ridge=mod.cov.ridge, num_envs=1).scan(dphi[: s + n])
    torch.testing.assert_close(b[s:s + n], ref[s:, 0].float())
    batch, mask = d.padded(torch.tensor([2]))
    alone = mod.score_trajectories(batch)[:, 0][mask[:, 0]]
    assert not torch.allclose(b[s:s + n], alone.float())  # not restarted at the trajectory's start
    cfg = TrainConfig.from_dict({"regime": "offline", "dataset": str(grasp_dataset), "method": "cvm",
                                 "method_kwargs": {"episodic": True}, "total_steps": 2, "num_steps": 1,
                                 "offline_kwargs": {"bonus_updates": 3}, **offline_defaults(grasp_dataset)})
    epi = OfflineTrainer(cfg)
    e = epi.compute_bonus()
    torch.testing.assert_close(e[s:s + n], epi.intrinsic.score_trajectories(batch)[:, 0][mask[:, 0]].float())


def test_the_bonus_is_interleaved_with_the_learner_and_resumes_exactly(grasp_dataset):
    """Algorithm 1 offline: every iteration trains the module (bonus_updates spread over the run) and
    re-scores the dataset with it, scaled as online (RND's running-return std); a resumed trainer
    continues with the same bonus, rewards and module."""
    def trainer():
        cfg = TrainConfig.from_dict({"regime": "offline", "dataset": str(grasp_dataset), "method": "cvm",
                                     "total_steps": 8, "num_steps": 2, "offline_kwargs": {"bonus_updates": 6},
                                     "method_kwargs": {"num_updates": 2}, **offline_defaults(grasp_dataset)})
        return OfflineTrainer(cfg)

    tr = trainer()
    assert [tr.module_updates(k) for k in range(4)] == [1, 2, 1, 2] and sum(tr.module_updates(k) for k in range(4)) == 6
    bonuses, rewards = [], []
    for _ in range(2):
        tr.iterate()
        bonuses.append(tr.bonus.clone())
        rewards.append(tr._rewards.clone())
    assert not torch.equal(bonuses[0], bonuses[1])  # the encoder trained between the two iterations
    steps = [int(s["step"]) for s in tr.intrinsic.optimizer.state_dict()["state"].values()]
    assert set(steps) == {2 * (1 + 2)}  # 3 module updates of 2 encoder steps each
    expect = tr.data.rewards + tr.cfg.int_coef * tr.scaled_bonus
    torch.testing.assert_close(rewards[1], expect)
    assert 0 < float(tr.scaled_bonus.mean()) < float(tr.bonus.mean())  # scaled by the return's std (> 1 here)
    state = copy.deepcopy(tr.state_dict())  # as a checkpoint on disk: not the live tensors
    tr.iterate()
    other = trainer()
    other.load_state_dict(state)
    other.iterate()
    assert torch.equal(other.bonus, tr.bonus) and torch.equal(other._rewards, tr._rewards)
    for k, v in tr.intrinsic.state_dict().items():
        if torch.is_tensor(v):
            assert torch.equal(v, other.intrinsic.state_dict()[k]), k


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
