"""The intrinsic-reward interface, and the one base class for trained intrinsic rewards.

A plug-in is one file: a subclass of :class:`IntrinsicReward` (nothing to train) or of
:class:`TrainedReward` (networks, an optimiser, an RNG), decorated with ``@register``.

Life of a module inside one PPO iteration (see ``docs/architecture.md``)::

    for t in range(T):                          # rollout, encoder frozen
        z = intrinsic.latent()                  # (N, latent_dim) or None -> policy input
        ... env.step ...
        intrinsic.observe_step(dones)           # advance per-env schedules (z resampling)
    b = intrinsic.compute(batch)                # (T, N) raw bonus, no grad
    ... normalise b, GAE, PPO update ...
    intrinsic.update(batch)                     # train encoders / predictors; returns None
    intrinsic.metrics()                         # {name: 0-d tensor}, the only diagnostics

Offline (a fixed dataset of trajectories): ``update`` on dataset batches trains the
networks, and ``score_trajectories(batch)`` scores independent, complete trajectories
(T, M, ...) from a fresh per-trajectory state, leaving the rollout state untouched.

All tensors stay on the batch device; ``compute``, ``update``, ``latent``, ``observe_step``
and ``metrics`` have no Python loop over envs and no host sync (``.item()``, ``.cpu()``,
``float(tensor)``): the trainer copies ``metrics()`` to the host once per iteration.

State: everything that decides future bonuses must be restorable by ``state_dict()`` /
``load_state_dict()``. Parameters and buffers are covered by ``torch.nn.Module``;
optimisers, RNG generators and Python values go through ``get_extra_state`` /
``set_extra_state`` (``TrainedReward`` does it for its own, and calls ``extra_state`` /
``load_extra_state`` for a subclass's Python values).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.mixture import PolicyMixtureBuffer
from cvm_bench.agents.types import EnvSpec, NextObs, RolloutBatch
from cvm_bench.seeding import seeded


class IntrinsicReward(nn.Module):
    """Base class: a raw exploration bonus computed from a rollout batch.

    Subclasses set the class attributes honestly:
      episodic: True when per-env state resets where an episode ended.
      latent_dim: width of z when the policy must be conditioned on a latent, else None.
    """

    name: str = ""
    episodic: bool = False
    latent_dim: int | None = None

    def __init__(self, spec: EnvSpec):
        super().__init__()
        self.spec = spec

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        """Raw bonus for every transition of the batch: (T, N) float32 on batch device, no grad."""
        raise NotImplementedError

    def update(self, batch: RolloutBatch) -> None:
        """Train the module's networks on the batch (after the PPO update). Diagnostics go to ``metrics``."""
        return None

    def latent(self) -> torch.Tensor | None:
        """Current latent z, (N, latent_dim) on batch device, or None when latent_dim is None."""
        return None

    def observe_step(self, dones: torch.Tensor) -> None:
        """Called once per env step during the rollout. dones: (N,) bool on batch device."""
        return None

    def metrics(self) -> dict[str, torch.Tensor]:
        """Diagnostics of the last update (losses, ``logdet``, ``drift``, ...) as 0-d tensors, no sync."""
        return {}

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """Bonus of M independent, complete trajectories: batch (T, M, ...) -> (T, M) float32.

        Column m is one trajectory from its first step; it ends at its first ``dones``
        (later rows are padding and score 0). Every per-trajectory state (a covariance, a
        visit count, a latent) starts fresh for each column, and the module's rollout state
        is left untouched, so M need not equal ``spec.num_envs``. Default: ``compute``, valid
        for modules whose bonus carries no per-env state; episodic modules override it.
        """
        if self.episodic:
            raise NotImplementedError(f"{type(self).__name__} is episodic and must override score_trajectories")
        return mask_after_end(self.compute(batch).float(), batch.dones)


