"""PPO: learning on tiny hand-built bandits, the intrinsic seam, latents, reward mixing, checkpoints, evaluation."""

from __future__ import annotations

import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.envs import StepResult
from cvm_bench.agents.evaluation import Evaluator
from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.ppo import PPOTrainer
from cvm_bench.agents.types import EnvSpec
from cvm_bench.metrics import SUCCESS_METRICS
from cvm_bench.training import check_method, final_record, load_checkpoint, save_checkpoint


class BanditVecEnv:
    """N one-step bandits, batched in torch. Observation: a constant state vector (N, 3).

    Discrete: reward 1 for action ``good``, else 0. Continuous (2-D actions in [-1, 1]):
    reward 1 - |a - target|_1 / 4. Every step terminates the episode (success = good action).
    """

    def __init__(self, num_envs: int = 4, discrete: bool = True, num_actions: int = 3, good: int = 2):
        self.num_envs = num_envs
        self.device = torch.device("cpu")
        self.discrete = discrete
        self.good = good
        self.target = torch.tensor([0.5, -0.5])
        self.max_episode_steps = 1
        self.has_episode_records = False
        self.metrics = SUCCESS_METRICS  # info["success"]: the good action
        self.action_low, self.action_high = -torch.ones(2), torch.ones(2)
        self.spec = EnvSpec(obs_shapes={"state": (3,)}, action_shape=() if discrete else (2,),
                            num_actions=num_actions if discrete else None, num_envs=num_envs)
        self.steps = 0

    def _obs(self):
        return {"state": torch.ones(self.num_envs, 3)}

    def reset(self, seed: int | None = None):
        return self._obs()

    def reset_episode_counters(self):
        pass

    def state_dict(self):
        return {"steps": self.steps}

    def load_state_dict(self, state):
        self.steps = state["steps"]
        return self._obs()

    def step(self, action):
        self.steps += 1
        if self.discrete:
            reward = (action == self.good).float()
            success = action == self.good
        else:
            a = action.clamp(-1, 1)
            err = (a - self.target).abs().sum(-1)
            reward = 1 - err / 4
            success = err < 0.2
        obs = self._obs()
        ones = torch.ones(self.num_envs, dtype=torch.bool)
        return StepResult(obs=obs, final_obs=obs, reward=reward, terminated=ones, truncated=~ones,
                          info={"success": success})

    def episode_records(self):
        return None

    def close(self):
        pass


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny nets: one thread is ~10x faster here


def bandit_cfg(**kw):
    base = dict(task="PushCube-v1", method="ppo", num_envs=4, num_steps=16, total_steps=4 * 16 * 20,
                num_minibatches=4, update_epochs=4, learning_rate=3e-3, gamma=0.9, gae_lambda=0.9,
                target_kl=None, hidden_dim=32, hidden_layers=1, eval_episodes=4, tensorboard=False,
                bootstrap_at_done="truncated", min_minibatch_size=8)
    base.update(kw)
    return TrainConfig(**base)


def good_action_prob(trainer: PPOTrainer) -> float:
    with torch.no_grad():
        feat = trainer.agent.features(trainer.env._obs(), trainer.intrinsic.latent())
        return float(trainer.agent.distribution(feat).probs[0, trainer.env.good])


def test_ppo_raises_probability_of_rewarded_action():
    trainer = PPOTrainer(bandit_cfg(), env=BanditVecEnv())
    p0 = good_action_prob(trainer)
    assert abs(p0 - 1 / 3) < 0.05  # near-uniform initial policy (small output init)
    for _ in range(trainer.num_iterations):
        row = trainer.iterate()
    p1 = good_action_prob(trainer)
    assert p1 > 0.9, (p0, p1)
    assert row["train/success_once"] > 0.8
    ev, _ = Evaluator(trainer.cfg, env=BanditVecEnv()).play(trainer.actor, 4)
    assert ev["eval/success_once"] == 1.0 and ev["eval/success_at_end"] == 1.0


