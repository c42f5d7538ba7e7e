"""PPO for device-resident ManiSkill batches, with the intrinsic-reward seam. Names no method.

One iteration, top to bottom in this file (see ``docs/architecture.md``)::

    collect:     T steps of  z = intrinsic.latent(); a ~ pi(.|s, z); env.step; intrinsic.observe_step(dones)
    bonus:       b = intrinsic.compute(batch)                (T, N) raw bonus, once per rollout
    advantages:  r = ext_coef * reward_scale * r_ext + int_coef * normalise(b)
                 GAE (truncations bootstrap from V(final obs); terminations too with
                 bootstrap_at_done="always", ManiSkill's convention)
    update:      PPO epochs over minibatches of the flattened batch
    intrinsic:   intrinsic.update(batch)                     encoder / predictor training

Episodes run on across iterations and checkpoints: nothing but the time limit or the task
ends one (in reward-free runs, only the time limit: the VecEnv ignores terminations). In
reward-free runs every plug-in sees zero task reward (``batch.rewards`` zeroed), so no
module learns the task; the task's metrics are still logged (``train/success_once``, ...:
``train/<name>`` for each of the env's ``metrics``, averaged over the episodes that ended).
``PPOTrainer`` is one of the two trainers behind ``cvm_bench.training.Trainer`` (the other is
offline SAC+BC, ``cvm_bench.offline.train``): the run loop (``cvm_bench.training.train(cfg,
out_dir)``) drives ``iterate``, evaluates ``actor(...)`` on its own envs (``agents/evaluation.py``)
and checkpoints ``state_dict``, which holds everything that decides the rest of the run, the
training envs' state included (the loop checks the configuration, once, for both trainers).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from cvm_bench.agents import intrinsic as intrinsic_registry
from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.envs import VecEnv, make_vec_env
from cvm_bench.agents.gae import compute_gae, flatten_time
from cvm_bench.agents.intrinsic.normalize import RewardNormalizer
from cvm_bench.agents.networks import ActorCritic
from cvm_bench.agents.types import Actor, Obs, RolloutBatch
from cvm_bench.divergence import PREFIX as GUARD
from cvm_bench.divergence import health_scalars, nonfinite
from cvm_bench.metrics import EpisodeStats, Metric
from cvm_bench.seeding import derive_seed, rng_state, seed_globals, set_rng_state


class PPOTrainer:
    """Owns the training env, agent, optimiser, intrinsic module and reward normaliser of one run.

    ``env``: a ready ``VecEnv`` (tests pass their own); default ``make_vec_env(cfg, purpose="train")``.
    Use ``cvm_bench.training.train(cfg, out_dir)`` for a run directory.
    """

    def __init__(self, cfg: TrainConfig, env: VecEnv | None = None):
        self.cfg = cfg
        intrinsic_registry.check_name(cfg.method)
        self.method = cfg.method
        seed_globals(cfg.seed)
        self.env = env if env is not None else make_vec_env(cfg, purpose="train")
        self.device = self.env.device
        self.obs = self.env.reset()  # episode 0 of every env, seeded by (seed, "train", i, 0)
        self.spec = self.env.spec
        # ManiSkill reseeds torch's global RNG while building scenes: seed again for the networks.
        torch.manual_seed(cfg.seed)
        self.intrinsic = intrinsic_registry.make(self.method, self.spec, **cfg.method_kwargs).to(self.device)
        self.latent_dim = self.intrinsic.latent_dim
        self.num_values = 2 if cfg.separate_int_value else 1
        self.agent = ActorCritic(
            self.spec, hidden_dim=cfg.hidden_dim, hidden_layers=cfg.hidden_layers, latent_dim=self.latent_dim,
            num_values=self.num_values, init_logstd=cfg.init_logstd,
        ).to(self.device)
        self.optimizer = torch.optim.Adam(self.agent.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps)
        self.bonus_normalizer = RewardNormalizer(cfg.num_envs, gamma=cfg.int_gamma, device=self.device)
        self.generator = torch.Generator(device=self.device)  # policy sampling and minibatch order
        self.generator.manual_seed(derive_seed(cfg.seed, 1))
        # every rollout tensor, written in place each iteration (views handed to the plug-ins)
        self.batch = RolloutBatch.allocate(cfg.num_steps, self.spec, {k: v.dtype for k, v in self.obs.items()},
                                           latent_dim=self.latent_dim, num_values=self.num_values)
        # in reward-free runs the plug-ins see this instead of the task reward (no module learns the task)
        self.zero_rewards = torch.zeros_like(self.batch.rewards)
        # return, length and the task's declared metrics of the episodes in progress, (N,) each
        self.episode = EpisodeStats(self.env.metrics, cfg.num_envs, self.device)
        self.iteration = 0  # iterations completed
        self.nonfinite: list[str] = []  # what the last iteration found not finite (cvm_bench/divergence.py)
        self.env_steps = 0
        self.time_s = 0.0  # wall time of the run (over resumes)
        self.train_time_s = 0.0  # time spent collecting + updating (SPS denominator)

    @property
    def num_iterations(self) -> int:
        return self.cfg.num_iterations

    @property
    def max_episode_steps(self) -> int | None:
        """The training envs' time limit (the evaluation horizon unless ``eval_env_kwargs`` sets one)."""
        return self.env.max_episode_steps

    @property
    def episode_metrics(self) -> tuple[Metric, ...]:
        """The task's declared episode metrics (the training envs')."""
        return self.env.metrics

    def actor(self, num_envs: int, device: torch.device | str) -> Actor:
        """The policy as evaluation plays it on ``num_envs`` envs of ``device``: ``cfg.eval_deterministic``,
        and for a latent-conditioned method the module's current z (read, not resampled), row i mod N
        for eval env i, held for the whole evaluation."""
        z = self.intrinsic.latent()
        if z is not None:
            z = z[torch.arange(num_envs, device=z.device) % z.shape[0]].clone().to(device)
        agent, deterministic = self.agent, self.cfg.eval_deterministic

        def act(obs: Obs, generator: torch.Generator | None) -> torch.Tensor:
            return agent.act(obs, z, deterministic=deterministic, generator=generator)[0]

        return act

    # --- 1. rollout --------------------------------------------------------------------
    @torch.no_grad()
    def collect(self) -> tuple[RolloutBatch, dict[str, torch.Tensor]]:
        """T steps of N envs into ``self.batch`` (T, N, ...), plus sums over the episodes that ended.

        Sums (0-d tensors on the env device): count, return, episode_len, and each of the task's
        metrics (``env.metrics``) that the env reported. Episodes still running at step
        T-1 continue in the next rollout (GAE bootstraps them from V(next_obs[T-1])). The batch's
        tensors are overwritten by the next ``collect`` (plug-ins copy what they keep).
        """
        b, ep, T = self.batch, self.episode, self.cfg.num_steps
        sums = {k: torch.zeros((), device=self.device) for k in ("count", "return", "episode_len")}
        obs = self.obs
        b.next_obs.begin()
        for t in range(T):
            z = self.intrinsic.latent()
            action, logprob, value = self.agent.act(obs, z, generator=self.generator)
            res = self.env.step(action)
            done = res.terminated | res.truncated
            b.next_obs.write(t, obs, res.final_obs, done)  # s_t into b.obs[t]; s_{t+1} stored once
            b.actions[t] = action
            b.logprobs[t] = logprob
            b.values[t] = value
            b.rewards[t] = res.reward
            b.terminated[t] = res.terminated
            b.truncated[t] = res.truncated
            if b.latents is not None:
                b.latents[t] = z
            # episode statistics, batched (no host sync)
            sums["count"] += done.float().sum()
            for k, v in ep.step(res.reward, res.info, done).items():  # 0 where no episode ended
                sums[k] = sums.get(k, 0) + v.sum()
            self.intrinsic.observe_step(done)
            obs = res.obs
        b.next_obs.finish(obs)
        self.obs = obs
        b.policy_version = self.iteration
        return b, sums

    # --- 2. advantages -----------------------------------------------------------------
    @torch.no_grad()
    def next_values(self, batch: RolloutBatch) -> torch.Tensor:
        """V(next_obs) for every transition: (T, N, num_values), in minibatch-sized chunks."""
        T, N = batch.num_steps, batch.num_envs
        flat_z = flatten_time(batch.latents) if batch.latents is not None else None
        chunk = max(1, (T * N) // max(1, self.cfg.num_minibatches))
        out = []
        for i, o in zip(range(0, T * N, chunk), batch.next_obs.chunks(chunk)):
            out.append(self.agent.values(o, None if flat_z is None else flat_z[i:i + chunk]))
        return torch.cat(out).reshape(T, N, self.num_values)

    def advantages(self, batch: RolloutBatch, bonus: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(advantages (T, N), returns (T, N, num_values)) with the reward mix of the module docstring."""
        cfg = self.cfg
        ext_coef = cfg.effective_ext_coef
        next_v = self.next_values(batch)
        values = batch.values
        r_ext = batch.rewards * cfg.reward_scale
        # bootstrap_at_done="always": a termination bootstraps like a truncation (ManiSkill's convention)
        terminal = batch.terminated if cfg.bootstrap_at_done == "truncated" else torch.zeros_like(batch.terminated)
        cut = batch.dones & ~terminal
        if self.num_values == 1:
            r = ext_coef * r_ext + cfg.int_coef * bonus
            adv, ret = compute_gae(r, values[..., 0], next_v[..., 0], terminal, cut, cfg.gamma, cfg.gae_lambda)
            return adv, ret.unsqueeze(-1)
        adv_e, ret_e = compute_gae(r_ext, values[..., 0], next_v[..., 0], terminal, cut, cfg.gamma, cfg.gae_lambda)
        if self.intrinsic.episodic:
            term_i, trunc_i = terminal, cut
        else:  # non-episodic intrinsic return (RND): bootstrap through episode ends
            term_i = trunc_i = torch.zeros_like(batch.terminated)
        adv_i, ret_i = compute_gae(bonus, values[..., 1], next_v[..., 1], term_i, trunc_i, cfg.int_gamma, cfg.gae_lambda)
        return ext_coef * adv_e + cfg.int_coef * adv_i, torch.stack([ret_e, ret_i], dim=-1)

    # --- 3. PPO update -----------------------------------------------------------------
    def update(self, batch: RolloutBatch, advantages: torch.Tensor, returns: torch.Tensor) -> dict[str, torch.Tensor]:
        """PPO epochs over the batch; returns 0-d tensors of losses/* statistics."""
        cfg = self.cfg
        frac = 1.0 - self.iteration / self.num_iterations  # 1 at the first iteration
        if cfg.anneal_lr:
            for g in self.optimizer.param_groups:
                g["lr"] = frac * cfg.learning_rate
        clip = cfg.clip_coef * frac if cfg.clip_decay else cfg.clip_coef
        B = batch.num_steps * batch.num_envs
        num_mb = max(1, min(cfg.num_minibatches, B // cfg.min_minibatch_size))
        mb_size = B // num_mb
        obs = flatten_time(batch.obs)
        actions = flatten_time(batch.actions)
        latents = flatten_time(batch.latents) if batch.latents is not None else None
        old_logprobs = batch.logprobs.reshape(B)
        old_values = batch.values.reshape(B, self.num_values)
        adv_all = advantages.reshape(B)
        ret_all = returns.reshape(B, self.num_values)
        stats = {k: torch.zeros((), device=self.device) for k in
                 ("policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac")}
        n_updates = 0
        stopped_early = False
        for _epoch in range(cfg.update_epochs):
            perm = torch.randperm(B, device=self.device, generator=self.generator)
            for start in range(0, num_mb * mb_size, mb_size):
                idx = perm[start:start + mb_size]
                new_logprob, entropy, new_values = self.agent.score_actions(
                    {k: v[idx] for k, v in obs.items()}, actions[idx], None if latents is None else latents[idx]
                )
                log_ratio = new_logprob - old_logprobs[idx]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    old_approx_kl = (-log_ratio).mean()
                    approx_kl = ((ratio - 1) - log_ratio).mean()
                    clipfrac = ((ratio - 1.0).abs() > clip).float().mean()
                mb_adv = adv_all[idx]
                if cfg.norm_adv and mb_adv.numel() > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - clip, 1 + clip)).mean()
                mb_ret = ret_all[idx]
                if cfg.clip_vloss:
                    v_clipped = old_values[idx] + (new_values - old_values[idx]).clamp(-clip, clip)
                    v_loss = 0.5 * torch.max((new_values - mb_ret) ** 2, (v_clipped - mb_ret) ** 2).mean()
                else:
                    v_loss = 0.5 * ((new_values - mb_ret) ** 2).mean()
                ent = entropy.mean()
                loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.agent.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for k, v in (("policy_loss", pg_loss), ("value_loss", v_loss), ("entropy", ent),
                             ("approx_kl", approx_kl), ("old_approx_kl", old_approx_kl), ("clipfrac", clipfrac)):
                    stats[k] += v.detach()
                n_updates += 1
            # one host sync per epoch (not per step) to honour target_kl, as in CleanRL/ManiSkill
            if cfg.target_kl is not None and float(approx_kl) > cfg.target_kl:
                stopped_early = True
                break
        out = {k: v / max(n_updates, 1) for k, v in stats.items()}
        with torch.no_grad():
            y = ret_all[:, 0]
            var_y = y.var()
            out["explained_variance"] = torch.where(
                var_y > 0, 1 - (y - old_values[:, 0]).var() / var_y, torch.full_like(var_y, float("nan"))
            )
        out["clip_coef"] = torch.tensor(clip)
        out["learning_rate"] = torch.tensor(self.optimizer.param_groups[0]["lr"])
        out["early_stop"] = torch.tensor(float(stopped_early))
        return out

    # --- 4. one iteration --------------------------------------------------------------
    def iterate(self) -> dict[str, Any]:
        """Collect, bonus, GAE, PPO update, intrinsic update. Returns the metrics row (host floats)."""
        t0 = time.perf_counter()
        it = self.iteration + 1
        self.agent.eval()
        batch, sums = self.collect()
        # reward-free: the plug-ins see zero task reward (the same tensors otherwise)
        seen = dataclasses.replace(batch, rewards=self.zero_rewards) if self.cfg.reward_free else batch
        bonus_raw = self.intrinsic.compute(seen)
        if bonus_raw.shape != batch.rewards.shape:
            raise ValueError(
                f"intrinsic reward {self.method!r} returned a bonus of shape {tuple(bonus_raw.shape)}, "
                f"expected (T, N) = {tuple(batch.rewards.shape)}"
            )
        bonus_raw = bonus_raw.float()
        bonus = self.bonus_normalizer(bonus_raw, dones=batch.dones) if self.cfg.normalize_bonus else bonus_raw
        advantages, returns = self.advantages(batch, bonus)
        self.agent.train()
        losses = self.update(batch, advantages, returns)
        self.agent.eval()
        if self.intrinsic.update(seen) is not None:  # returning floats would be a host sync per iteration
            raise TypeError(f"intrinsic reward {self.method!r}: update() must return None; "
                            "report diagnostics through metrics() (0-d tensors)")
        self.iteration = it
        self.env_steps += self.cfg.batch_size
        dt = time.perf_counter() - t0
        self.train_time_s += dt
        return self._metrics_row(batch, sums, bonus_raw, bonus, losses, advantages, dt)

    def _metrics_row(self, batch, sums, bonus_raw, bonus, losses, advantages, dt: float) -> dict[str, Any]:
        """Every scalar of the iteration in ONE device->host copy; ``intrinsic/k`` for each ``metrics()`` key k.
        Also sets ``nonfinite`` (the divergence guard's verdict, ``cvm_bench/divergence.py``) from the same copy."""
        scalars: dict[str, torch.Tensor] = {f"sum/{k}": v for k, v in sums.items()}
        scalars.update(health_scalars({"policy": self.agent}, {"bonus": bonus_raw, "advantages": advantages}))
        scalars["train/reward_mean"] = batch.rewards.mean()
        scalars["intrinsic/bonus_mean"] = bonus_raw.mean()
        scalars["intrinsic/bonus_norm_mean"] = bonus.mean()
        for k, v in (self.intrinsic.metrics() or {}).items():
            scalars[f"intrinsic/{k}"] = torch.as_tensor(v, dtype=torch.float32, device=self.device)
        for k, v in losses.items():
            scalars[f"losses/{k}"] = v.to(self.device, torch.float32)
        names = list(scalars)
        host = dict(zip(names, torch.stack([scalars[k].reshape(()).float() for k in names]).tolist()))
        # explained_variance is NaN by definition when the returns do not vary: not a divergence
        self.nonfinite = nonfinite(host, [k for k in host if k.startswith("losses/") and k != "losses/explained_variance"])
        host = {k: v for k, v in host.items() if not k.startswith(GUARD)}

        row: dict[str, Any] = {"iteration": self.iteration, "env_steps": self.env_steps,
                               "charts/SPS": self.cfg.batch_size / max(dt, 1e-9)}
        count = host["sum/count"]
        row["train/episodes"] = int(count)
        for k in self.episode.names:  # None: no episode ended, or the env never reported the metric
            row[f"train/{k}"] = _finite(host[f"sum/{k}"] / count) if count and f"sum/{k}" in host else None
        for k, v in host.items():
            if not k.startswith("sum/"):
                row[k] = _finite(v)
        return row

    # --- 5. state ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that decides the future of the run (tensors and plain Python), for ``torch.save``.
        (The configuration is the checkpoint's, written and checked by the run loop.)"""
        return {
            "iteration": self.iteration, "env_steps": self.env_steps,
            "time_s": self.time_s, "train_time_s": self.train_time_s,
            "agent": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
            "intrinsic": self.intrinsic.state_dict(), "bonus_normalizer": self.bonus_normalizer.state_dict(),
            "env": self.env.state_dict(), "episode": self.episode.state_dict(),
            "rng": {**rng_state(portable=True), "generator": self.generator.get_state()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` (of a trainer of the same configuration: the run loop checks it)."""
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.intrinsic.load_state_dict(state["intrinsic"])
        self.bonus_normalizer.load_state_dict(state["bonus_normalizer"])
        self.obs = self.env.load_state_dict(state["env"])  # the episodes in progress, rebuilt exactly
        self.episode.load_state_dict(state["episode"])
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
        self.time_s = float(state["time_s"])
        self.train_time_s = float(state["train_time_s"])
        set_rng_state(state["rng"])  # last: rebuilding the envs may draw from the global RNGs
        self.generator.set_state(state["rng"]["generator"])

    def close(self) -> None:
        self.env.close()


def _finite(x: float | None) -> float | None:
    """A JSON-safe number: NaN and inf become None."""
    if x is None or not np.isfinite(x):
        return None
    return float(x)
