"""Shared machinery of the baseline intrinsic rewards (rnd, rle, ride, eme, e3b, metra, hilp, apt).

Nothing here is registered; each method lives in its own module. Conventions:

* A rollout batch is time-major ``(T, N, ...)`` on one device; ``flat_obs`` turns an observation
  dict into ``(T*N, ...)`` rows for the encoders (built by ``encoders.make_phi``).
* Training data for ``update`` is a *transition table*: a dict with ``obs``/``next_obs`` (dicts of
  ``(M, *shape)``), ``actions`` ``(M, *action_shape)``, ``rewards``/``dones`` ``(M,)``. It comes
  either from the current rollout (``transitions``) or from ``encoders.PolicyMixtureBuffer.sample``,
  which returns the same keys, so a method trains on either without knowing which.
* ``TrainedReward`` keeps the optimiser and RNG in ``state_dict`` (``get_extra_state``), so a resumed
  run draws the same minibatches and takes the same Adam steps.
* ``LatentSchedule`` is the per-env latent z of RLE/METRA/HILP: resampled where an episode ended and,
  optionally, every ``switch_steps`` steps; no Python loop over envs and no host sync.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cvm_bench.agents.types import EnvSpec
from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.intrinsic.encoders import PolicyMixtureBuffer, action_input, encode_chunked, make_phi
from cvm_bench.agents.types import RolloutBatch
from cvm_bench.agents.storage import flatten_time as flat_obs  # (T, N, ...) -> (T*N, ...) per key

Obs = dict[str, torch.Tensor]


# ----------------------------------------------------------------------------- batch helpers
def take_rows(obs: Obs, idx: torch.Tensor) -> Obs:
    """Rows ``idx`` (M,) int64 of every key of a flat observation dict."""
    return {k: v[idx] for k, v in obs.items()}


def transitions(batch: RolloutBatch) -> dict[str, Any]:
    """The rollout as a flat transition table (T*N rows), the same keys as PolicyMixtureBuffer.sample."""
    return {
        "obs": flat_obs(batch.obs),
        "next_obs": flat_obs(batch.next_obs),
        "actions": batch.actions.reshape(-1, *batch.actions.shape[2:]),
        "rewards": batch.rewards.reshape(-1).float(),
        "dones": batch.dones.reshape(-1),
    }


def num_rows(table: dict[str, Any]) -> int:
    return table["rewards"].shape[0]


def sample_table(table: dict[str, Any], n: int, generator: torch.Generator) -> dict[str, Any]:
    """n rows drawn uniformly with replacement (device-side indices, no host sync)."""
    m = num_rows(table)
    idx = torch.randint(0, m, (n,), generator=generator, device=table["rewards"].device)
    out: dict[str, Any] = {}
    for k, v in table.items():
        out[k] = take_rows(v, idx) if isinstance(v, dict) else v[idx]
    return out


def encode(net: nn.Module, obs: Obs, chunk: int = 4096) -> torch.Tensor:
    """``net(obs)`` for flat obs (M, *shape) in chunks of rows -> (M, out) (bounds image activations)."""
    return encode_chunked(net, obs, chunk=chunk)


def make_encoder(spec: EnvSpec, latent_dim: int, hidden: int) -> nn.Module:
    """The project's observation encoder ``encoders.make_phi``: obs dict (B, ...) -> (B, latent_dim)."""
    return make_phi(spec, latent_dim=latent_dim, hidden=hidden)


def mlp(inp: int, hidden: int, out: int, layers: int = 2) -> nn.Sequential:
    """ReLU MLP with ``layers`` hidden layers."""
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