def test_ppo_continuous_moves_mean_to_target():
    trainer = PPOTrainer(bandit_cfg(total_steps=4 * 16 * 40), env=BanditVecEnv(discrete=False))
    for _ in range(trainer.num_iterations):
        trainer.iterate()
    with torch.no_grad():
        mean = trainer.agent.distribution(trainer.agent.features(trainer.env._obs())).mean[0]
    assert torch.allclose(mean, torch.tensor([0.5, -0.5]), atol=0.2), mean


# --- the intrinsic seam ------------------------------------------------------------------
@register("test-probe", description="records how the trainer calls the intrinsic interface")
class ProbeBonus(IntrinsicReward):
    """Bonus 1 for action 0 (so PPO with ext_coef = 0 learns action 0); latent z = env index."""

    episodic = False
    latent_dim = 2

    def __init__(self, spec, bonus_action: int = 0):
        super().__init__(spec)
        self.bonus_action = bonus_action
        self.calls: list[tuple] = []

    def latent(self):
        self.calls.append(("latent",))
        return torch.stack([torch.arange(self.spec.num_envs).float(), torch.ones(self.spec.num_envs)], -1)

    def observe_step(self, dones):
        self.calls.append(("observe_step", tuple(dones.shape), dones.dtype))

    @torch.no_grad()
    def compute(self, batch):
        self.calls.append(("compute", batch.num_steps, batch.num_envs, tuple(batch.obs["state"].shape),
                           tuple(batch.next_obs["state"].shape), tuple(batch.actions.shape),
                           tuple(batch.latents.shape), batch.policy_version))
        return (batch.actions == self.bonus_action).float()

    def update(self, batch):
        self.calls.append(("update", batch.policy_version))

    def metrics(self):
        return {"logdet": torch.tensor(3.0), "drift": torch.tensor(0.25), "logdet_growth": torch.tensor(1.5)}


def test_intrinsic_seam_shapes_order_and_reward_free_learning():
    env = BanditVecEnv(num_envs=3)
    cfg = bandit_cfg(method="test-probe", num_envs=3, reward_free=True, total_steps=3 * 16 * 3)
    trainer = PPOTrainer(cfg, env=env)
    T, N = cfg.num_steps, cfg.num_envs
    rows = [trainer.iterate() for _ in range(3)]
    calls = [c for c in trainer.intrinsic.calls]
    # per iteration: T x (latent, observe_step), then compute once, then update once (after PPO)
    per_iter = 2 * T + 2
    assert len(calls) == 3 * per_iter
    for i in range(3):
        chunk = calls[i * per_iter:(i + 1) * per_iter]
        assert [c[0] for c in chunk[:2 * T]] == ["latent", "observe_step"] * T
        assert all(c[1:] == ((N,), torch.bool) for c in chunk[1:2 * T:2])
        assert chunk[2 * T] == ("compute", T, N, (T, N, 3), (T, N, 3), (T, N), (T, N, 2), i)
        assert chunk[2 * T + 1] == ("update", i)
    assert trainer.agent.latent_dim == 2
    assert rows[-1]["intrinsic/drift"] == 0.25 and rows[-1]["intrinsic/logdet"] == 3.0
    assert rows[-1]["intrinsic/logdet_growth"] == 1.5
    # final.json takes every intrinsic/* and eval/* key of the last row as logged
    final = final_record(cfg, trainer, {**rows[-1], "eval/success_once": 0.5, "eval/whatever": 2.0})
    assert final["intrinsic/drift"] == 0.25 and final["intrinsic/logdet"] == 3.0 and final["eval/whatever"] == 2.0
    assert final["success_rate"] == 0.5 and "logdet_growth" not in final and "losses/policy_loss" not in final
    assert final["metrics"] == [m.to_dict() for m in SUCCESS_METRICS]  # the env's declarations, as data


@register("test-float-update", description="returns floats from update(), which C1 forbids")
class FloatUpdate(ProbeBonus):
    def update(self, batch):
        return {"loss": 1.0}


def test_update_returning_floats_is_refused():
    trainer = PPOTrainer(bandit_cfg(method="test-float-update"), env=BanditVecEnv())
    with pytest.raises(TypeError, match="update\\(\\) must return None; report diagnostics through metrics"):
        trainer.iterate()


