"""Actor-critic networks for ManiSkill observation dicts.

Observations are dicts of (B, *shape) tensors with keys ``state`` (float32, (B, D)),
``rgb`` (uint8, (B, H, W, 3*cams)) and ``depth`` ((B, H, W, cams)), as
``FlattenRGBDObservationWrapper`` gives them. ``ObsEncoder`` turns one into a
(B, F) float feature: the state vector as is (state-only) or a CNN over the
channel-concatenated rgb/depth images fused with a state MLP. The actor and critic
MLPs sit on top of that feature, optionally concatenated with a latent z
(B, latent_dim) when the intrinsic reward conditions the policy (RLE, METRA, HILP).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.distributions import Categorical, Normal

from cvm_bench.agents.types import EnvSpec

Obs = dict[str, torch.Tensor]


def layer_init(layer: nn.Module, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Module:
    """Orthogonal weights with gain ``std``, constant bias (the usual PPO initialisation)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int, out_std: float) -> nn.Sequential:
    """``hidden_layers`` tanh layers of ``hidden_dim``, then a linear output with init gain ``out_std``."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(hidden_layers):
        layers += [layer_init(nn.Linear(d, hidden_dim)), nn.Tanh()]
        d = hidden_dim
    layers.append(layer_init(nn.Linear(d, out_dim), std=out_std))
    return nn.Sequential(*layers)


class ObsEncoder(nn.Module):
    """Observation dict -> feature (B, out_dim) float32.

    State-only: identity on ``state`` (out_dim = D), the MLP heads do the work.
    Images: a NatureCNN-style conv stack over rgb (/255) and depth channels
    concatenated (all cameras), projected to ``image_dim``; with ``state`` present
    it is fused with a one-layer state MLP (``state_dim``).
    """

    def __init__(self, spec: EnvSpec, image_dim: int = 256, state_dim: int = 256):
        super().__init__()
        self.keys = sorted(spec.obs_shapes)
        unknown = set(self.keys) - {"state", "rgb", "depth"}
        if unknown:
            raise ValueError(f"ObsEncoder: unknown observation keys {sorted(unknown)}; valid: state, rgb, depth")
        self.has_state = "state" in spec.obs_shapes
        self.image_keys = [k for k in ("rgb", "depth") if k in spec.obs_shapes]
        if not self.image_keys:
            (d,) = spec.obs_shapes["state"]
            self.cnn = None
            self.out_dim = d
            return
        h, w = spec.obs_shapes[self.image_keys[0]][:2]
        channels = sum(spec.obs_shapes[k][2] for k in self.image_keys)
        self.cnn = nn.Sequential(
            layer_init(nn.Conv2d(channels, 32, 8, stride=4)), nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)), nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, channels, h, w)).shape[1]
        self.image_proj = nn.Sequential(layer_init(nn.Linear(n_flat, image_dim)), nn.ReLU())
        self.out_dim = image_dim
        if self.has_state:
            (d,) = spec.obs_shapes["state"]
            self.state_mlp = nn.Sequential(layer_init(nn.Linear(d, state_dim)), nn.ReLU())
            self.out_dim += state_dim

    def forward(self, obs: Obs) -> torch.Tensor:
        if self.cnn is None:
            return obs["state"].float()
        images = []
        for k in self.image_keys:
            x = obs[k].float()
            images.append(x / 255.0 if k == "rgb" else x)
        x = torch.cat(images, dim=-1).permute(0, 3, 1, 2)  # (B, H, W, C) -> (B, C, H, W)
        feat = self.image_proj(self.cnn(x))
        if self.has_state:
            feat = torch.cat([feat, self.state_mlp(obs["state"].float())], dim=-1)
        return feat


class ActorCritic(nn.Module):
    """Policy and value heads over ``ObsEncoder`` features (+ latent z).

    Continuous actions: diagonal Gaussian with a state-independent log std parameter.
    Discrete actions (``spec.num_actions``): categorical over logits.
    ``num_values`` = 1 (one value head) or 2 (extrinsic, intrinsic heads).
    All inputs (B, ...) on the module's device; outputs (B,) or (B, *action_shape).
    """

    def __init__(
        self,
        spec: EnvSpec,
        hidden_dim: int = 256,
        hidden_layers: int = 3,
        latent_dim: int | None = None,
        num_values: int = 1,
        init_logstd: float = -0.5,
    ):
        super().__init__()
        self.spec = spec
        self.discrete = spec.num_actions is not None
        self.latent_dim = latent_dim or 0
        self.num_values = num_values
        self.encoder = ObsEncoder(spec)
        in_dim = self.encoder.out_dim + self.latent_dim
        out = spec.num_actions if self.discrete else spec.action_dim
        self.actor = mlp(in_dim, hidden_dim, hidden_layers, out, out_std=0.01 * math.sqrt(2))
        self.critic = mlp(in_dim, hidden_dim, hidden_layers, num_values, out_std=1.0)
        if not self.discrete:
            self.actor_logstd = nn.Parameter(torch.full((1, spec.action_dim), float(init_logstd)))

    def features(self, obs: Obs, latent: torch.Tensor | None = None) -> torch.Tensor:
        """(B, F + latent_dim) input of the heads."""
        feat = self.encoder(obs)
        if self.latent_dim:
            if latent is None:
                raise ValueError(f"ActorCritic expects a latent z of width {self.latent_dim}, got None")
            feat = torch.cat([feat, latent.float()], dim=-1)
        return feat

    def values(self, obs: Obs, latent: torch.Tensor | None = None) -> torch.Tensor:
        """(B, num_values) value estimates."""
        return self.critic(self.features(obs, latent))

    def distribution(self, feat: torch.Tensor):
        if self.discrete:
            return Categorical(logits=self.actor(feat))
        mean = self.actor(feat)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp())

    def act(
        self,
        obs: Obs,
        latent: torch.Tensor | None = None,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions. Returns (action, logprob (B,), values (B, num_values)).

        action: (B, action_dim) float32 (unclipped Gaussian sample) or (B,) int64.
        ``generator`` makes sampling reproducible and checkpointable.
        """
        feat = self.features(obs, latent)
        dist = self.distribution(feat)
        if self.discrete:
            if deterministic:
                action = dist.logits.argmax(-1)
            else:
                action = torch.multinomial(dist.probs, 1, generator=generator).squeeze(-1)
            logprob = dist.log_prob(action)
        else:
            if deterministic:
                action = dist.mean
            else:
                noise = torch.randn(dist.mean.shape, device=feat.device, generator=generator)
                action = dist.mean + dist.stddev * noise
            logprob = dist.log_prob(action).sum(-1)
        return action, logprob, self.critic(feat)

    def evaluate(
        self, obs: Obs, action: torch.Tensor, latent: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logprob (B,), entropy (B,), values (B, num_values)) of given actions, with grad."""
        feat = self.features(obs, latent)
        dist = self.distribution(feat)
        if self.discrete:
            return dist.log_prob(action.long()), dist.entropy(), self.critic(feat)
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(feat)