@contextlib.contextmanager
def seeded(seed: int):
    """Draw network initialisations from ``seed`` without touching the global torch RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def to_floats(stats: dict[str, torch.Tensor], divide_by: int = 1) -> dict[str, float]:
    """0-d tensors -> Python floats (divided by ``divide_by``) in ONE device->host copy, for logging."""
    if not stats:
        return {}
    keys = list(stats)
    values = (torch.stack([stats[k].detach().float().reshape(()) for k in keys]) / divide_by).tolist()
    return dict(zip(keys, values))


def check_positive(**values: float) -> None:
    for name, v in values.items():
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")


# ----------------------------------------------------------------------------- dynamics heads
class InverseDynamics(nn.Module):
    """g(phi(s), phi(s')) -> a. Loss: cross-entropy (discrete) or mean squared error (continuous)."""

    def __init__(self, latent_dim: int, spec: EnvSpec, hidden: int):
        super().__init__()
        self.spec = spec
        self.net = mlp(2 * latent_dim, hidden, spec.action_dim)

    def loss(self, z: torch.Tensor, z_next: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        pred = self.net(torch.cat([z, z_next], dim=-1))
        if self.spec.num_actions is not None:
            return F.cross_entropy(pred, actions.long().reshape(-1))
        return F.mse_loss(pred, actions.reshape(actions.shape[0], -1).float())


class ForwardDynamics(nn.Module):
    """f(phi(s), a) -> phi(s'); loss: L2 error per row (squared when ``squared``), averaged."""

    def __init__(self, latent_dim: int, spec: EnvSpec, hidden: int, squared: bool = True):
        super().__init__()
        self.spec, self.squared = spec, squared
        self.net = mlp(latent_dim + spec.action_dim, hidden, latent_dim)

    def forward(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, action_input(actions, self.spec)], dim=-1))

    def loss(self, z: torch.Tensor, z_next: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        sq = (self(z, actions) - z_next).square().sum(-1)
        return sq.mean() if self.squared else (sq + 1e-12).sqrt().mean()


# ----------------------------------------------------------------------------- base class
class TrainedReward(IntrinsicReward):
    """An intrinsic reward with trained networks, an optimiser and an RNG, all in ``state_dict``.

    Subclasses build their networks inside ``with seeded(self.seed):``, move them with
    ``self.to(self.device)``, then create ``self.optimizer`` (or leave it None); they draw all
    randomness from ``self.generator`` (a ``torch.Generator`` on the batch device) and may add
    Python-side state to ``_extra()`` / ``_load_extra()``.
    """

    def __init__(self, spec: EnvSpec, seed: int | None = None, policy_mixture: bool = False,
                 buffer_capacity: int | None = None, mixture_k: int = 4, mixture_weights: str = "uniform"):
        super().__init__(spec)
        self.device = torch.device(spec.device)
        # seed None: draw one from the global torch RNG, so a globally seeded run is reproducible
        self.seed = int(torch.randint(0, 2**31 - 1, (1,)).item()) if seed is None else int(seed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed)
        self.optimizer: torch.optim.Optimizer | None = None
        self.policy_mixture = bool(policy_mixture)
        self.buffer = None
        if self.policy_mixture:
            self.buffer = PolicyMixtureBuffer(buffer_capacity, spec, K=mixture_k, weights=mixture_weights)

    # training data: the rollout itself, or the policy-mixture buffer (Table 3 "with PM" rows)
    def training_table(self, batch: RolloutBatch) -> dict[str, Any] | None:
        """Add the rollout to the PM buffer (if any); return the rollout's table, or None with a buffer."""
        if self.buffer is not None:
            self.buffer.add(batch)
            return None
        return transitions(batch)

    def minibatch(self, table: dict[str, Any] | None, n: int) -> dict[str, Any]:
        if table is None:
            return self.buffer.sample(n, generator=self.generator)
        return sample_table(table, n, self.generator)

    def step(self, loss: torch.Tensor, max_grad_norm: float | None = None) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if max_grad_norm is not None:
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            nn.utils.clip_grad_norm_(params, max_grad_norm)
        self.optimizer.step()

    # state_dict support for what nn.Module does not cover
    def _extra(self) -> dict[str, Any]:
        return {}

    def _load_extra(self, state: dict[str, Any]) -> None:
        return None

    def get_extra_state(self) -> dict[str, Any]:
        state = {"generator": self.generator.get_state(), "extra": self._extra()}
        if self.optimizer is not None:
            state["optimizer"] = self.optimizer.state_dict()
        if self.buffer is not None and not isinstance(self.buffer, nn.Module):
            state["buffer"] = self.buffer.state_dict()
        return state

    def set_extra_state(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)  # never share optimiser tensors with the source module
        self.generator.set_state(state["generator"].cpu())
        if self.optimizer is not None and "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])
        self._load_extra(state["extra"])


# ----------------------------------------------------------------------------- latent schedule
class LatentSchedule(nn.Module):
    """Per-env latent z (N, dim), resampled where an episode ended and every ``switch_steps`` steps.

    dist: "gaussian" (z ~ N(0, I)) or "sphere" (z uniform on the unit sphere).
    switch_steps: None -> only at episode ends. Buffers ``z`` (N, dim) and ``steps_left`` (N,) int64.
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
        if self.dist == "sphere":
            z = F.normalize(z, dim=-1)
        return z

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


def require_latents(batch: RolloutBatch, dim: int, name: str) -> torch.Tensor:
    """batch.latents (T, N, dim) float, or a ValueError saying the policy must be conditioned on z."""
    z = batch.latents
    if z is None or z.shape[:2] != batch.rewards.shape or z.shape[-1] != dim:
        got = None if z is None else tuple(z.shape)
        raise ValueError(f"{name} needs batch.latents of shape (T, N, {dim}) (the z returned by latent() "
                         f"at each step), got {got}")
    return z.float()
