"""The intrinsic-reward interface every exploration method implements.

Life of a module inside one PPO iteration (see ``shared/DESIGN.md``, data flow)::

    for t in range(T):                          # rollout, encoder frozen
        z = intrinsic.latent()                  # (N, latent_dim) or None -> policy input
        ... env.step ...
        intrinsic.observe_step(dones)           # advance per-env schedules (z resampling)
    b = intrinsic.compute(batch)                # (T, N) raw bonus, no grad
    ... normalise b, GAE, PPO update ...
    stats = intrinsic.update(batch)             # train encoders / predictors

All tensors stay on the batch device; ``compute``, ``update``, ``latent`` and
``observe_step`` contain no Python loop over envs and no host sync (``.item()``,
``.cpu()``), except that ``update`` may return Python floats for logging once per
iteration.

State: everything that decides future bonuses must be restorable by
``state_dict()`` / ``load_state_dict()``. Parameters and buffers are covered by
``torch.nn.Module``; optimisers, RNG generators and Python counters go through
``get_extra_state`` / ``set_extra_state`` (torch calls them from
``state_dict``/``load_state_dict``).
"""

from __future__ import annotations

import torch
from torch import nn

from cvm_bench.agents.types import EnvSpec, RolloutBatch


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

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """Train the module's networks on the batch (after the PPO update). Returns log scalars."""
        return {}

    def latent(self) -> torch.Tensor | None:
        """Current latent z, (N, latent_dim) on batch device, or None when latent_dim is None."""
        return None

    def observe_step(self, dones: torch.Tensor) -> None:
        """Called once per env step during the rollout. dones: (N,) bool on batch device."""
        return None

    def metrics(self) -> dict[str, torch.Tensor]:
        """Optional per-iteration diagnostics as 0-d tensors (e.g. ``logdet``, ``drift``)."""
        return {}
