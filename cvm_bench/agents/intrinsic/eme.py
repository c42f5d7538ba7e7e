"""``eme``: Effective Metric-based Exploration bonus (Wang, Zhao, Liu & U, NeurIPS 2024).

A metric encoder phi is trained so that latent distances match a behavioural (bisimulation-style)
metric with a policy-discrepancy term, by regression on random pairs (i, j) of transitions
(EME's metric, paper Sec. 4; official ``update_encoder``: squared error to
``r_dist + discount * transition_dist``; Habitat trainer: + ``kl_coef`` * policy divergence):

    d_target(i, j) = |r_i - r_j| + gamma * || phi_bar(s'_i) - phi_bar(s'_j) || + c_pi * D_pi(i, j)
    L_metric      = E[ ( ||phi(s_i) - phi(s_j)|| - d_target(i, j) )^2 ]

phi_bar is an EMA copy of phi (rate 0.005) so the bootstrap target moves slowly. The bonus is the
metric displacement scaled by EME's diversity-enhanced factor, the prediction variance of an
ensemble of K reward models r_k(phi(s), a) (paper Sec. 4.2; official ``EnsembleRewardModels``),
clipped to [1, M]:

    zeta_t = 1 + Var_k[ r_k(phi(s_t), a_t) ],     b_t = min(max(zeta_t, 1), M) * || phi(s_{t+1}) - phi(s_t) ||

Deviations, stated: the interface hands intrinsic modules the actions taken, not the policy's
distributions, so D_pi is the distance between the two actions taken (a one-sample estimate of
the transport distance between pi(.|s_i) and pi(.|s_j); 1[a_i != a_j] for discrete actions), weighted
c_pi = 0.01 (official ``kl_coef``). The reward models read phi(s) (detached) instead of the raw
state so that image observations work. Defaults: phi width 32, gamma 0.99, M = 10 (the paper's
default in its ablation over M), K = 6 reward models (the paper ablates 3, 6, 9, 12), Adam lr 3e-4
(encoder) and 1e-3 (ensemble, official).

Shapes: ``compute(batch)`` -> (T, N) float32 on the batch device.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.base import TrainedReward, check_positive
from cvm_bench.agents.intrinsic.encoders import action_input
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


class RewardEnsemble(nn.Module):
    """K independent MLPs r_k(x, a): (B, in) -> (K, B) predictions, batched with einsum."""

    def __init__(self, k: int, inp: int, hidden: int):
        super().__init__()
        s1, s2 = (1.0 / inp) ** 0.5, (1.0 / hidden) ** 0.5
        self.w1 = nn.Parameter(torch.empty(k, inp, hidden).uniform_(-s1, s1))
        self.b1 = nn.Parameter(torch.zeros(k, 1, hidden))
        self.w2 = nn.Parameter(torch.empty(k, hidden, 1).uniform_(-s2, s2))
        self.b2 = nn.Parameter(torch.zeros(k, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(torch.einsum("bi,kih->kbh", x, self.w1) + self.b1)
        return (torch.einsum("kbh,kho->kbo", h, self.w2) + self.b2).squeeze(-1)


@register("eme", description="Effective metric-based exploration bonus, EME (Wang et al., 2024)")
class EME(TrainedReward):
    """Scaled behavioural-metric displacement ||phi(s') - phi(s)||, scale from a reward-model ensemble."""

    episodic = False
    latent_dim = None

    def __init__(self, spec: EnvSpec, embed_dim: int = 32, hidden: int = 256, lr: float = 3e-4,
                 ensemble_lr: float = 1e-3, gamma: float = 0.99, policy_coef: float = 0.01,
                 ensemble_size: int = 6, max_scale: float = 10.0, target_tau: float = 0.005,
                 num_updates: int = 16, batch_size: int = 256, seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(embed_dim=embed_dim, hidden=hidden, lr=lr, ensemble_lr=ensemble_lr,
                       ensemble_size=ensemble_size, num_updates=num_updates, batch_size=batch_size)
        if max_scale < 1.0:
            raise ValueError(f"max_scale (M) must be >= 1, got {max_scale!r}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        self.gamma, self.policy_coef, self.max_scale, self.target_tau = gamma, policy_coef, max_scale, target_tau
        self.num_updates, self.batch_size = num_updates, batch_size
        with self.init_rng():
            self.phi = make_phi(spec, embed_dim, hidden)
            self.ensemble = RewardEnsemble(ensemble_size, embed_dim + spec.action_dim, hidden)
        self.phi_target = copy.deepcopy(self.phi).requires_grad_(False)
        self.to(self.device)
        self.optimizer = torch.optim.Adam([
            {"params": list(self.phi.parameters()), "lr": lr},
            {"params": list(self.ensemble.parameters()), "lr": ensemble_lr},
        ])

    def scale(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min(max(1 + Var_k r_k(z, a), 1), M): (B,)."""
        preds = self.ensemble(torch.cat([z, action_input(actions, self.spec)], dim=-1))
        return (1.0 + preds.var(0, unbiased=False)).clamp(1.0, self.max_scale)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        T, N = batch.rewards.shape
        z = encode_chunked(self.phi, flatten_time(batch.obs))
        z_next = encode_chunked(self.phi, batch.next_obs)
        actions = batch.actions.reshape(T * N, *batch.actions.shape[2:])
        return (self.scale(z, actions) * (z_next - z).norm(dim=-1)).reshape(T, N)

    def policy_distance(self, a_i: torch.Tensor, a_j: torch.Tensor) -> torch.Tensor:
        if self.spec.num_actions is not None:
            return (a_i.reshape(-1) != a_j.reshape(-1)).float()
        return (a_i.reshape(a_i.shape[0], -1).float() - a_j.reshape(a_j.shape[0], -1).float()).norm(dim=-1)

    def losses(self, mb: dict) -> dict[str, torch.Tensor]:
        m = mb["rewards"].shape[0] // 2 * 2
        i, j = torch.arange(0, m, 2, device=self.device), torch.arange(1, m, 2, device=self.device)
        z = self.phi(mb["obs"])
        d = (z[i] - z[j]).norm(dim=-1)
        with torch.no_grad():
            zn = self.phi_target(mb["next_obs"])
            r = mb["rewards"].float()
            target = ((r[i] - r[j]).abs() + self.gamma * (zn[i] - zn[j]).norm(dim=-1)
                      + self.policy_coef * self.policy_distance(mb["actions"][i], mb["actions"][j]))
        metric = (d - target).square().mean()
        preds = self.ensemble(torch.cat([z.detach(), action_input(mb["actions"], self.spec)], dim=-1))
        reward = (preds - mb["rewards"].float()[None]).square().mean()
        return {"metric": metric, "reward": reward}

    def update(self, batch: RolloutBatch) -> None:
        data = self.training_data(batch)
        sums = {"metric": torch.zeros((), device=self.device), "reward": torch.zeros((), device=self.device)}
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)  # i.i.d. rows: consecutive pairs are random pairs
            out = self.losses(mb)
            self.step(out["metric"] + out["reward"])
            with torch.no_grad():
                for p, tp in zip(self.phi.parameters(), self.phi_target.parameters()):
                    tp.lerp_(p, self.target_tau)
            sums = {k: sums[k] + out[k].detach() for k in sums}
        self.record(**{f"eme_{k}_loss": v / self.num_updates for k, v in sums.items()})
