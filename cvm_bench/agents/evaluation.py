"""Evaluation of a policy on its OWN envs, so that evaluating never changes what is trained.

The evaluation envs (``make_vec_env(cfg, purpose="eval")``) are built lazily, once, and
never share state with the training envs: a training episode is never cut or reset by an
evaluation, and an evaluation draws only from its own seeded generator (policy sampling,
uniform-random actions) with the process-wide RNGs saved and restored around it (building
or resetting an in-process ManiSkill env reseeds torch's global RNG). Before every
evaluation the episode counters are reset, so every evaluation plays the same episodes
(env i's k-th episode is seeded by (run seed, "eval", i, k), see ``agents/envs.py``).

What it costs: ``eval_schedule`` decides how many episodes and when (see
``TrainConfig.eval_episodes``); the cost is at most ``episodes x horizon`` env steps per
evaluation. ``Evaluator.play`` plays one evaluation of a trainer's ``actor`` (any trainer: PPO
and offline SAC+BC build theirs, ``cvm_bench.training.Trainer``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.envs import VecEnv, make_vec_env
from cvm_bench.agents.types import Actor, EnvSpec
from cvm_bench.metrics import EpisodeStats, Metric
from cvm_bench.seeding import derive_seed, isolated_rngs

AUTO_MAX_EPISODES = 10  # the automatic rule's ceiling on episodes per evaluation
DEFAULT_HORIZON = 1000  # assumed episode length of a task without a time limit


def eval_schedule(cfg: TrainConfig, horizon: int | None) -> tuple[int, list[int]]:
    """(episodes per evaluation, the 1-based iterations after which to evaluate); (0, []) when off.

    Evaluations happen every ``cfg.eval_interval`` iterations and after the last one.
    ``cfg.eval_episodes=None`` (automatic): evaluating may cost at most as many env steps as
    training, so n = min(10, total_steps // (evaluations x horizon)) episodes per evaluation;
    when that is 0, only the last iteration is evaluated, with
    n = max(1, min(10, total_steps // horizon)) episodes.
    """
    its = sorted({*range(cfg.eval_interval, cfg.num_iterations + 1, cfg.eval_interval), cfg.num_iterations})
    if cfg.eval_episodes is not None:
        return (cfg.eval_episodes, its) if cfg.eval_episodes > 0 else (0, [])
    h = horizon or DEFAULT_HORIZON
    n = min(AUTO_MAX_EPISODES, cfg.total_steps // (len(its) * h))
    if n >= 1:
        return n, its
    return max(1, min(AUTO_MAX_EPISODES, cfg.total_steps // h)), [cfg.num_iterations]


def describe_eval_schedule(cfg: TrainConfig, horizon: int | None) -> str:
    """One line stating the evaluation cost of a run, printed when training starts."""
    n, its = eval_schedule(cfg, horizon)
    if not n:
        return "evaluation: off (eval_episodes=0)"
    h = horizon or DEFAULT_HORIZON
    where = "at the end" if its == [cfg.num_iterations] else f"at {len(its)} points of the run"
    rule = " (automatic: at most the training budget; set eval_episodes to choose)" if cfg.eval_episodes is None else ""
    return (f"evaluation: {n} episodes x up to {h} steps = up to {n * h} env steps, {where}{rule}; "
            f"training: {cfg.num_iterations * cfg.batch_size} env steps")


class Evaluator:
    """Plays evaluation episodes of a policy on separate envs.

    env: a ready eval ``VecEnv`` (tests); otherwise ``make_env(num_envs)`` builds one on the
    first ``evaluate`` (default ``make_vec_env(cfg, purpose="eval", num_envs=...)``), with
    min(cfg.num_envs, episodes) envs.
    """

    def __init__(self, cfg: TrainConfig, env: VecEnv | None = None,
                 make_env: Callable[[int], VecEnv] | None = None):
        self.cfg = cfg
        self.env = env
        self.make_env = make_env or (lambda n: make_vec_env(cfg, purpose="eval", num_envs=n))

    @property
    def metrics(self) -> tuple[Metric, ...] | None:
        """The evaluation envs' declared episode metrics; None before the first evaluation built them."""
        return None if self.env is None else self.env.metrics

    @torch.no_grad()
    def play(self, make_actor: Callable[[int, torch.device], Actor] | None, episodes: int, iteration: int = 0,
             uniform_random: bool = False, progress: bool = False) -> tuple[dict[str, Any], list[dict]]:
        """Play ``episodes`` episodes with ``make_actor(Ne, device)``'s actions; no state of the caller changes.

        ``make_actor``: a trainer's ``actor`` (``Trainer.actor(num_envs, device)``), called once per
        evaluation, after the eval envs' reset. Episode j is env (j mod Ne)'s (j div Ne)-th episode
        since the counters were reset. ``uniform_random``: act uniformly at random instead (the
        random-policy baseline; ``make_actor`` may then be None).
        Returns (eval/episodes, eval/return, eval/episode_len and ``eval/<name>`` for each of the
        env's ``metrics`` (``eval/success_once``, ...; None when the env never reported it), as
        host floats, averaged over the episodes; the room-coverage episode records in episode order).
        """
        self.ensure_env(episodes)
        with isolated_rngs():
            return self._play(make_actor, episodes, iteration, uniform_random, progress)

    def ensure_env(self, episodes: int) -> VecEnv:
        """The evaluation envs, built for ``episodes`` episodes (min(cfg.num_envs, episodes) envs) unless built."""
        if self.env is None:
            with isolated_rngs():
                self.env = self.make_env(max(1, min(self.cfg.num_envs, episodes)))
        return self.env

    def env_spec(self, episodes: int) -> EnvSpec:
        """The evaluation envs' EnvSpec (observation and action shapes), from one reset if they never had one
        (every evaluation resets them first, so this changes no evaluated episode)."""
        env = self.ensure_env(episodes)
        if env.spec is None:
            with isolated_rngs():
                env.reset_episode_counters()
                env.reset()
        return env.spec

    def _play(self, make_actor, episodes, iteration, uniform_random, progress):
        env, dev = self.env, self.env.device
        ne = env.num_envs
        gen = torch.Generator(device=dev)
        gen.manual_seed(derive_seed(self.cfg.seed, 2, iteration))
        env.reset_episode_counters()
        obs = env.reset()
        act = None if uniform_random else make_actor(ne, dev)
        episode_done = getattr(act, "episode_done", None)  # an actor with per-env state (types.Actor)
        ar = torch.arange(ne, device=dev)
        quota = ((episodes - ar + ne - 1) // ne).clamp(min=0)  # episodes env i plays
        rounds = int(quota.max())
        stats = EpisodeStats(env.metrics, ne, dev)
        # per (round, env) the finished episode's value of every column (return, episode_len, metrics)
        results = {k: torch.zeros((rounds, ne), device=dev) for k in stats.names}
        finished = torch.zeros(ne, dtype=torch.long, device=dev)
        records: dict[tuple[int, int], dict] = {}
        horizon = env.max_episode_steps or DEFAULT_HORIZON
        check_every = max(1, min(horizon, 64))  # one host sync per chunk of steps, not per step
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=episodes, unit="ep", desc=f"eval @ it {iteration}", file=sys.stderr,
                       dynamic_ncols=True, leave=False)
        try:
            for step in range(rounds * horizon + 1):
                if step % check_every == 0:
                    done_total = int(finished.clamp(max=quota).sum())
                    if bar is not None:
                        bar.update(done_total - bar.n)
                    if done_total >= episodes:
                        break
                action = self._uniform_action(gen) if uniform_random else act(obs, gen)
                res = env.step(action)
                done = res.terminated | res.truncated
                if episode_done is not None:
                    episode_done(done)
                newly = done & (finished < quota)
                slot = finished.clamp(max=rounds - 1)
                for k, v in stats.step(res.reward, res.info, done).items():
                    _put(results[k], slot, ar, newly, v)
                if env.has_episode_records and bool(newly.any()):  # room coverage: when episodes end
                    ids = torch.nonzero(newly).flatten().tolist()
                    recs = env.episode_records(ids)  # the finishing envs' records alone
                    for i in ids:
                        records[(int(finished[i]), i)] = recs[i]
                finished += newly.long()
                obs = res.obs
        finally:
            if bar is not None:
                bar.close()
        take = (torch.arange(rounds, device=dev).unsqueeze(1) * ne + ar).flatten() < episodes  # episode order
        host = {k: float(v.flatten()[take].mean()) for k, v in results.items()}
        out: dict[str, Any] = {"eval/episodes": episodes}
        for k in stats.names:  # a metric the env never reported has no value
            out[f"eval/{k}"] = host[k] if k in ("return", "episode_len") or k in stats.reported else None
        return out, [records[k] for k in sorted(records)]

    def _uniform_action(self, gen: torch.Generator) -> torch.Tensor:
        """(Ne,) int64 uniform over the discrete actions, or (Ne, A) uniform in the Box bounds."""
        env = self.env
        if env.spec.num_actions is not None:
            return torch.randint(0, env.spec.num_actions, (env.num_envs,), device=env.device, generator=gen)
        u = torch.rand((env.num_envs, env.spec.action_dim), device=env.device, generator=gen)
        low, high = env.action_low.reshape(-1), env.action_high.reshape(-1)
        return low + u * (high - low)

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def _put(table: torch.Tensor, row: torch.Tensor, col: torch.Tensor, mask: torch.Tensor, value: torch.Tensor) -> None:
    """``table[row[i], col[i]] = value[i]`` where ``mask[i]`` (batched, no host sync)."""
    table[row, col] = torch.where(mask, value, table[row, col])
