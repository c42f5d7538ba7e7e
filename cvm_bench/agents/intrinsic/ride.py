"""``ride``: Rewarding Impact-Driven Exploration (Raileanu & Rocktaeschel, ICLR 2020).

An embedding phi is trained with a forward model f(phi(s), a) ~ phi(s') and an inverse model
g(phi(s), phi(s')) ~ a (paper eqs. 2-4; official losses: forward = mean ||f - phi(s')||_2,
inverse = cross-entropy / squared error, weighted 10 and 0.1 as the official defaults
``forward_loss_coef`` / ``inverse_loss_coef``). The bonus is the impact of the transition divided
by the square root of the episodic visit count of the new state (paper eq. 1):

    b_t = || phi(s_{t+1}) - phi(s_t) ||_2 / sqrt( N_ep(s_{t+1}) )

RIDE counts exact observations of MiniGrid; here observations are continuous, so N_ep counts
SimHash codes (Tang et al., 2017): code(s) = sign(A g(s)) with a fixed Gaussian A (k = ``hash_bits``
rows) and g(s) the state vector concatenated with 8x8 average-pooled images (rgb / 255; depth
mapped to [0, 1) as ``make_phi`` does).
Counts live in a per-env table (N, 2^k) that restarts where an episode ended, so an episode may
continue across rollouts; ``compute`` walks the T steps with batched ops over envs.

Shapes: ``compute(batch)`` -> (T, N) float32 on the batch device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cvm_bench.agents.gae import flatten_time
from cvm_bench.agents.intrinsic.base import TrainedReward, check_positive, mask_after_end
from cvm_bench.agents.intrinsic.encoders import ForwardDynamics, InverseDynamics
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import ENCODE_CHUNK, encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


def hash_features(obs: dict[str, torch.Tensor], pool: int = 8) -> torch.Tensor:
    """g(s): (B, *shape) per key -> (B, F) float32: state as is, images in [0, 1] average-pooled to pool x pool."""
    parts = []
    for key in sorted(obs):
        x = obs[key]
        if key in ("rgb", "depth"):
            img = x.float()
            if key == "rgb":
                img = img / 255.0
            else:  # as make_phi: integer depth is millimetres; metres d -> d / (1 + d) in [0, 1)
                img = (img / 1000.0 if not x.is_floating_point() else img).clamp_min(0.0)
                img = img / (1.0 + img)
            img = F.adaptive_avg_pool2d(img.permute(0, 3, 1, 2), pool)
            parts.append(img.reshape(img.shape[0], -1))
        else:
            parts.append(x.reshape(x.shape[0], -1).float())
    return torch.cat(parts, dim=-1)


def hash_width(spec: EnvSpec, pool: int = 8) -> int:
    width = 0
    for key, shape in spec.obs_shapes.items():
        if key in ("rgb", "depth"):
            width += pool * pool * shape[-1]
        else:
            n = 1
            for s in shape:
                n *= s
            width += n
    return width


@register("ride", description="Impact-driven exploration, RIDE (Raileanu & Rocktaeschel, 2020)")
class RIDE(TrainedReward):
    """||phi(s') - phi(s)|| / sqrt(episodic count of s'), phi from forward + inverse dynamics."""

    episodic = True
    latent_dim = None

    def __init__(self, spec: EnvSpec, embed_dim: int = 128, hidden: int = 256, lr: float = 1e-4,
                 forward_coef: float = 10.0, inverse_coef: float = 0.1, hash_bits: int = 12,
                 num_updates: int = 16, batch_size: int = 256, seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(embed_dim=embed_dim, hidden=hidden, lr=lr, num_updates=num_updates, batch_size=batch_size)
        if not 1 <= hash_bits <= 20:
            raise ValueError(f"hash_bits must be in [1, 20], got {hash_bits!r}")
        self.forward_coef, self.inverse_coef = forward_coef, inverse_coef
        self.num_updates, self.batch_size = num_updates, batch_size
        with self.init_rng():
            self.phi = make_phi(spec, embed_dim, hidden)
            self.forward_model = ForwardDynamics(embed_dim, spec, hidden, squared=False)
            self.inverse_model = InverseDynamics(embed_dim, spec, hidden)
            self.register_buffer("hash_proj", torch.randn(hash_width(spec), hash_bits))
        self.register_buffer("bit_weights", 2 ** torch.arange(hash_bits))
        self.register_buffer("episodic_counts", torch.zeros(spec.num_envs, 2**hash_bits, dtype=torch.int32))
        self.to(self.device)
        self.optimizer = torch.optim.Adam(
            [*self.phi.parameters(), *self.forward_model.parameters(), *self.inverse_model.parameters()], lr=lr)

    def codes(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """SimHash bucket of each row: (B,) int64 in [0, 2^hash_bits)."""
        bits = (hash_features(obs) @ self.hash_proj) > 0
        return (bits.long() * self.bit_weights).sum(-1)

    def _scan(self, batch: RolloutBatch, counts: torch.Tensor) -> torch.Tensor:
        """Bonuses (T, N); advances the visit ``counts`` (N, 2^bits) in place."""
        T, N = batch.rewards.shape
        obs, nxt = flatten_time(batch.obs), batch.next_obs
        impact = (encode_chunked(self.phi, nxt) - encode_chunked(self.phi, obs)).norm(dim=-1).reshape(T, N)
        codes = torch.cat([self.codes(o) for o in nxt.chunks(ENCODE_CHUNK)]).reshape(T, N)
        dones = batch.dones
        rows = torch.arange(N, device=self.device)
        visits = torch.empty(T, N, device=self.device)
        for t in range(T):  # time loop, batched over envs
            counts[rows, codes[t]] += 1
            visits[t] = counts[rows, codes[t]].float()
            counts.masked_fill_(dones[t][:, None], 0)
        return impact / visits.sqrt()

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        return self._scan(batch, self.episodic_counts)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M): each trajectory counts its own visits from zero; the rollout's counts are untouched."""
        counts = torch.zeros(batch.rewards.shape[1], self.episodic_counts.shape[1], dtype=self.episodic_counts.dtype,
                             device=self.device)
        return mask_after_end(self._scan(batch, counts), batch.dones)

    def update(self, batch: RolloutBatch) -> None:
        data = self.training_data(batch)
        fwd_sum = torch.zeros((), device=self.device)
        inv_sum = torch.zeros((), device=self.device)
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)
            z, z_next = self.phi(mb["obs"]), self.phi(mb["next_obs"])
            fwd = self.forward_model.loss(z, z_next, mb["actions"])
            inv = self.inverse_model.loss(z, z_next, mb["actions"])
            self.step(self.forward_coef * fwd + self.inverse_coef * inv)
            fwd_sum, inv_sum = fwd_sum + fwd.detach(), inv_sum + inv.detach()
        self.record(ride_forward_loss=fwd_sum / self.num_updates, ride_inverse_loss=inv_sum / self.num_updates)
