"""``rle``: Random Latent Exploration (Mahankali et al., ICML 2024).

Each env carries a random latent z ~ N(0, I_d) (d = ``latent_dim`` = 32, the official
``feature_size``), resampled where an episode ended and every ``switch_steps`` = 16 steps
(official ``--switch-steps 16``). The policy is conditioned on z (``latent()``), and the reward
of a transition is the projection of the next state's normalised random features on z
(paper Sec. 3, r(s, z) = phi(s)^T z; official ``compute_rle_feat``):

    b_t = ( (f(s_{t+1}) - mu_f) / (sigma_f + 1e-5) )^T z_t

f is a randomly initialised network (here ``make_phi``), mu_f / sigma_f the running per-feature
statistics of f (the official flag ``--norm-rle-features``, off by default in the IsaacGym script;
on here, ``norm_features=True``, because f is a fixed random network whose raw output scale is
arbitrary; initialised from the first rollout, updated with every rollout). The official code
soft-updates f from the value network's trunk (tau = 0.005); the intrinsic-reward interface gives
no access to the critic, so f stays at its random initialisation.

``compute`` reads z from ``batch.latents`` (T, N, d): the z the policy acted on at each step.
Shapes: ``latent()`` -> (N, d); ``compute(batch)`` -> (T, N) float32, on the batch device.
"""

from __future__ import annotations

import torch

from cvm_bench.agents.intrinsic.base import (
    LatentSchedule,
    TrainedReward,
    check_positive,
    mask_after_end,
    require_latents,
)
from cvm_bench.agents.intrinsic.normalize import RunningMeanStd
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import encode_chunked, make_phi
from cvm_bench.agents.types import EnvSpec, RolloutBatch


@register("rle", description="Random Latent Exploration (Mahankali et al., 2024)")
class RLE(TrainedReward):
    """Random-feature reward phi(s')^T z with a per-env random z, switched every 16 steps and at episode end."""

    episodic = True  # z is per-env state that restarts with every episode

    def __init__(self, spec: EnvSpec, latent_dim: int = 32, switch_steps: int = 16, hidden: int = 256,
                 norm_features: bool = True, seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(latent_dim=latent_dim, switch_steps=switch_steps, hidden=hidden)
        self.latent_dim = int(latent_dim)
        self.norm_features = bool(norm_features)
        with self.init_rng():
            self.features = make_phi(spec, latent_dim, hidden).requires_grad_(False)
        self.feature_rms = RunningMeanStd((latent_dim,), device=self.device)
        self.schedule = LatentSchedule(spec.num_envs, latent_dim, self.generator, self.device, dist="gaussian",
                                       switch_steps=switch_steps)
        self.stats_ready = False
        self.stats_pending = True  # this rollout's features are not yet in the statistics
        self.to(self.device)

    def latent(self) -> torch.Tensor:
        return self.schedule.z.clone()

    def observe_step(self, dones: torch.Tensor) -> None:
        self.schedule.observe_step(dones)

    def _features(self, batch: RolloutBatch) -> torch.Tensor:
        return encode_chunked(self.features, batch.next_obs).reshape(*batch.rewards.shape, self.latent_dim)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        z = require_latents(batch, self.latent_dim, "rle")
        feat = self._features(batch)
        if self.norm_features:
            if not self.stats_ready:  # the first rollout initialises the statistics (counted once)
                self.feature_rms.update(feat)
                self.stats_pending = False
            feat = (feat - self.feature_rms.mean) / (self.feature_rms.std + 1e-5)
        self.stats_ready = True
        return (feat * z).sum(-1)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M); z from ``batch.latents``, else a fresh seeded schedule per trajectory; state untouched.

        Before any statistics exist, the features are normalised with this batch's own.
        """
        batch = self.schedule.with_latents(batch, self.seed)
        feat = self._features(batch)
        if self.norm_features:
            rms = self.feature_rms
            if not self.stats_ready:
                rms = RunningMeanStd((self.latent_dim,), device=self.device)
                rms.update(feat)
            feat = (feat - rms.mean) / (rms.std + 1e-5)
        return mask_after_end((feat * batch.latents).sum(-1), batch.dones)

    @torch.no_grad()
    def update(self, batch: RolloutBatch) -> None:
        if self.norm_features and self.stats_pending:
            self.feature_rms.update(self._features(batch))
        self.stats_pending = True

    def extra_state(self):
        return {"stats_ready": self.stats_ready, "stats_pending": self.stats_pending}

    def load_extra_state(self, state):
        self.stats_ready = bool(state["stats_ready"])
        self.stats_pending = bool(state["stats_pending"])
