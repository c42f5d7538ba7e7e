"""PPO for device-resident ManiSkill batches, with the intrinsic-reward seam. Names no method.

One iteration (``shared/DESIGN.md``, data flow)::

    T steps:  z = intrinsic.latent(); a ~ pi(.|s, z); env.step; intrinsic.observe_step(dones)
    b = intrinsic.compute(batch)                       (T, N) raw bonus, once per rollout
    r = ext_coef * reward_scale * r_ext + int_coef * normalise(b)
    GAE (truncations bootstrap from V(final obs); terminations too with
         bootstrap_at_done="always", ManiSkill's convention) -> PPO epochs
    intrinsic.update(batch)                            encoder / predictor training

Run directory, checkpoints and resume
-------------------------------------
Checkpoints are taken at *boundaries*: every ``cfg.checkpoint_interval`` iterations and
after the last one. At a boundary the trainer evaluates the policy (on the training
envs), saves everything that decides the rest of the run (policy, optimiser, intrinsic
module, reward normaliser, RNG states, counters) atomically, and the next iteration
starts from a fresh ``reset`` seeded by (seed, iteration). The episodes running at a
boundary are therefore cut there (recorded as truncated at the rollout's last step,
bootstrapped from V(s_T)), in an interrupted run and an uninterrupted run alike, which
is what makes ``--resume`` reproduce the uninterrupted run exactly on CPU: the sim
state never has to be saved. ``metrics.jsonl`` is cut back to the checkpoint on resume
and TensorBoard purges the steps after it.
"""

from __future__ import annotations

import json
import math
import os
import platform
import random
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cvm_bench.agents import intrinsic as intrinsic_registry
from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.envs import VecEnv, make_vec_env, resolve_sim_backend
from cvm_bench.agents.intrinsic.normalize import RewardNormalizer
from cvm_bench.agents.networks import ActorCritic
from cvm_bench.agents.types import RolloutBatch
from cvm_bench.io import atomic_torch_save, atomic_write_text
from cvm_bench.agents.storage import compute_gae, flatten_time

CKPT_FORMAT = "cvm-bench-checkpoint"
CKPT_VERSION = 1


def check_method(method: str) -> str:
    """``method`` when registered (``ppo`` is plain PPO); ValueError listing the valid methods otherwise."""
    intrinsic_registry.check_name(method)
    return method


def _seed_from(*ints: int) -> int:
    """A 31-bit seed derived from integers (independent streams for resets, eval, sampling)."""
    return int(np.random.SeedSequence([int(i) & 0xFFFFFFFF for i in ints]).generate_state(1)[0] % (2**31 - 1))


def _json_float(x: float | None) -> float | None:
    if x is None or not math.isfinite(float(x)):
        return None
    return float(x)