def test_reward_free_follows_bonus_and_ignores_extrinsic_reward():
    # Extrinsic reward pays action 2, the bonus pays action 0: reward-free PPO must pick 0.
    cfg = bandit_cfg(method="test-probe", reward_free=True, normalize_bonus=False)
    trainer = PPOTrainer(cfg, env=BanditVecEnv())
    for _ in range(trainer.num_iterations):
        trainer.iterate()
    with torch.no_grad():
        probs = trainer.agent.distribution(trainer.agent.features(trainer.env._obs(), trainer.intrinsic.latent())).probs
    assert probs[:, 0].min() > 0.9, probs


def test_separate_intrinsic_value_head():
    cfg = bandit_cfg(method="test-probe", separate_int_value=True, ext_coef=0.0, int_coef=1.0)
    trainer = PPOTrainer(cfg, env=BanditVecEnv())
    assert trainer.agent.critic[-1].out_features == 2
    for _ in range(trainer.num_iterations):
        trainer.iterate()
    with torch.no_grad():
        feat = trainer.agent.features(trainer.env._obs(), trainer.intrinsic.latent())
        probs = trainer.agent.distribution(feat).probs
        values = trainer.agent.critic(feat)
    assert probs[:, 0].min() > 0.9, probs
    # one-step episodes: V_ext ~ E[r_ext] ~ 0 (action 2 is rarely taken), V_int ~ 1
    assert (values[:, 1] > 0.6).all() and (values[:, 0] < 0.4).all(), values


def test_unknown_method_lists_valid_ones():
    with pytest.raises(ValueError, match="Did you mean 'cvm'.*Valid names: .*cvm.*ppo"):
        check_method("cvmm")
    with pytest.raises(ValueError, match="Did you mean 'ppo'"):  # plain PPO has one name
        check_method("none")
    assert check_method("ppo") == "ppo"


def test_trainer_state_roundtrip_continues_identically(tmp_path):
    cfg = bandit_cfg(total_steps=4 * 16 * 6)
    a = PPOTrainer(cfg, env=BanditVecEnv())
    for _ in range(3):
        a.iterate()
    save_checkpoint(a, tmp_path / "ckpt.pt")
    rest_a = [a.iterate() for _ in range(3)]
    b = PPOTrainer(cfg, env=BanditVecEnv())
    b.load_state_dict(load_checkpoint(tmp_path / "ckpt.pt"))
    rest_b = [b.iterate() for _ in range(3)]
    for ra, rb in zip(rest_a, rest_b):
        for k in ra:
            if k != "charts/SPS":
                assert ra[k] == rb[k], k
    for pa, pb in zip(a.agent.parameters(), b.agent.parameters()):
        assert torch.equal(pa, pb)


def test_bad_checkpoints_give_clear_errors(tmp_path):
    cfg = bandit_cfg()
    a = PPOTrainer(cfg, env=BanditVecEnv())
    good = tmp_path / "ckpt.pt"
    save_checkpoint(a, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated or not a checkpoint"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not a cvm-bench training checkpoint"):
        load_checkpoint(foreign)
    other = bandit_cfg(learning_rate=1e-4)  # the run loop checks the configuration, for every trainer
    with pytest.raises(ValueError, match="ckpt.pt was written by a different configuration .fields differ: learning_rate"):
        load_checkpoint(good, other)


def test_config_from_dict_presets_and_unknown_keys():
    c = TrainConfig.from_dict({"task": "CVM-RoomCoverage-Easy-v1", "method": "cvm"})
    assert c.preset == "habitat" and c.learning_rate == 7e-5 and c.num_steps == 128 and c.clip_decay
    m = TrainConfig.from_dict({"task": "PushCube-v1", "gamma": 0.5})
    assert m.preset == "maniskill" and m.gamma == 0.5 and m.num_steps == 50
    assert TrainConfig.from_dict(m.to_dict()) == m
    with pytest.raises(ValueError, match="unknown TrainConfig key.*'lr'"):
        TrainConfig.from_dict({"task": "PushCube-v1", "lr": 1})
    with pytest.raises(ValueError, match="obs_mode='pixels'; valid values"):
        TrainConfig(obs_mode="pixels")
    assert TrainConfig(reward_free=True, ext_coef=2.0).effective_ext_coef == 0.0


