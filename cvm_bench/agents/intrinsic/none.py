"""``ppo`` (alias ``sac+bc``): the zero bonus, i.e. the plain learner: PPO online (the PPO row of the
paper's tables), SAC+BC offline (the offline tables' SAC+BC row)."""

from __future__ import annotations

import torch

from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.types import RolloutBatch


@register("ppo", description="no intrinsic bonus (plain PPO; offline: plain SAC+BC)", aliases=("sac+bc",))
class NoBonus(IntrinsicReward):
    """Zero bonus: ``compute`` returns zeros (T, N) float32 on the batch device; nothing to train."""

    episodic = False
    latent_dim = None

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        return torch.zeros_like(batch.rewards, dtype=torch.float32)
