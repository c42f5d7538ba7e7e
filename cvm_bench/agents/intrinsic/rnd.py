"""``rnd``: Random Network Distillation (Burda et al., 2019, "Exploration by Random Network Distillation").

A fixed, randomly initialised target network f and a trained predictor f_hat see the whitened next
observation x = clip((s' - mu) / sigma, -5, 5) (Sec. 2.4, "observation normalization"). The bonus is
the prediction error (Sec. 2.2, eq. 1 of the paper's notation; official code ``rews_int``):

    b_t = mean_j ( f_hat(x_{t+1})_j - f(x_{t+1})_j )^2

and the predictor minimises the same error on a random ``update_proportion`` of each minibatch
(official ``proportion_of_exp_used_for_predictor_update``, default 1; lower it to keep the
predictor's effective batch fixed as the number of envs grows). RND's reward scaling (divide by the running std of the discounted
intrinsic return) is ``normalize.RewardNormalizer``, applied by PPO, not here.

Defaults follow the paper's Table 4 / official code: 512-d output, lr 1e-4, observation clip 5, the
observation statistics initialised from the first rollout (the paper uses random-agent steps before
training; here the first batch plays that role so the constructor has no side effects), the
predictor one ReLU layer deeper than the target (official ``rnd_predictor``: two extra FC layers).

``state`` and ``rgb`` are whitened (rgb per pixel and channel, as RND whitens its frames); whitened
pixels are mapped affinely from [-5, 5] onto the encoder's [0, 255] input range. ``depth`` goes to
the encoder as the env gives it.

Shapes: ``compute(batch)`` -> (T, N) float32 on the batch device.
"""

from __future__ import annotations

import torch
from torch import nn

from cvm_bench.agents.intrinsic.base import TrainedReward, check_positive, mask_after_end
from cvm_bench.agents.intrinsic.normalize import ObsNormalizer
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.agents.networks import ENCODE_CHUNK, encode_chunked, make_phi, mlp
from cvm_bench.agents.types import EnvSpec, NextObs, RolloutBatch


class _Predictor(nn.Module):
    def __init__(self, spec: EnvSpec, rep_dim: int, hidden: int):
        super().__init__()
        self.trunk = make_phi(spec, rep_dim, hidden)
        self.head = mlp(rep_dim, rep_dim, rep_dim, 2, nn.ReLU)

    def forward(self, obs):
        return self.head(torch.relu(self.trunk(obs)))


@register("rnd", description="Random Network Distillation (Burda et al., 2019)")
class RND(TrainedReward):
    """Prediction error of a trained predictor against a fixed random network, on whitened s'."""

    episodic = False
    latent_dim = None

    def __init__(self, spec: EnvSpec, rep_dim: int = 512, hidden: int = 256, lr: float = 1e-4,
                 num_updates: int = 16, batch_size: int = 512, update_proportion: float = 1.0,
                 obs_clip: float = 5.0, seed: int | None = None):
        super().__init__(spec, seed=seed)
        check_positive(rep_dim=rep_dim, hidden=hidden, lr=lr, num_updates=num_updates, batch_size=batch_size,
                       obs_clip=obs_clip)
        if not 0.0 < update_proportion <= 1.0:
            raise ValueError(f"update_proportion must be in (0, 1], got {update_proportion!r}")
        self.num_updates, self.batch_size, self.update_proportion = num_updates, batch_size, update_proportion
        with self.init_rng():
            self.target = make_phi(spec, rep_dim, hidden).requires_grad_(False)
            self.predictor = _Predictor(spec, rep_dim, hidden)
        # whitened keys: state, and rgb per pixel (RND whitens its frames per pixel); depth goes as is
        self.obs_clip = float(obs_clip)
        self.obs_norms = nn.ModuleDict({k: ObsNormalizer(spec.obs_shapes[k], clip=obs_clip, device=self.device)
                                        for k in ("state", "rgb") if k in spec.obs_shapes})
        self.stats_ready = False
        self.stats_pending = True  # this rollout's observations are not yet in the statistics
        self.to(self.device)
        self.optimizer = torch.optim.Adam(self.predictor.parameters(), lr=lr)

    def _inputs(self, obs):
        out = dict(obs)
        for k, norm in self.obs_norms.items():
            x = norm(obs[k])
            if k == "rgb":  # whitened pixels in [-clip, clip] -> the encoder's uint8 range [0, 255]
                x = (x + self.obs_clip) * (255.0 / (2 * self.obs_clip))
            out[k] = x
        return out

    def _update_stats(self, obs) -> None:
        for k, norm in self.obs_norms.items():
            norm.update(obs[k].float())

    def _error(self, obs) -> torch.Tensor:
        if isinstance(obs, NextObs):  # a rollout's next observations, one encoder chunk at a time
            return torch.cat([self._error(o) for o in obs.chunks(ENCODE_CHUNK)])
        x = self._inputs(obs)
        return (encode_chunked(self.predictor, x) - encode_chunked(self.target, x)).square().mean(-1)

    @torch.no_grad()
    def compute(self, batch: RolloutBatch) -> torch.Tensor:
        nxt = batch.next_obs
        if not self.stats_ready:  # first rollout: it initialises the statistics (counted once)
            self._update_stats(nxt)
            self.stats_pending = False
        self.stats_ready = True
        return self._error(nxt).reshape(batch.rewards.shape)

    @torch.no_grad()
    def score_trajectories(self, batch: RolloutBatch) -> torch.Tensor:
        """(T, M) prediction error with the current observation statistics; no state changes."""
        err = self._error(batch.next_obs).reshape(batch.rewards.shape)
        return mask_after_end(err, batch.dones)

    def update(self, batch: RolloutBatch) -> None:
        data = self.training_data(batch)
        if self.stats_pending:  # RND updates the observation statistics with every rollout
            self._update_stats(batch.next_obs)
        self.stats_pending = True
        total = torch.zeros((), device=self.device)
        for _ in range(self.num_updates):
            mb = data.sample(self.batch_size, self.generator)
            err = self._error(mb["next_obs"])
            keep = (torch.rand(err.shape, generator=self.generator, device=self.device)
                    < self.update_proportion).float()
            loss = (err * keep).sum() / keep.sum().clamp_min(1.0)
            self.step(loss)
            total = total + loss.detach()
        self.record(rnd_predictor_loss=total / self.num_updates)

    def extra_state(self):
        return {"stats_ready": self.stats_ready, "stats_pending": self.stats_pending}

    def load_extra_state(self, state):
        self.stats_ready = bool(state["stats_ready"])
        self.stats_pending = bool(state["stats_pending"])