def run_metadata() -> dict[str, Any]:
    """Versions, git commit and hardware of this machine, stored in ``config.json``."""
    import gymnasium

    versions = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
                "gymnasium": gymnasium.__version__}
    for mod in ("mani_skill", "sapien", "cvm_bench"):
        try:
            versions[mod] = getattr(__import__(mod), "__version__", None)
        except Exception:  # noqa: BLE001 (a missing optional package is just not reported)
            versions[mod] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10,
        ).stdout.strip() or None
    except Exception:  # noqa: BLE001
        commit = None
    hardware = {"platform": platform.platform(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
                "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    return {"versions": versions, "git_commit": commit, "hardware": hardware}


# ----------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------
def checkpoint_paths(run_dir: Path) -> list[Path]:
    """``checkpoints/ckpt_XXXXXX.pt`` files of a run, oldest first."""
    d = Path(run_dir) / "checkpoints"
    return sorted(d.glob("ckpt_*.pt")) if d.is_dir() else []


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint written by this trainer; ValueError (not a traceback) if truncated or foreign."""
    path = Path(path)
    try:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001
            if "Weights only load failed" not in str(e):
                raise
            ckpt = torch.load(path, map_location="cpu", weights_only=False)  # own run dir: trusted objects
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"checkpoint {path} is truncated or not a checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"checkpoint {path} is not a cvm-bench training checkpoint (no {CKPT_FORMAT!r} format tag)")
    if ckpt.get("version") != CKPT_VERSION:
        raise ValueError(f"checkpoint {path} has format version {ckpt.get('version')!r}; this trainer reads {CKPT_VERSION}")
    return ckpt


def _np_rng_state() -> tuple:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return (name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached))


def _set_np_rng_state(state: tuple) -> None:
    name, keys, pos, has_gauss, cached = state
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


# ----------------------------------------------------------------------------------------
# the trainer
# ----------------------------------------------------------------------------------------
class PPOTrainer:
    """Owns env, agent, optimiser, intrinsic module and reward normaliser of one run.

    Use ``train(cfg, out_dir)``; the class is public for tests and tools.
    """

    def __init__(self, cfg: TrainConfig, env: VecEnv | None = None):
        self.cfg = cfg
        self.method = check_method(cfg.method)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.env = env if env is not None else make_vec_env(cfg)
        self.device = self.env.device
        self.obs = self.env.reset(seed=_seed_from(cfg.seed, 0))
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
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(_seed_from(cfg.seed, 1))
        self.iteration = 0  # iterations completed
        self.env_steps = 0
        self.time_s = 0.0  # wall time of the run (over resumes)
        self.train_time_s = 0.0  # time spent collecting + updating (SPS denominator)
        self.last_eval: dict[str, Any] | None = None
        self.last_intrinsic: dict[str, float] = {}
        self._alloc_storage()
        self._reset_episode_stats()

    # --- storage -------------------------------------------------------------------------
    def _alloc_storage(self) -> None:
        T, N, dev = self.cfg.num_steps, self.cfg.num_envs, self.device
        self.buf_obs = {k: torch.zeros((T, N, *v.shape[1:]), dtype=v.dtype, device=dev) for k, v in self.obs.items()}
        self.buf_next_obs = {k: torch.zeros_like(v) for k, v in self.buf_obs.items()}
        if self.spec.num_actions is not None:
            self.buf_actions = torch.zeros((T, N), dtype=torch.int64, device=dev)
        else:
            self.buf_actions = torch.zeros((T, N, self.spec.action_dim), dtype=torch.float32, device=dev)
        self.buf_logprobs = torch.zeros((T, N), device=dev)
        self.buf_values = torch.zeros((T, N, self.num_values), device=dev)
        self.buf_rewards = torch.zeros((T, N), device=dev)
        self.buf_terminated = torch.zeros((T, N), dtype=torch.bool, device=dev)
        self.buf_truncated = torch.zeros((T, N), dtype=torch.bool, device=dev)
        self.buf_latents = torch.zeros((T, N, self.latent_dim), device=dev) if self.latent_dim else None

    def _reset_episode_stats(self) -> None:
        N, dev = self.cfg.num_envs, self.device
        self.ep_return = torch.zeros(N, device=dev)
        self.ep_len = torch.zeros(N, device=dev)
        self.ep_success_once = torch.zeros(N, dtype=torch.bool, device=dev)

    @property
    def num_iterations(self) -> int:
        return self.cfg.num_iterations

    def is_boundary(self, iteration: int) -> bool:
        """True after iteration ``iteration`` (1-based): evaluate + checkpoint there."""
        return iteration % self.cfg.checkpoint_interval == 0 or iteration == self.num_iterations

    # --- rollout ---------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self, cut_at_end: bool) -> tuple[RolloutBatch, dict[str, torch.Tensor]]:
        """T steps of N envs -> RolloutBatch (T, N, ...) on the env device, plus episode sums.

        cut_at_end: the next iteration starts with a boundary reset, so the episodes still
        running are marked truncated at step T-1 (they bootstrap from V(next_obs[T-1])).
        Episode sums (0-d tensors): count, return, success_once, episode_len, coverage
        over episodes that ended during the rollout (naturally, not by the cut).
        The batch views the trainer's preallocated buffers: valid until the next ``collect``
        (intrinsic modules copy what they keep).
        """
        T = self.cfg.num_steps
        dev = self.device
        sums = {k: torch.zeros((), device=dev) for k in ("count", "return", "success_once", "episode_len", "coverage")}
        has_success = has_coverage = False
        obs = self.obs
        for t in range(T):
            z = self.intrinsic.latent()
            action, logprob, value = self.agent.act(obs, z, generator=self.generator)
            res = self.env.step(action)
            for k in obs:
                self.buf_obs[k][t] = obs[k]
                self.buf_next_obs[k][t] = res.final_obs[k]
            self.buf_actions[t] = action
            self.buf_logprobs[t] = logprob
            self.buf_values[t] = value
            self.buf_rewards[t] = res.reward
            self.buf_terminated[t] = res.terminated
            if self.buf_latents is not None:
                self.buf_latents[t] = z
            done = res.terminated | res.truncated
            # episode statistics, batched (no host sync)
            self.ep_return += res.reward
            self.ep_len += 1
            if res.success is not None:
                has_success = True
                self.ep_success_once |= res.success
            donef = done.float()
            sums["count"] += donef.sum()
            sums["return"] += (self.ep_return * donef).sum()
            sums["episode_len"] += (self.ep_len * donef).sum()
            sums["success_once"] += (self.ep_success_once.float() * donef).sum()
            if res.coverage is not None:
                has_coverage = True
                sums["coverage"] += (res.coverage * donef).sum()
            keep = (~done).float()
            self.ep_return *= keep
            self.ep_len *= keep
            self.ep_success_once &= ~done
            truncated = res.truncated
            if cut_at_end and t == T - 1:
                truncated = torch.ones_like(truncated)
            self.buf_truncated[t] = truncated
            self.intrinsic.observe_step(res.terminated | truncated)
            obs = res.obs
        self.obs = obs
        if not has_success:
            sums.pop("success_once")
        if not has_coverage:
            sums.pop("coverage")
        batch = RolloutBatch(
            obs=self.buf_obs, next_obs=self.buf_next_obs, actions=self.buf_actions, rewards=self.buf_rewards,
            terminated=self.buf_terminated, truncated=self.buf_truncated, latents=self.buf_latents,
            logprobs=self.buf_logprobs, values=self.buf_values[..., 0], policy_version=self.iteration,
        )
        return batch, sums

    @torch.no_grad()
    def next_values(self, batch: RolloutBatch) -> torch.Tensor:
        """V(next_obs) for every transition: (T, N, num_values), in minibatch-sized chunks."""
        T, N = batch.num_steps, batch.num_envs
        flat_obs = flatten_time(batch.next_obs)
        flat_z = flatten_time(batch.latents) if batch.latents is not None else None
        chunk = max(1, (T * N) // max(1, self.cfg.num_minibatches))
        out = []
        for i in range(0, T * N, chunk):
            o = {k: v[i:i + chunk] for k, v in flat_obs.items()}
            out.append(self.agent.values(o, None if flat_z is None else flat_z[i:i + chunk]))
        return torch.cat(out).reshape(T, N, self.num_values)

    def advantages(self, batch: RolloutBatch, bonus: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(advantages (T, N), returns (T, N, num_values)) with the reward mix of the module docstring."""
        cfg = self.cfg
        ext_coef = cfg.effective_ext_coef
        next_v = self.next_values(batch)
        values = self.buf_values
        r_ext = batch.rewards * cfg.reward_scale
        # bootstrap_at_done="always": a termination bootstraps like a truncation (ManiSkill's convention)
        terminal = batch.terminated if cfg.bootstrap_at_done == "truncated" else torch.zeros_like(batch.terminated)
        ended = batch.terminated | batch.truncated
        if self.num_values == 1:
            r = ext_coef * r_ext + cfg.int_coef * bonus
            adv, ret = compute_gae(r, values[..., 0], next_v[..., 0], terminal, ended & ~terminal,
                                   cfg.gamma, cfg.gae_lambda)
            return adv, ret.unsqueeze(-1)
        adv_e, ret_e = compute_gae(r_ext, values[..., 0], next_v[..., 0], terminal, ended & ~terminal,
                                   cfg.gamma, cfg.gae_lambda)
        if cfg.int_episodic:
            term_i, trunc_i = terminal, ended & ~terminal
        else:  # non-episodic intrinsic return (RND): bootstrap through episode ends
            term_i = trunc_i = torch.zeros_like(batch.terminated)
        adv_i, ret_i = compute_gae(bonus, values[..., 1], next_v[..., 1], term_i, trunc_i, cfg.int_gamma, cfg.gae_lambda)
        return ext_coef * adv_e + cfg.int_coef * adv_i, torch.stack([ret_e, ret_i], dim=-1)

    # --- update ----------------------------------------------------------------------------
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
        old_values = self.buf_values.reshape(B, self.num_values)
        adv_all = advantages.reshape(B)
        ret_all = returns.reshape(B, self.num_values)
        stats = {k: torch.zeros((), device=self.device) for k in
                 ("policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac")}
        n_updates = torch.zeros((), device=self.device)
        stopped_early = False
        for _epoch in range(cfg.update_epochs):
            perm = torch.randperm(B, device=self.device, generator=self.generator)
            for start in range(0, num_mb * mb_size, mb_size):
                idx = perm[start:start + mb_size]
                mb_obs = {k: v[idx] for k, v in obs.items()}
                new_logprob, entropy, new_values = self.agent.evaluate(
                    mb_obs, actions[idx], None if latents is None else latents[idx]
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
        out = {k: v / n_updates.clamp(min=1) for k, v in stats.items()}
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

    # --- one iteration ---------------------------------------------------------------------
    def iterate(self) -> dict[str, Any]:
        """Collect, compute bonus, GAE, PPO update, intrinsic update. Returns the metrics row."""
        t0 = time.perf_counter()
        it = self.iteration + 1
        if self.iteration > 0 and self.is_boundary(self.iteration):
            self.obs = self.env.reset(seed=_seed_from(self.cfg.seed, self.iteration))
            self._reset_episode_stats()
        self.agent.eval()
        batch, sums = self.collect(cut_at_end=self.is_boundary(it) and it < self.num_iterations)
        bonus_raw = self.intrinsic.compute(batch)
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
        int_stats = self.intrinsic.update(batch) or {}
        int_metrics = self.intrinsic.metrics() or {}
        self.iteration = it
        self.env_steps += self.cfg.batch_size
        dt = time.perf_counter() - t0
        self.train_time_s += dt

        # --- host-side logging: every scalar of the iteration in ONE device->host copy ---
        scalars: dict[str, torch.Tensor] = {f"sum/{k}": v for k, v in sums.items()}
        scalars["train/reward_mean"] = batch.rewards.mean()
        scalars["intrinsic/bonus_mean"] = bonus_raw.mean()
        scalars["intrinsic/bonus_norm_mean"] = bonus.mean()
        for k, v in int_metrics.items():
            scalars[f"intrinsic/{k}"] = torch.as_tensor(v, dtype=torch.float32, device=self.device)
        for k, v in losses.items():
            scalars[f"losses/{k}"] = v.to(self.device, torch.float32)
        names = list(scalars)
        values = torch.stack([scalars[k].reshape(()).float() for k in names]).tolist()
        host = dict(zip(names, values))
        host.update({f"intrinsic/{k}": float(v) for k, v in int_stats.items()})  # update() returns floats

        row: dict[str, Any] = {"iteration": it, "env_steps": self.env_steps}
        count = host["sum/count"]
        row["charts/SPS"] = self.cfg.batch_size / max(dt, 1e-9)
        row["train/episodes"] = int(count)
        for k in ("return", "episode_len", "success_once"):
            row[f"train/{k}"] = _json_float(host[f"sum/{k}"] / count) if count and f"sum/{k}" in host else None
        if self.env.has_episode_records or "sum/coverage" in host:
            row["train/coverage"] = _json_float(host["sum/coverage"] / count) if count and "sum/coverage" in host else None
        for k, v in host.items():
            if not k.startswith("sum/"):
                row[k] = _json_float(v)
        for k in list(int_metrics) + list(int_stats):
            self.last_intrinsic[k] = row[f"intrinsic/{k}"]
        row.setdefault("intrinsic/logdet", None)
        row.setdefault("intrinsic/drift", None)
        return row

    # --- evaluation ------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self, episodes: int, uniform_random: bool = False) -> tuple[dict[str, Any], list[dict]]:
        """Run ``episodes`` episodes (rounds of N, one episode per env each) on the training envs.

        The envs are reset with eval seeds (the same episodes at every evaluation); the next
        iteration resets them again (evaluation happens only at boundaries). The latent z
        of latent-conditioned methods is drawn once per evaluation and held fixed.
        Returns (metrics: eval/success_once, eval/success_at_end, eval/coverage, eval/return,
        eval/episode_len, eval/episodes; the room-coverage episode records).
        ``uniform_random``: act uniformly at random instead (the random-policy baseline, same episodes).
        """
        N, dev = self.cfg.num_envs, self.device
        rounds = -(-episodes // N)
        gen = torch.Generator(device=dev)
        gen.manual_seed(_seed_from(self.cfg.seed, 2, self.iteration))
        horizon = self.env.max_episode_steps or 1000
        success_once, success_end, coverage, returns, lengths = [], [], [], [], []
        records: list[dict] = []
        has_success = has_coverage = False
        for r in range(rounds):
            obs = self.env.reset(seed=_seed_from(self.cfg.seed, 3, r))
            z = self.intrinsic.latent()
            active = torch.ones(N, dtype=torch.bool, device=dev)
            s_once = torch.zeros(N, dtype=torch.bool, device=dev)
            s_end = torch.zeros(N, dtype=torch.bool, device=dev)
            cov = torch.zeros(N, device=dev)
            ret = torch.zeros(N, device=dev)
            length = torch.zeros(N, device=dev)
            round_records: list[dict | None] = [None] * N
            for _ in range(horizon):
                if uniform_random:
                    action = self._uniform_action(gen)
                else:
                    action, _, _ = self.agent.act(obs, z, deterministic=self.cfg.eval_deterministic, generator=gen)
                res = self.env.step(action)
                ret += res.reward * active
                length += active.float()
                done = res.terminated | res.truncated
                newly = done & active
                if res.success is not None:
                    has_success = True
                    s_once |= res.success & active
                    s_end = torch.where(newly, res.success, s_end)
                if res.coverage is not None:
                    has_coverage = True
                    cov = torch.where(newly, res.coverage, cov)
                if self.env.has_episode_records and bool(newly.any()):  # eval only: fetch finished records
                    recs = self.env.episode_records()
                    for i in torch.nonzero(newly).flatten().tolist():
                        round_records[i] = recs[i]
                active &= ~done
                obs = res.obs
            take = min(N, episodes - r * N)
            success_once.append(s_once[:take])
            success_end.append(s_end[:take])
            coverage.append(cov[:take])
            returns.append(ret[:take])
            lengths.append(length[:take])
            records.extend(rec for rec in round_records[:take] if rec is not None)
        out: dict[str, Any] = {"eval/episodes": episodes}
        out["eval/return"] = float(torch.cat(returns).mean())
        out["eval/episode_len"] = float(torch.cat(lengths).mean())
        out["eval/success_once"] = float(torch.cat(success_once).float().mean()) if has_success else None
        out["eval/success_at_end"] = float(torch.cat(success_end).float().mean()) if has_success else None
        out["eval/coverage"] = float(torch.cat(coverage).mean()) if has_coverage else None
        return out, records

    def _uniform_action(self, gen: torch.Generator) -> torch.Tensor:
        """(N,) int64 uniform over the discrete actions, or (N, A) uniform in the Box bounds."""
        N = self.cfg.num_envs
        if self.spec.num_actions is not None:
            return torch.randint(0, self.spec.num_actions, (N,), device=self.device, generator=gen)
        u = torch.rand((N, self.spec.action_dim), device=self.device, generator=gen)
        low, high = self.env.action_low.reshape(-1), self.env.action_high.reshape(-1)
        return low + u * (high - low)

    # --- state -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that decides the future of the run, for ``torch.save``."""
        cuda_rng = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
        return {
            "format": CKPT_FORMAT, "version": CKPT_VERSION,
            "config": asdict(self.cfg), "config_hash": self.cfg.config_hash(),
            "iteration": self.iteration, "env_steps": self.env_steps,
            "time_s": self.time_s, "train_time_s": self.train_time_s,
            "agent": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
            "intrinsic": self.intrinsic.state_dict(), "bonus_normalizer": self.bonus_normalizer.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "cuda": cuda_rng, "numpy": _np_rng_state(),
                    "python": random.getstate(), "generator": self.generator.get_state()},
            "last_eval": self.last_eval, "last_intrinsic": dict(self.last_intrinsic),
        }

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        if ckpt["config_hash"] != self.cfg.config_hash():
            changed = sorted(k for k, v in asdict(self.cfg).items() if ckpt["config"].get(k) != v)
            raise ValueError(f"checkpoint was written by a different configuration (fields differ: {', '.join(changed)})")
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.intrinsic.load_state_dict(ckpt["intrinsic"])
        self.bonus_normalizer.load_state_dict(ckpt["bonus_normalizer"])
        self.iteration = int(ckpt["iteration"])
        self.env_steps = int(ckpt["env_steps"])
        self.time_s = float(ckpt["time_s"])
        self.train_time_s = float(ckpt["train_time_s"])
        self.last_eval = ckpt["last_eval"]
        self.last_intrinsic = dict(ckpt["last_intrinsic"])
        rng = ckpt["rng"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        _set_np_rng_state(rng["numpy"])
        py = rng["python"]
        random.setstate((py[0], tuple(py[1]), py[2]))
        self.generator.set_state(rng["generator"])

    def close(self) -> None:
        self.env.close()


# ----------------------------------------------------------------------------------------
# the run directory
# ----------------------------------------------------------------------------------------
def _truncate_metrics(path: Path, max_iteration: int) -> None:
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["iteration"] <= max_iteration:
                keep.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            break  # a torn last line from a kill
    atomic_write_text(path, "".join(line + "\n" for line in keep))


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, progress: bool = True) -> dict:
    """Train ``cfg`` into the run directory ``out_dir``; returns the ``final.json`` content.

    ``resume=True`` continues from the newest checkpoint in ``out_dir`` (or starts fresh
    when there is none); a finished run (``final.json`` exists) is returned as is.
    Without ``resume`` an existing run in ``out_dir`` is an error.
    """
    out = Path(out_dir)
    final_path = out / "final.json"
    ckpts = checkpoint_paths(out)
    if not resume and (final_path.exists() or ckpts):
        raise ValueError(f"run directory {out} already holds a run; pass resume=True (--resume) or choose another --out")
    check_method(cfg.method)
    if resume and final_path.exists():
        final = json.loads(final_path.read_text())
        if final.get("config_hash") != cfg.config_hash():
            raise ValueError(f"run directory {out} holds a finished run of a different configuration")
        return final
    ckpt = load_checkpoint(ckpts[-1]) if (resume and ckpts) else None
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    threads_before = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    elif resolve_sim_backend(cfg.sim_backend) == "cpu":
        torch.set_num_threads(1)
    try:
        return _train(cfg, out, ckpt, progress)
    finally:
        torch.set_num_threads(threads_before)


def _train(cfg: TrainConfig, out: Path, ckpt: dict | None, progress: bool) -> dict:
    trainer = PPOTrainer(cfg)
    try:
        if ckpt is not None:
            trainer.load_state_dict(ckpt)
        else:
            meta = run_metadata()
            atomic_write_text(out / "config.json", json.dumps({**asdict(cfg), **meta}, indent=2, default=str) + "\n")
        return _run_loop(trainer, out, progress)
    finally:
        trainer.close()


def _run_loop(trainer: PPOTrainer, out: Path, progress: bool) -> dict:
    cfg = trainer.cfg
    metrics_path = out / "metrics.jsonl"
    _truncate_metrics(metrics_path, trainer.iteration)
    writer = None
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        # drop events logged after the checkpoint by a killed run (the step axis is env_steps)
        writer = SummaryWriter(str(out / "tb"), purge_step=trainer.env_steps + 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.num_iterations * cfg.batch_size, initial=trainer.env_steps, unit="step",
                   unit_scale=True, desc=f"{cfg.task} {cfg.method} s{cfg.seed}", file=sys.stderr, dynamic_ncols=True)
    t_start = time.perf_counter()
    time_base = trainer.time_s
    try:
        with open(metrics_path, "a") as metrics_file:
            while trainer.iteration < cfg.num_iterations:
                row = trainer.iterate()
                records: list[dict] = []
                if trainer.is_boundary(trainer.iteration):
                    if cfg.eval_episodes > 0:
                        eval_metrics, records = trainer.evaluate(cfg.eval_episodes)
                        trainer.last_eval = eval_metrics
                        row.update(eval_metrics)
                trainer.time_s = time_base + (time.perf_counter() - t_start)
                row["time_s"] = trainer.time_s
                metrics_file.write(json.dumps(row) + "\n")
                metrics_file.flush()
                if writer is not None:
                    for k, v in row.items():
                        if "/" in k and isinstance(v, (int, float)) and v is not None:
                            writer.add_scalar(k, v, trainer.env_steps)
                    writer.flush()
                if trainer.is_boundary(trainer.iteration):
                    if trainer.iteration == cfg.num_iterations and records:
                        _save_records(out / "eval", records)
                    _save_checkpoint(trainer, out)
                if bar is not None:
                    bar.update(cfg.batch_size)
                    post = {"SPS": f"{row['charts/SPS']:.0f}"}
                    if row.get("train/return") is not None:
                        post["ret"] = f"{row['train/return']:.3g}"
                    if row.get("train/success_once") is not None:
                        post["succ"] = f"{row['train/success_once']:.2f}"
                    if row.get("train/coverage") is not None:
                        post["cov"] = f"{row['train/coverage']:.3f}"
                    bar.set_postfix(post, refresh=False)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    final = final_record(trainer)
    atomic_write_text(out / "final.json", json.dumps(final, indent=2) + "\n")
    return final


def _save_records(eval_dir: Path, records: list[dict]) -> None:
    eval_dir.mkdir(parents=True, exist_ok=True)
    for i, rec in enumerate(records):
        atomic_write_text(eval_dir / f"episode_{i:03d}.json", json.dumps(rec) + "\n")


def _save_checkpoint(trainer: PPOTrainer, out: Path) -> None:
    d = out / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    atomic_torch_save(trainer.state_dict(), d / f"ckpt_{trainer.iteration:06d}.pt")
    for old in checkpoint_paths(out)[: -trainer.cfg.keep_checkpoints]:
        old.unlink(missing_ok=True)


def final_record(trainer: PPOTrainer) -> dict[str, Any]:
    """The ``final.json`` content (see the training-runs contract)."""
    cfg = trainer.cfg
    ev = trainer.last_eval or {}
    return {
        "task": cfg.task, "method": cfg.method, "seed": cfg.seed, "total_steps": cfg.total_steps,
        "env_steps": trainer.env_steps,
        "success_rate": ev.get("eval/success_once"),
        "success_at_end": ev.get("eval/success_at_end"),
        "coverage": ev.get("eval/coverage"),
        "return": ev.get("eval/return"),
        "sps": trainer.env_steps / trainer.train_time_s if trainer.train_time_s > 0 else None,
        "wall_time_s": trainer.time_s,
        "logdet_growth": trainer.last_intrinsic.get("logdet_growth"),
        "drift": trainer.last_intrinsic.get("drift"),
        "config_hash": cfg.config_hash(),
    }
