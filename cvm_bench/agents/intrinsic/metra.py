"""``metra``: Metric-Aware Abstraction (Park, Rybkin & Levine, ICLR 2024, "METRA").

A representation phi: S -> R^d is trained to maximise progress along a skill z subject to a temporal
distance constraint (paper eq. 9 and its dual form, eq. 10-11):

    max_phi  E[ (phi(s') - phi(s))^T z ]   s.t.  ||phi(s) - phi(s')||_2 <= 1  for adjacent (s, s')

    L_phi    = -E[ (phi(s') - phi(s))^T z + lambda * min(eps, 1 - ||phi(s) - phi(s')||^2) ]
    L_lambda =  log(lambda) * E[ min(eps, 1 - ||phi(s) - phi(s')||^2) ]  (official; lambda = exp(.) >= 0)

so lambda grows while the constraint is violated. The intrinsic reward is (paper eq. 12)

    b_t = (phi(s_{t+1}) - phi(s_t))^T z_t.

Defaults follow the official code: dual_lam init 30, eps (``dual_slack``) 1e-3, lr 1e-4 for phi and
lambda, continuous skills z ~ N(0, I) normalised to unit length (``--unit_length 1``), one skill per
episode (resampled at episode end; ``switch_steps`` adds a fixed period). METRA optimises the
policy with SAC and trains phi on its replay buffer; here PPO uses the same reward and phi trains on
minibatches of each rollout (with the z the policy acted on). Skill width ``latent_dim`` = 16.
Transitions that end an episode (batch.dones) are still real transitions (next_obs holds the final
observation), so they enter both the reward and the constraint.

Shapes: ``latent()`` -> (N, d); ``compute(batch)`` -> (T, N) float32, on the batch device.
"""

from __future__ import annotations

import torch
from torch import nn

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.base import (
    LatentSchedule,
    TrainedReward,
    check_positive,
    mask_after_end,
    require_latents,
)
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


@register("metra", description="METRA: temporal-distance-constrained skills (Park et al., 2024)")
class METRA(TrainedReward):
    """Directional reward (phi(s') - phi(s))^T z with ||phi(s') - phi(s)|| <= 1 enforced by a dual variable."""

    episodic = True  # the skill z is drawn per episode

    def __init__(self, spec: EnvSpec, latent_dim: int = 16, hidden: int = 256, lr: float = 1e-4,
                 dual_lam: float = 30.0, dual_slack: float = 1e-3, dual_lr: float | None = None,
                 switch_steps: int | None = None, num_updates: int = 16, batch_size: int = 256,
                 seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(latent_dim=latent_dim, hidden=hidden, lr=lr, dual_lam=dual_lam, dual_slack=dual_slack,
                       num_updates=num_updates, batch_size=batch_size)
        self.latent_dim = int(latent_dim)
        self.dual_slack, self.num_updates, self.batch_size = dual_slack, num_updates, batch_size
        with self.init_rng():
            self.phi = make_phi(spec, latent_dim, hidden)
        # official code parametrises lambda = exp(log_lambda) so that it stays positive
        self.log_dual_lam = nn.Parameter(torch.tensor(float(dual_lam)).log())
        self.schedule = LatentSchedule(spec.num_envs, latent_dim, self.generator, self.device, dist="sphere",
                                       switch_steps=switch_steps)
        self.to(self.device)
        self.optimizer = torch.optim.Adam([
            {"params": list(self.phi.parameters()), "lr": lr},
            {"params": [self.log_dual_lam], "lr": lr if dual_lr is None else dual_lr},
        ])

    @property
    def dual_lam(self) -> torch.Tensor:
        return self.log_dual_lam.exp()

    def latent(self) -> torch.Tensor:
        return self.schedule.z.clone()

    def observe_step(self, dones: torch.Tensor) -> None:
        self.schedule.observe_step(dones)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        z = require_latents(batch, self.latent_dim, "metra")
        T, N = batch.rewards.shape
        delta = encode_chunked(self.phi, batch.next_obs) - encode_chunked(self.phi, flatten_time(batch.obs))
        return (delta.reshape(T, N, -1) * z).sum(-1)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M); z from ``batch.latents``, else one fresh schedule per trajectory (seeded, see base)."""
        return mask_after_end(self.compute(self.schedule.with_latents(batch, self.seed)), batch.dones)

    def losses(self, obs, next_obs, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """METRA's phi and dual losses on transitions (obs, next_obs) with skills z (B, d)."""
        delta = self.phi(next_obs) - self.phi(obs)
        progress = (delta * z).sum(-1)
        cst = torch.clamp(1.0 - delta.square().sum(-1), max=self.dual_slack)  # min(eps, 1 - ||delta||^2)
        phi_loss = -(progress + self.dual_lam.detach() * cst).mean()
        dual_loss = self.log_dual_lam * cst.detach().mean()  # official: log_lambda * penalty
        return {"phi": phi_loss, "dual": dual_loss, "progress": progress.mean().detach(),
                "violation": (-cst).clamp_min(0).mean().detach()}

    def update(self, batch: RolloutBatch) -> None:
        z_all = require_latents(batch, self.latent_dim, "metra").reshape(-1, self.latent_dim)
        obs, nxt = flatten_time(batch.obs), batch.next_obs
        m = z_all.shape[0]
        sums = {"phi": 0.0, "dual": 0.0, "progress": 0.0, "violation": 0.0}
        for _ in range(self.num_updates):
            idx = torch.randint(0, m, (self.batch_size,), generator=self.generator, device=self.device)
            out = self.losses({k: v[idx] for k, v in obs.items()}, nxt.rows(idx), z_all[idx])
            self.step(out["phi"] + out["dual"])
            sums = {k: sums[k] + out[k].detach() for k in sums}
        stats = {f"metra_{k}": v / self.num_updates for k, v in sums.items()}
        stats["metra_dual_lam"] = self.dual_lam.detach()
        self.record(**stats)
