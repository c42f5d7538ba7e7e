"""``e3b`` / ``e3b-pm``: Exploration via Elliptical Episodic Bonuses (Henaff et al., NeurIPS 2022).

An embedding phi is trained by inverse dynamics only (paper Sec. 3.2: g(phi(s_t), phi(s_{t+1})) ~ a_t).
Each env keeps the inverse of its episodic covariance C_t = lambda I + sum_{i<=t} u_i u_i^T,
u = phi(s_{t+1}); the bonus of a new state is its elliptical norm before the update (paper eq. 4;
official code: ``b = h^T C^-1 h`` then a rank-one Sherman-Morrison update of C^-1):

    b_t = u_t^T C_{t-1}^{-1} u_t
    C_t^{-1} = C_{t-1}^{-1} - (C_{t-1}^{-1} u_t)(C_{t-1}^{-1} u_t)^T / (1 + b_t)

and C^{-1} restarts at I / lambda where an episode ended (after that step's bonus). Defaults: ridge
lambda = 0.1 (official ``--ridge 0.1``), embedding width 32 (the paper's encoder width n = 32 of
the CVM paper, so all latent methods compare at one width), Adam lr 3e-4.

``e3b-pm`` ("E3B with PM", CVM paper Table 3) is the same bonus with phi trained on minibatches of
the policy-mixture buffer (``mixture.PolicyMixtureBuffer``: the rollouts of the last K = 4 policy
snapshots) instead of the current rollout alone.

Shapes: inverse covariances (N, d, d) float32; ``compute(batch)`` -> (T, N) float32, batch device.
"""

from __future__ import annotations

import torch

from cvm_bench.agents.intrinsic.base import TrainedReward, check_positive, mask_after_end
from cvm_bench.agents.intrinsic.encoders import InverseDynamics
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


@register("e3b-pm", description="E3B with its embedding trained on the policy-mixture buffer (CVM Table 3)",
          policy_mixture=True)
@register("e3b", description="Elliptical episodic bonus, E3B (Henaff et al., 2022)")
class E3B(TrainedReward):
    """Episodic elliptical bonus u^T C^{-1} u over an inverse-dynamics embedding, one C per env."""

    episodic = True
    latent_dim = None

    def __init__(self, spec: EnvSpec, embed_dim: int = 32, hidden: int = 256, ridge: float = 0.1,
                 lr: float = 3e-4, num_updates: int = 16, batch_size: int = 256, policy_mixture: bool = False,
                 buffer_capacity: int | None = None, mixture_k: int = 4, seed: int | None = None):
        super().__init__(spec, seed=seed, policy_mixture=policy_mixture, buffer_capacity=buffer_capacity,
                         mixture_k=mixture_k)
        check_positive(embed_dim=embed_dim, hidden=hidden, ridge=ridge, lr=lr, num_updates=num_updates,
                       batch_size=batch_size)
        self.ridge, self.num_updates, self.batch_size = float(ridge), num_updates, batch_size
        with self.init_rng():
            self.phi = make_phi(spec, embed_dim, hidden)
            self.inverse_model = InverseDynamics(embed_dim, spec, hidden)
        eye = torch.eye(embed_dim) / self.ridge
        self.register_buffer("cov_inverse", eye.expand(spec.num_envs, embed_dim, embed_dim).clone())
        self.to(self.device)
        self.optimizer = torch.optim.Adam([*self.phi.parameters(), *self.inverse_model.parameters()], lr=lr)

    def _scan(self, batch: RolloutBatch, cinv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bonuses (T, N) and the final C^-1 (N, d, d), starting from C^-1 = ``cinv`` (N, d, d)."""
        T, N = batch.rewards.shape
        u = encode_chunked(self.phi, batch.next_obs).reshape(T, N, -1)
        reset = torch.eye(u.shape[-1], device=self.device) / self.ridge
        bonus = torch.empty(T, N, device=self.device)
        for t in range(T):  # time loop, batched over envs
            v = torch.bmm(cinv, u[t].unsqueeze(-1)).squeeze(-1)  # C^-1 u, (N, d)
            b = (u[t] * v).sum(-1)
            bonus[t] = b
            cinv = cinv - v.unsqueeze(-1) * v.unsqueeze(-2) / (1.0 + b)[:, None, None]
            cinv = torch.where(batch.dones[t][:, None, None], reset, cinv)
        return bonus, cinv

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        bonus, cinv = self._scan(batch, self.cov_inverse)
        self.cov_inverse.copy_(cinv)
        return bonus

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M): each trajectory from its own C^-1 = I / lambda; the rollout's C^-1 is untouched."""
        m, d = batch.rewards.shape[1], self.cov_inverse.shape[-1]
        start = (torch.eye(d, device=self.device) / self.ridge).expand(m, d, d)
        return mask_after_end(self._scan(batch, start)[0], batch.dones)

    def update(self, batch: RolloutBatch) -> None:
        data = self.training_data(batch)
        total = torch.zeros((), device=self.device)
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)
            loss = self.inverse_model.loss(self.phi(mb["obs"]), self.phi(mb["next_obs"]), mb["actions"])
            self.step(loss)
            total = total + loss.detach()
        self.record(e3b_inverse_loss=total / self.num_updates)
