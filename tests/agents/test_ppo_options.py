"""PPO's update options on hand-built rollouts (no env is ever stepped): target_kl, anneal_lr, clip_vloss,
norm_adv and reward_scale each do what TrainConfig says, and nothing when off.

Each rollout's log-probs and values are the current networks' own, so the first minibatch of an update
sees ratio 1 and unchanged values: the losses it reports have closed forms.
"""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.ppo import PPOTrainer
from cvm_bench.agents.types import EnvSpec, NextObs

T, N = 8, 4
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class StaticEnv:
    """The trainer's env interface without stepping: the tests hand-build every rollout."""

    def __init__(self):
        self.num_envs, self.device, self.discrete = N, torch.device("cpu"), True
        self.spec = EnvSpec(obs_shapes={"state": (3,)}, action_shape=(), num_actions=3, num_envs=N)
        self.metrics = ()  # the task's declared episode metrics: none
        self.max_episode_steps, self.has_episode_records = 1, False

    def reset(self, seed=None):
        return {"state": torch.zeros(N, 3)}

    def step(self, action):
        raise AssertionError("these tests never step the env")

    def close(self):
        pass


def trainer(**kw) -> PPOTrainer:
    base = dict(task="PushCube-v1", method="ppo", num_envs=N, num_steps=T, total_steps=4 * N * T, num_minibatches=1,
                update_epochs=1, learning_rate=1e-3, gamma=0.9, gae_lambda=0.8, target_kl=None, hidden_dim=16,
                hidden_layers=1, eval_episodes=0, tensorboard=False, min_minibatch_size=1, clip_coef=0.2,
                clip_decay=False, anneal_lr=False, clip_vloss=False, norm_adv=True, reward_scale=1.0)
    base.update(kw)
    return PPOTrainer(TrainConfig(**base), env=StaticEnv())


def rollout(tr: PPOTrainer, seed: int = 0):
    """tr.batch filled with random states and rewards, the agent's own actions, log-probs and values."""
    g = torch.Generator().manual_seed(seed)
    b = tr.batch
    b.obs["state"].copy_(torch.randn(T, N, 3, generator=g))
    b.next_obs = NextObs.dense({"state": torch.randn(T, N, 3, generator=g)})
    b.rewards.copy_(torch.rand(T, N, generator=g))
    b.terminated.zero_()
    b.truncated.zero_()
    with torch.no_grad():
        obs = {"state": b.obs["state"].reshape(T * N, 3)}
        action, _, _ = tr.agent.act(obs, generator=g)
        logprob, _, values = tr.agent.score_actions(obs, action)
    b.actions.copy_(action.reshape(T, N))
    b.logprobs.copy_(logprob.reshape(T, N))
    b.values.copy_(values.reshape(T, N, 1))
    return b


def advantages(seed: int = 1) -> torch.Tensor:
    return 5.0 + torch.randn(T, N, generator=torch.Generator().manual_seed(seed))  # mean about 5


def test_reward_scale_multiplies_the_task_reward_and_only_it():
    adv = {}
    for scale in (1.0, 3.0):
        tr = trainer(reward_scale=scale)
        with torch.no_grad():  # V = 0 everywhere: the advantages are linear in the rewards
            tr.agent.critic[-1].weight.zero_()
            tr.agent.critic[-1].bias.zero_()
        b = rollout(tr)
        bonus = torch.linspace(-1, 1, T * N).reshape(T, N)
        adv[scale] = (tr.advantages(b, torch.zeros(T, N))[0], tr.advantages(b, bonus)[0])
    (ext1, both1), (ext3, both3) = adv[1.0], adv[3.0]
    assert ext1.abs().min() > 0.1
    torch.testing.assert_close(ext3, 3 * ext1)  # the task reward is scaled
    torch.testing.assert_close(both3 - ext3, both1 - ext1)  # the bonus is not


@pytest.mark.parametrize("norm_adv", [True, False])
def test_norm_adv_standardises_the_minibatch_advantages(norm_adv):
    tr = trainer(norm_adv=norm_adv)
    b = rollout(tr)
    adv = advantages()
    losses = tr.update(b, adv, b.values.clone())
    # one minibatch, evaluated before any step: ratio 1, so the clipped objective is -mean(advantages used)
    expected = 0.0 if norm_adv else -float(adv.mean())
    assert float(losses["policy_loss"]) == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("clip_vloss, expected", [(False, 0.0), (True, 0.5 * 0.8**2)])
def test_clip_vloss_measures_the_value_clipped_around_the_old_one(clip_vloss, expected):
    """Returns equal to the critic's values now, the acting critic's (old) values 1 above them: the plain
    loss is 0; the clipped value old - clip_coef = V + 0.8 costs 0.5 * 0.8^2."""
    tr = trainer(clip_vloss=clip_vloss)
    b = rollout(tr)
    returns = b.values.clone()
    b.values.add_(1.0)
    losses = tr.update(b, advantages(), returns)
    assert float(losses["value_loss"]) == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("target_kl, updates, early_stop", [(None, 8, 0.0), (1e9, 8, 0.0), (1e-9, 2, 1.0)])
def test_target_kl_stops_the_epochs_once_the_policy_has_moved(target_kl, updates, early_stop):
    """4 epochs x 2 minibatches; a tiny target stops after the first epoch (its second minibatch saw KL > 0)."""
    tr = trainer(target_kl=target_kl, update_epochs=4, num_minibatches=2, learning_rate=1e-2)
    b = rollout(tr)
    losses = tr.update(b, advantages(), b.values.clone())
    assert {int(s["step"]) for s in tr.optimizer.state.values()} == {updates}  # Adam steps taken
    assert float(losses["early_stop"]) == early_stop


@pytest.mark.parametrize("anneal_lr", [True, False])
def test_anneal_lr_decays_the_learning_rate_linearly_to_zero(anneal_lr):
    tr = trainer(anneal_lr=anneal_lr, learning_rate=1e-3)
    assert tr.num_iterations == 4
    b = rollout(tr)
    lrs = []
    for it in range(tr.num_iterations):
        tr.iteration = it  # iterations completed before this update
        lrs.append(float(tr.update(b, advantages(), b.values.clone())["learning_rate"]))
        assert tr.optimizer.param_groups[0]["lr"] == pytest.approx(lrs[-1])
    assert lrs == pytest.approx([1e-3, 7.5e-4, 5e-4, 2.5e-4] if anneal_lr else [1e-3] * 4)