def mask_after_end(bonus: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """Zero the rows of each column after its first done: (T, M) -> (T, M)."""
    ended_before = (dones.long().cumsum(0) - dones.long()) > 0
    return torch.where(ended_before, torch.zeros_like(bonus), bonus)


# ----------------------------------------------------------------------------- helpers
def check_positive(**values: float) -> None:
    """ValueError naming the first value that is not > 0."""
    for name, v in values.items():
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")


def require_latents(batch: RolloutBatch, dim: int, name: str) -> torch.Tensor:
    """batch.latents (T, N, dim) float, or a ValueError saying the policy must be conditioned on z."""
    z = batch.latents
    if z is None or z.shape[:2] != batch.rewards.shape or z.shape[-1] != dim:
        got = None if z is None else tuple(z.shape)
        raise ValueError(f"{name} needs batch.latents of shape (T, N, {dim}) (the z returned by latent() "
                         f"at each step), got {got}")
    return z.float()


class RolloutTable:
    """The rollout as a flat transition table; ``sample`` has the signature of ``PolicyMixtureBuffer.sample``."""

    def __init__(self, batch: RolloutBatch):
        self.rows = {
            "obs": flatten_time(batch.obs), "next_obs": batch.next_obs,
            "actions": flatten_time(batch.actions), "rewards": batch.rewards.reshape(-1).float(),
            "dones": batch.dones.reshape(-1),
        }

    def sample(self, n: int, generator: torch.Generator) -> dict[str, Any]:
        """n rows drawn uniformly with replacement (device-side indices, no host sync)."""
        rewards = self.rows["rewards"]
        idx = torch.randint(0, rewards.shape[0], (n,), generator=generator, device=rewards.device)
        return {k: (v.rows(idx) if isinstance(v, NextObs) else {kk: vv[idx] for kk, vv in v.items()}
                    if isinstance(v, dict) else v[idx]) for k, v in self.rows.items()}


class LatentSchedule(nn.Module):
    """Per-env latent z (N, dim), resampled where an episode ended and every ``switch_steps`` steps.

    dist: "gaussian" (z ~ N(0, I)) or "sphere" (z uniform on the unit sphere).
    switch_steps: None -> only at episode ends. Buffers ``z`` (N, dim) and ``steps_left`` (N,) int64.
    All draws come from ``generator`` (the owner's, so they resume with it).
    """

    DISTS = ("gaussian", "sphere")

    def __init__(self, num_envs: int, dim: int, generator: torch.Generator, device: torch.device,
                 dist: str = "gaussian", switch_steps: int | None = None):
        super().__init__()
        if dist not in self.DISTS:
            raise ValueError(f"latent distribution {dist!r} is not one of {self.DISTS}")
        if switch_steps is not None and switch_steps < 1:
            raise ValueError(f"switch_steps must be >= 1 or None, got {switch_steps!r}")
        self.dim, self.dist, self.switch_steps, self.generator = int(dim), dist, switch_steps, generator
        self.register_buffer("z", self.sample(num_envs, device))
        self.register_buffer("steps_left", torch.full((num_envs,), switch_steps or 0, dtype=torch.int64,
                                                      device=device))

    def sample(self, n: int, device: torch.device) -> torch.Tensor:
        z = torch.randn(n, self.dim, generator=self.generator, device=device)
        return F.normalize(z, dim=-1) if self.dist == "sphere" else z

    def observe_step(self, dones: torch.Tensor) -> torch.Tensor:
        """Advance one env step. dones: (N,) bool. Returns the (N,) bool mask of envs whose z changed."""
        switch = dones.to(torch.bool).reshape(-1)
        if self.switch_steps is not None:
            self.steps_left.sub_(1)
            switch = switch | (self.steps_left <= 0)
            self.steps_left.copy_(torch.where(switch, torch.full_like(self.steps_left, self.switch_steps),
                                              self.steps_left))
        fresh = self.sample(self.z.shape[0], self.z.device)
        self.z.copy_(torch.where(switch[:, None], fresh, self.z))
        return switch

    def for_trajectories(self, dones: torch.Tensor, seed: int) -> torch.Tensor:
        """The z a fresh schedule (own generator from ``seed``) gives M trajectories: (T, M) -> (T, M, dim).

        Leaves this schedule and its generator untouched (for ``score_trajectories``).
        """
        g = torch.Generator(device=dones.device)
        g.manual_seed(int(seed))
        fresh = LatentSchedule(dones.shape[1], self.dim, g, dones.device, self.dist, self.switch_steps)
        zs = []
        for t in range(dones.shape[0]):  # time loop, batched over trajectories
            zs.append(fresh.z.clone())
            fresh.observe_step(dones[t])
        return torch.stack(zs)

    def with_latents(self, batch: RolloutBatch, seed: int) -> RolloutBatch:
        """``batch`` itself when it carries latents, else a copy with ``for_trajectories(batch.dones, seed)``."""
        if batch.latents is not None:
            return batch
        return dataclasses.replace(batch, latents=self.for_trajectories(batch.dones, seed))


# ----------------------------------------------------------------------------- base class
class TrainedReward(IntrinsicReward):
    """An intrinsic reward with trained networks, an optimiser and an RNG, all in ``state_dict``.

    A subclass's constructor, in this order:

    1. ``super().__init__(spec, seed=..., policy_mixture=..., ...)``;
    2. builds its networks inside ``with self.init_rng():`` (initialisation from ``self.seed``;
       the global torch RNG is not advanced, so the constructor has no side effects and
       the policy's initialisation does not depend on the method);
    3. ``self.to(self.device)``, then ``self.optimizer = torch.optim.Adam(...)`` (or None).

    Its ``update(batch)``::

        data = self.training_data(batch)             # the rollout, or the PM buffer after adding it
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)   # obs, next_obs, actions, rewards, dones
            loss = ...
            self.step(loss)
        self.record(my_loss=loss.detach())           # 0-d tensors -> metrics()

    Every random draw comes from ``self.generator`` (a ``torch.Generator`` on the batch
    device, seeded with ``seed``). ``seed=None`` takes ``torch.initial_seed()``: the seed the
    run gave ``torch.manual_seed`` (read, not drawn). Python values a subclass keeps go
    through ``extra_state()`` / ``load_extra_state()``.

    Policy mixture (``policy_mixture=True``): ``training_data`` adds each rollout to a
    :class:`~cvm_bench.agents.intrinsic.mixture.PolicyMixtureBuffer` of the last
    ``mixture_k`` snapshots and samples from it (``buffer_capacity`` None: Table 8's
    default for ``spec.domain``).
    """

    def __init__(self, spec: EnvSpec, seed: int | None = None, policy_mixture: bool = False,
                 buffer_capacity: int | None = None, mixture_k: int = 4, mixture_weights: str = "uniform",
                 mixture_rho: float = 0.5):
        super().__init__(spec)
        self.device = torch.device(spec.device)
        self.seed = int(torch.initial_seed() if seed is None else seed) % (2**63)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed)
        self.optimizer: torch.optim.Optimizer | None = None
        self.buffer: PolicyMixtureBuffer | None = None
        if policy_mixture:
            self.buffer = PolicyMixtureBuffer(buffer_capacity, spec, K=mixture_k, weights=mixture_weights,
                                              rho=mixture_rho, seed=(self.seed + 1) % 2**63)
        self._metrics: dict[str, torch.Tensor] = {}

    def init_rng(self):
        """Context manager: network initialisations drawn from ``self.seed``, global RNG untouched."""
        return seeded(self.seed)

    def training_data(self, batch: RolloutBatch) -> RolloutTable | PolicyMixtureBuffer:
        """What ``update`` samples minibatches from: the PM buffer (after adding ``batch``) or the rollout."""
        if self.buffer is not None:
            self.buffer.add(batch)
            return self.buffer
        return RolloutTable(batch)

    def step(self, loss: torch.Tensor, max_grad_norm: float | None = None) -> None:
        """One optimiser step on ``loss`` (zero_grad, backward, optional clipping, step)."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if max_grad_norm is not None:
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            nn.utils.clip_grad_norm_(params, max_grad_norm)
        self.optimizer.step()

    def record(self, **values: torch.Tensor) -> None:
        """Set diagnostics returned by ``metrics()`` (detached 0-d float32 tensors; no sync)."""
        for k, v in values.items():
            self._metrics[k] = torch.as_tensor(v, device=self.device).detach().float().reshape(())

    def metrics(self) -> dict[str, torch.Tensor]:
        return dict(self._metrics)

    # state_dict support for what nn.Module does not cover
    def extra_state(self) -> dict[str, Any]:
        """A subclass's Python-side state (saved in ``state_dict``)."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        return None

    def get_extra_state(self) -> dict[str, Any]:
        state = {"generator": self.generator.get_state(), "extra": self.extra_state(),
                 "metrics": dict(self._metrics)}
        if self.optimizer is not None:
            state["optimizer"] = self.optimizer.state_dict()
        return copy.deepcopy(state)  # never share optimiser tensors with a module loading them

    def set_extra_state(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        self.generator.set_state(state["generator"].cpu())
        if self.optimizer is not None and "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        self._metrics = {k: v.to(self.device) for k, v in state.get("metrics", {}).items()}
        self.load_extra_state(state["extra"])
