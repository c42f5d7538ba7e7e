"""The seam between the run loop and a learner: the ``Trainer`` protocol, and the one place that builds one.

Two trainers implement it, neither importing the other or this package's loop:

    regime   trainer                                   one iteration                step axis
    online   cvm_bench.agents.ppo.PPOTrainer           T env steps of N envs, PPO   env steps
    offline  cvm_bench.offline.train.OfflineTrainer    T SAC+BC gradient updates    gradient updates

The loop (``cvm_bench.training.rundir``) only ever talks to a ``Trainer``: it calls ``iterate``
until ``cfg.num_iterations``, evaluates the policy ``actor`` builds on its own envs, sets
``time_s``, and checkpoints ``state_dict``. Everything a run directory holds beyond the trainer's
state (config.json, the configuration check, metrics.jsonl, final.json) is the loop's, once for
both.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.intrinsic import registry
from cvm_bench.agents.types import Actor
from cvm_bench.metrics import Metric

if TYPE_CHECKING:  # the trainers are built lazily: an online run never imports the offline package
    from cvm_bench.agents.ppo import PPOTrainer
    from cvm_bench.offline.train import OfflineTrainer

REGIMES = ("online", "offline")
OFFLINE_ONLY = ("sac+bc",)  # method names that only mean something offline (the plain SAC+BC learner)


@runtime_checkable
class Trainer(Protocol):
    """What the run loop drives. Counters and timings are plain attributes the loop reads; the loop
    sets ``time_s`` (wall time over resumes) after every iteration."""

    cfg: TrainConfig
    iteration: int
    """Iterations completed (the loop runs ``iterate`` until ``cfg.num_iterations``)."""
    env_steps: int
    """The step axis of metrics, TensorBoard and the progress bar: env steps online, gradient updates offline."""
    time_s: float
    train_time_s: float
    """Seconds spent in ``iterate`` (the denominator of ``final.json``'s ``sps``)."""
    nonfinite: list[str]
    """What the last ``iterate`` found not finite (losses, parameters, advantages, bonus; ``cvm_bench.divergence``):
    the loop stops the run on any, with a ``DivergenceError``."""

    @property
    def max_episode_steps(self) -> int | None:
        """The task's episode time limit as the trainer knows it (the evaluation horizon by default)."""

    @property
    def episode_metrics(self) -> Sequence[Metric] | None:
        """The task's declared episode metrics; None when the trainer builds no env (the evaluation envs' count)."""

    def iterate(self) -> dict[str, Any]:
        """One iteration; returns its ``metrics.jsonl`` row (host numbers: ``iteration``, ``env_steps``, ...)."""

    def actor(self, num_envs: int, device: torch.device | str) -> Actor:
        """The policy as one evaluation plays it on ``num_envs`` envs of ``device`` (deterministic or not per
        ``cfg.eval_deterministic``); built once per evaluation, after the evaluation envs' reset."""

    def state_dict(self) -> dict[str, Any]:
        """Everything that decides the rest of the run, counters and RNG states included (for ``torch.save``)."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` of a trainer of the same configuration (the loop has checked it)."""

    def close(self) -> None:
        """Release envs and worker processes."""


def check_method(method: str, regime: str = "online") -> str:
    """``method`` when it is a registered method (or alias) that makes sense in ``regime``; ValueError
    naming the valid methods, or why not here, otherwise (``sac+bc`` is offline-only: online, plain
    PPO is ``ppo``)."""
    registry.check_name(method)
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; valid values: {', '.join(REGIMES)}")
    if regime == "online" and method in OFFLINE_ONLY:
        raise ValueError(f"method {method!r} is the offline regime's plain learner (SAC+BC, no bonus); "
                         f"online, plain PPO is 'ppo'")
    return method


def check_regime_inputs(cfg: TrainConfig) -> None:
    """``check_method``, and for the offline regime its ``offline_kwargs`` (names and types): ValueError naming
    the key before anything is built or collected (the run loop and a suite's validation both call it)."""
    check_method(cfg.method, cfg.regime)
    if cfg.regime == "offline":
        from cvm_bench.offline.train import check_offline_kwargs

        check_offline_kwargs(cfg.offline_kwargs)
        if cfg.dataset == "auto":  # what collect can record, before a suite collects anything
            from cvm_bench.offline.datasets import check_obs_mode

            check_obs_mode(cfg.obs_mode, "torch" if cfg.sim_backend == "torch" else "cpu")


def make_trainer(cfg: TrainConfig) -> PPOTrainer | OfflineTrainer:
    """The trainer of ``cfg.regime`` for ``cfg`` (``cfg.method`` checked first)."""
    check_method(cfg.method, cfg.regime)
    if cfg.regime == "offline":  # SAC+BC on a fixed dataset (cvm_bench.offline)
        from cvm_bench.offline.train import OfflineTrainer

        return OfflineTrainer(cfg)
    from cvm_bench.agents.ppo import PPOTrainer

    return PPOTrainer(cfg)