def test_uniform_random_evaluation_baseline():
    trainer = PPOTrainer(bandit_cfg(eval_episodes=8), env=BanditVecEnv(num_envs=4))
    ev, _ = Evaluator(trainer.cfg, env=BanditVecEnv(num_envs=4)).play(None, 400, uniform_random=True)
    assert abs(ev["eval/success_once"] - 1 / 3) < 0.08  # 1 good action of 3
    assert ev["eval/episodes"] == 400


@pytest.mark.parametrize("mode", ["truncated", "always"])
def test_bootstrap_at_done_modes(mode):
    """Bandit steps all terminate: 'truncated' never bootstraps them, 'always' bootstraps V(final obs)."""
    from cvm_bench.agents.gae import compute_gae

    cfg = bandit_cfg(bootstrap_at_done=mode)
    trainer = PPOTrainer(cfg, env=BanditVecEnv())
    batch, _ = trainer.collect()
    assert batch.terminated.all() and not batch.truncated.any()
    adv, ret = trainer.advantages(batch, torch.zeros_like(batch.rewards))
    v = batch.values[..., 0]
    next_v = trainer.next_values(batch)[..., 0]
    no = torch.zeros_like(batch.terminated)
    if mode == "truncated":
        expected, _ = compute_gae(batch.rewards, v, next_v, batch.terminated, no, cfg.gamma, cfg.gae_lambda)
        torch.testing.assert_close(adv, batch.rewards - v)
    else:
        expected, _ = compute_gae(batch.rewards, v, next_v, no, batch.terminated, cfg.gamma, cfg.gae_lambda)
        torch.testing.assert_close(adv, batch.rewards + cfg.gamma * next_v - v)
    torch.testing.assert_close(adv, expected)


# --- reward-free means reward-free (C5) ---------------------------------------------------
class ScaledReward:
    """A real VecEnv whose task reward is multiplied by ``scale`` (everything else delegated)."""

    def __init__(self, env, scale: float):
        self._env, self.scale = env, scale

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action):
        import dataclasses

        res = self._env.step(action)
        return dataclasses.replace(res, reward=res.reward * self.scale)

    def close(self):
        pass  # shared by the trainers of the test


@pytest.mark.parametrize("method, kwargs", [
    ("cvm", {"hidden": 32, "latent_dim": 8, "batch_size": 16}),
    ("eme", {"hidden": 32, "embed_dim": 8, "batch_size": 16, "num_updates": 2}),
])
def test_reward_free_modules_never_see_the_task_reward(method, kwargs):
    """Task reward 0 or x1000: the encoder updates (and so the whole run) are bit-identical when reward-free."""
    from cvm_bench.agents.envs import make_vec_env

    cfg = TrainConfig.for_task("PushCube-v1", method=method, method_kwargs=kwargs, reward_free=True, num_envs=1,
                               num_steps=16, total_steps=48, num_minibatches=2, update_epochs=1, hidden_dim=16,
                               hidden_layers=1, eval_episodes=0, tensorboard=False, sim_backend="cpu")
    env = make_vec_env(cfg, purpose="train")
    assert env.ignore_terminations  # reward-free: success never ends an episode
    states, rewards = [], []
    try:
        for scale in (0.0, 1000.0):
            env.reset_episode_counters()
            trainer = PPOTrainer(cfg, env=ScaledReward(env, scale))
            rows = [trainer.iterate() for _ in range(3)]
            assert not trainer.batch.terminated.any()
            states.append(trainer.intrinsic.state_dict())
            rewards.append(rows[-1]["train/reward_mean"])
    finally:
        env.close()
    assert rewards[0] == 0.0 and rewards[1] > 1.0  # the task reward is real, large, and logged
    assert "train/success_once" in rows[-1]
    assert states[0].keys() == states[1].keys()
    for k, v in states[0].items():
        if torch.is_tensor(v):
            assert torch.equal(v, states[1][k]), k
