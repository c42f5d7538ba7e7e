"""``apt`` / ``apt-pm``: particle-based entropy maximisation, APT (Liu & Abbeel, NeurIPS 2021,
"Behavior From the Void: Unsupervised Active Pre-Training").

The bonus is the particle-based (k-nearest-neighbour) entropy estimate of the state distribution
in a learned representation y = f(s') (paper eq. 5-7; URLB's reference ``PBE`` with
``knn_k = 12``, ``knn_avg = True``, ``knn_rms = True``, ``knn_clip = 0``):

    r_t = log( 1 + (1/k) * sum_{j in kNN_k(y_t)} ||y_t - y_j||_2 / m ),

the mean over the k = 12 nearest particles of the batch, divided by m, the running mean of those
distances. Particles are the rollout's T*N next-state representations (at most ``max_particles``,
a random subset when the rollout is larger); a point is never its own neighbour.

The representation follows URLB's APT: an encoder trained with forward and backward (inverse)
dynamics, L = E||f(y, a) - y'||_2 + E||g(y, y') - a||^2 (cross-entropy for discrete actions).
The original APT learns it contrastively on augmented images; the dynamics objective is the one
the standard benchmark implementation uses and also works for state observations. Width 32
(the CVM paper's latent width), Adam lr 1e-4 (URLB).

``apt-pm`` ("Entropy Maximization with PM", CVM paper Table 3): the same bonus with the
representation trained on the policy-mixture buffer (last K = 4 policy snapshots).

Shapes: ``compute(batch)`` -> (T, N) float32 on the batch device.
"""

from __future__ import annotations

import torch

from cvm_bench.agents.intrinsic.base import TrainedReward, check_positive, mask_after_end
from cvm_bench.agents.intrinsic.encoders import ForwardDynamics, InverseDynamics
from cvm_bench.agents.intrinsic.normalize import RunningMeanStd
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch
from cvm_bench.devices import host_reads_free

CHUNK_ELEMENTS = 1 << 26  # distance-matrix entries per chunk off the CPU (256 MB of float32)


def knn_mean_distance(y: torch.Tensor, k: int, max_particles: int, generator: torch.Generator,
                      chunk: int | None = None) -> torch.Tensor:
    """Mean distance of each row of y (M, d) to its k nearest other rows: (M,) float32.

    The reference set is all rows, or ``max_particles`` random rows when M is larger; a row is
    excluded from its own neighbours. No host sync (masking by scatter, not boolean indexing).
    ``chunk``: rows per distance block; default 1024 on the CPU (cache-sized), and on an accelerator as many
    as fit ``CHUNK_ELEMENTS`` entries (a few large launches, not thousands of small ones). The chunking does not
    change the values.
    """
    m = y.shape[0]
    if chunk is None:
        r_max = min(m, max_particles)
        chunk = 1024 if host_reads_free(y.device) else max(1024, CHUNK_ELEMENTS // max(1, r_max))
    if m < 2:
        return torch.zeros(m, device=y.device)
    if m > max_particles:
        ref_idx = torch.randperm(m, generator=generator, device=y.device)[:max_particles]
    else:
        ref_idx = torch.arange(m, device=y.device)
    ref = y[ref_idx]
    r = ref.shape[0]
    pos = torch.full((m,), -1, dtype=torch.int64, device=y.device)
    pos[ref_idx] = torch.arange(r, device=y.device)  # where each row sits in the reference set
    k = min(k, r - 1)
    out = []
    for start in range(0, m, chunk):
        d = torch.cdist(y[start:start + chunk], ref)  # (c, r)
        self_pos = pos[start:start + chunk]
        col = self_pos.clamp_min(0)[:, None]
        keep = d.gather(1, col)
        d.scatter_(1, col, torch.where(self_pos[:, None] >= 0, torch.full_like(keep, float("inf")), keep))
        out.append(d.topk(k, dim=1, largest=False).values.mean(1))
    return torch.cat(out)


@register("apt-pm", description="APT with its representation trained on the policy-mixture buffer (CVM Table 3)",
          policy_mixture=True)
@register("apt", description="Particle-based entropy maximisation, APT (Liu & Abbeel, 2021)")
class APT(TrainedReward):
    """log(1 + mean kNN distance / running mean) of next-state representations in the batch, k = 12."""

    episodic = False
    latent_dim = None

    def __init__(self, spec: EnvSpec, rep_dim: int = 32, hidden: int = 256, knn_k: int = 12,
                 max_particles: int = 8192, lr: float = 1e-4, num_updates: int = 16, batch_size: int = 256,
                 policy_mixture: bool = False, buffer_capacity: int | None = None, mixture_k: int = 4,
                 seed: int | None = None):
        super().__init__(spec, seed=seed, policy_mixture=policy_mixture, buffer_capacity=buffer_capacity,
                         mixture_k=mixture_k)
        check_positive(rep_dim=rep_dim, hidden=hidden, knn_k=knn_k, max_particles=max_particles, lr=lr,
                       num_updates=num_updates, batch_size=batch_size)
        self.knn_k, self.max_particles = int(knn_k), int(max_particles)
        self.num_updates, self.batch_size = num_updates, batch_size
        with self.init_rng():
            self.rep = make_phi(spec, rep_dim, hidden)
            self.forward_model = ForwardDynamics(rep_dim, spec, hidden, squared=False)
            self.backward_model = InverseDynamics(rep_dim, spec, hidden)
        self.distance_rms = RunningMeanStd((), device=self.device)
        self.to(self.device)
        self.optimizer = torch.optim.Adam(
            [*self.rep.parameters(), *self.forward_model.parameters(), *self.backward_model.parameters()], lr=lr)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        y = encode_chunked(self.rep, batch.next_obs)
        dist = knn_mean_distance(y, self.knn_k, self.max_particles, self.generator)
        self.distance_rms.update(dist)
        return torch.log1p(dist / (self.distance_rms.mean + 1e-8)).reshape(batch.rewards.shape)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M): the particles are the trajectories' own next states, distances divided by their
        mean (not the running one); particle subsampling from a generator seeded with ``seed``.
        No state changes."""
        y = encode_chunked(self.rep, batch.next_obs)
        g = torch.Generator(device=self.device)
        g.manual_seed(self.seed)
        dist = knn_mean_distance(y, self.knn_k, self.max_particles, g)
        bonus = torch.log1p(dist / (dist.mean() + 1e-8)).reshape(batch.rewards.shape)
        return mask_after_end(bonus, batch.dones)

    def update(self, batch: RolloutBatch) -> None:
        data = self.training_data(batch)
        fwd_sum = torch.zeros((), device=self.device)
        bwd_sum = torch.zeros((), device=self.device)
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)
            y, y_next = self.rep(mb["obs"]), self.rep(mb["next_obs"])
            fwd = self.forward_model.loss(y, y_next, mb["actions"])
            bwd = self.backward_model.loss(y, y_next, mb["actions"])
            self.step(fwd + bwd)
            fwd_sum, bwd_sum = fwd_sum + fwd.detach(), bwd_sum + bwd.detach()
        self.record(apt_forward_loss=fwd_sum / self.num_updates, apt_backward_loss=bwd_sum / self.num_updates)
