"""Networks shared by the policy and the intrinsic rewards: one MLP builder, one image encoder.

Observations are dicts of (B, *shape) tensors with keys ``state`` (float32, (B, D)),
``rgb`` (uint8, (B, H, W, 3*cams)) and ``depth`` ((B, H, W, cams); ManiSkill gives int16
millimetres, float depth is taken as metres), as ``FlattenRGBDObservationWrapper`` gives
them. Images stay in their integer dtype until :class:`ImageEncoder` (the only place that
turns pixels into floats), so rollouts and replay buffers hold uint8/int16.

- :func:`mlp`: the one MLP builder (policy heads, latent encoders, dynamics heads).
- :class:`ImageEncoder`: the one conv encoder (NatureCNN, as ManiSkill's PPO rgb baseline, or
  keypoints through a spatial softmax) over all cameras' rgb and depth channels.
- :class:`ObsEncoder`: the policy's trunk; :class:`ActorCritic`: the PPO policy and value.
- :class:`PhiNet` / :func:`make_phi`: the latent encoder phi(s) of the intrinsic rewards.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.distributions import Categorical, Normal

from cvm_bench.agents import sampling
from cvm_bench.agents.types import EnvSpec, NextObs, Obs

IMAGE_KEYS = ("rgb", "depth")
OBS_KEYS = ("state", *IMAGE_KEYS)


def layer_init(layer: nn.Module, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Module:
    """Orthogonal weights with gain ``std``, constant bias (the usual PPO initialisation)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(in_dim: int, hidden_dim: int, out_dim: int, hidden_layers: int = 2,
        activation: type[nn.Module] = nn.ReLU, out_gain: float | None = None) -> nn.Sequential:
    """``hidden_layers`` x (Linear(hidden_dim) + activation), then Linear(out_dim).

    ``out_gain=None``: PyTorch's default initialisation. A number: the PPO initialisation,
    orthogonal weights with gain sqrt(2) on hidden layers and ``out_gain`` on the output.
    """
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(hidden_layers):
        linear = nn.Linear(d, hidden_dim)
        layers += [linear if out_gain is None else layer_init(linear), activation()]
        d = hidden_dim
    linear = nn.Linear(d, out_dim)
    layers.append(linear if out_gain is None else layer_init(linear, std=out_gain))
    return nn.Sequential(*layers)


def check_obs_shapes(spec: EnvSpec, who: str) -> None:
    """ValueError naming the bad key/shape unless ``spec.obs_shapes`` is state (D,) and/or images (H, W, C)."""
    shapes = spec.obs_shapes
    if not shapes:
        raise ValueError(f"{who}: spec.obs_shapes is empty; need at least one of {list(OBS_KEYS)}")
    unknown = sorted(set(shapes) - set(OBS_KEYS))
    if unknown:
        raise ValueError(f"{who}: unsupported observation keys {unknown}; supported: {list(OBS_KEYS)}")
    if "state" in shapes and len(shapes["state"]) != 1:
        raise ValueError(f"{who}: 'state' must be 1-D per env, got shape {tuple(shapes['state'])}")
    hw = None
    for k in IMAGE_KEYS:
        if k in shapes:
            if len(shapes[k]) != 3:
                raise ValueError(f"{who}: {k!r} must be (H, W, C) per env, got {tuple(shapes[k])}")
            if hw is not None and tuple(shapes[k][:2]) != hw:
                raise ValueError(f"{who}: rgb and depth must share H, W; got {hw} and {tuple(shapes[k][:2])}")
            hw = tuple(shapes[k][:2])


def image_planes(obs: Obs, keys: list[str]) -> torch.Tensor:
    """(B, H, W, C) images of ``keys`` -> one float (B, C_total, H, W) in [0, 1].

    rgb uint8 -> x / 255; depth: integer millimetres -> metres d -> d / (1 + d) (float depth
    is taken as metres), so near obstacles keep resolution and far ones saturate below 1.
    """
    planes = []
    for k in keys:
        x = obs[k]
        if k == "rgb":
            planes.append(x.float() / 255.0)
        else:
            d = (x.float() / 1000.0 if not x.is_floating_point() else x.float()).clamp_min(0.0)
            planes.append(d / (1.0 + d))
    return torch.cat(planes, dim=-1).permute(0, 3, 1, 2)


IMAGE_ARCHS = ("nature", "spatial_softmax")


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) maps -> (B, 2K) expected image coordinates (x, y in [-1, 1]) of each map's softmax over H x W,
    with one learned temperature (Levine et al., 2016; robomimic's image policies)."""

    def __init__(self, h: int, w: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, h), torch.linspace(-1.0, 1.0, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))  # (H*W, 2)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        b, k = maps.shape[:2]
        attention = torch.softmax(maps.reshape(b, k, -1) / self.log_temperature.exp(), dim=-1)  # (B, K, H*W)
        return (attention @ self.grid).reshape(b, 2 * k)


class ImageEncoder(nn.Module):
    """The conv encoder: all cameras' rgb + depth (B, H, W, C) -> (B, out_dim) float32, ReLU features.

    ``arch="nature"`` (the default): NatureCNN (Mnih et al., 2015; ManiSkill's PPO rgb baseline): conv 32 8x8/4,
    64 4x4/2, 64 3x3/1, then Linear + ReLU. Images smaller than 36 px (down to 12 px) use the same three layers with
    4x4/2, 3x3/1, 3x3/1 kernels so tiny cameras still work.
    ``arch="spatial_softmax"``: conv 32 8x8/4 (3x3/1 below 36 px), conv 32 3x3/1, a 1x1 conv to 32 keypoint maps,
    a :class:`SpatialSoftmax` (each map's expected x, y: sub-cell positions from the coarse maps), then Linear +
    ReLU: features that say where things are (the standard image encoder of behaviour cloning from few demos), at
    about NatureCNN's cost (a 5x5/2 stem costs about 3x more at 64x64).
    Orthogonal init.
    """

    KEYPOINTS = 32

    def __init__(self, spec: EnvSpec, out_dim: int = 256, arch: str = "nature"):
        super().__init__()
        check_obs_shapes(spec, "ImageEncoder")
        if arch not in IMAGE_ARCHS:
            raise ValueError(f"ImageEncoder: arch={arch!r}; valid values: {', '.join(IMAGE_ARCHS)}")
        self.keys = [k for k in IMAGE_KEYS if k in spec.obs_shapes]
        if not self.keys:
            raise ValueError(f"ImageEncoder: spec has no image key {list(IMAGE_KEYS)}: {spec.obs_shapes}")
        h, w = spec.obs_shapes[self.keys[0]][:2]
        channels = sum(spec.obs_shapes[k][2] for k in self.keys)
        if min(h, w) < 12:
            raise ValueError(f"ImageEncoder: images must be at least 12x12, got {h}x{w}")
        self.arch = arch
        big = min(h, w) >= 36
        if arch == "nature":
            kernels, widths = ((8, 4), (4, 2), (3, 1)) if big else ((4, 2), (3, 1), (3, 1)), (32, 64, 64)
        else:
            kernels, widths = ((8, 4), (3, 1)) if big else ((3, 1), (3, 1)), (32, 32)
        layers: list[nn.Module] = []
        c = channels
        for out_c, (k, s) in zip(widths, kernels):
            layers += [layer_init(nn.Conv2d(c, out_c, k, stride=s)), nn.ReLU()]
            c = out_c
        if arch == "spatial_softmax":
            layers.append(layer_init(nn.Conv2d(c, self.KEYPOINTS, 1)))
        with torch.no_grad():
            maps = nn.Sequential(*layers)(torch.zeros(1, channels, h, w))  # (1, C, H', W')
        head = nn.Flatten() if arch == "nature" else SpatialSoftmax(*maps.shape[2:])
        self.cnn = nn.Sequential(*layers, head)
        n_flat = maps[0].numel() if arch == "nature" else 2 * self.KEYPOINTS
        self.proj = nn.Sequential(layer_init(nn.Linear(n_flat, out_dim)), nn.ReLU())
        self.out_dim = out_dim

    def forward(self, obs: Obs) -> torch.Tensor:
        return self.proj(self.cnn(image_planes(obs, self.keys)))


class ObsEncoder(nn.Module):
    """The policy's trunk: observation dict -> feature (B, out_dim) float32.

    State-only: identity on ``state`` (out_dim = D), the MLP heads do the work.
    Images: :class:`ImageEncoder` (``image_arch``) to ``image_dim``; with ``state`` present it is fused with a
    one-layer state MLP (``state_dim``).
    """

    def __init__(self, spec: EnvSpec, image_dim: int = 256, state_dim: int = 256, image_arch: str = "nature"):
        super().__init__()
        check_obs_shapes(spec, "ObsEncoder")
        self.has_state = "state" in spec.obs_shapes
        has_images = any(k in spec.obs_shapes for k in IMAGE_KEYS)
        self.image = ImageEncoder(spec, image_dim, image_arch) if has_images else None
        if self.image is None:
            (self.out_dim,) = spec.obs_shapes["state"]
            return
        self.out_dim = image_dim
        if self.has_state:
            (d,) = spec.obs_shapes["state"]
            self.state_mlp = nn.Sequential(layer_init(nn.Linear(d, state_dim)), nn.ReLU())
            self.out_dim += state_dim

    def forward(self, obs: Obs) -> torch.Tensor:
        if self.image is None:
            return obs["state"].float()
        feat = self.image(obs)
        if self.has_state:
            feat = torch.cat([feat, self.state_mlp(obs["state"].float())], dim=-1)
        return feat


class PhiNet(nn.Module):
    """``phi``: obs dict -> latent (*lead, latent_dim) float32 on the parameters' device.

    Inputs may carry any leading batch shape: ``obs[k]`` of shape (*lead, *obs_shapes[k]).
    State-only: a 2-hidden-layer ELU :func:`mlp`. Images: :class:`ImageEncoder` to ``hidden``,
    fused with a Linear + ELU state branch when ``state`` exists, then a 1-hidden-layer ELU
    MLP to ``latent_dim``. Keys of the observation not in the spec are ignored.
    """

    def __init__(self, spec: EnvSpec, latent_dim: int = 32, hidden: int = 256):
        super().__init__()
        if latent_dim < 1 or hidden < 1:
            raise ValueError(f"latent_dim and hidden must be >= 1, got latent_dim={latent_dim}, hidden={hidden}")
        check_obs_shapes(spec, "make_phi")
        self.obs_shapes = {k: tuple(v) for k, v in spec.obs_shapes.items()}
        self.latent_dim = latent_dim
        self.has_state = "state" in self.obs_shapes
        if not any(k in self.obs_shapes for k in IMAGE_KEYS):
            self.image = None
            self.state_net = mlp(self.obs_shapes["state"][0], hidden, latent_dim, 2, nn.ELU)
            return
        self.image = ImageEncoder(spec, hidden)
        fused = hidden
        if self.has_state:
            self.state_proj = nn.Sequential(nn.Linear(self.obs_shapes["state"][0], hidden), nn.ELU())
            fused += hidden
        self.head = mlp(fused, hidden, latent_dim, 1, nn.ELU)

    def _lead(self, obs: Obs) -> tuple[int, ...]:
        for k, shape in self.obs_shapes.items():
            if k not in obs:
                raise ValueError(f"phi: observation key {k!r} missing; got keys {sorted(obs)}")
            x = obs[k]
            if tuple(x.shape[x.dim() - len(shape):]) != shape:
                raise ValueError(f"phi: obs[{k!r}] has shape {tuple(x.shape)}, expected (*batch, {shape})")
        k, shape = next(iter(self.obs_shapes.items()))
        return tuple(obs[k].shape[: obs[k].dim() - len(shape)])

    def forward(self, obs: Obs) -> torch.Tensor:
        lead = self._lead(obs)
        flat = {k: obs[k].reshape(-1, *self.obs_shapes[k]) for k in self.obs_shapes}
        if self.image is None:
            return self.state_net(flat["state"].float()).reshape(*lead, self.latent_dim)
        feats = [self.image(flat)]
        if self.has_state:
            feats.append(self.state_proj(flat["state"].float()))
        return self.head(torch.cat(feats, dim=-1)).reshape(*lead, self.latent_dim)


def make_phi(spec: EnvSpec, latent_dim: int = 32, hidden: int = 256) -> PhiNet:
    """Encoder phi for ``spec`` on ``spec.device``: obs dict of (B, *shape) -> (B, latent_dim)."""
    return PhiNet(spec, latent_dim=latent_dim, hidden=hidden).to(spec.device)


ENCODE_CHUNK = 8192
"""Rows an encoder sees at once over a whole rollout (``encode_chunked``)."""


def encode_chunked(net: nn.Module, obs: Obs | NextObs, chunk: int = ENCODE_CHUNK) -> torch.Tensor:
    """``net(obs)`` for obs of shape (M, *shape) in chunks of ``chunk`` rows -> (M, out).

    Bounds the activation memory of image encoders on large rollouts (T * N rows). ``obs`` may be a rollout's
    ``NextObs`` (its T * N flat rows, gathered one chunk at a time, never as a whole copy).
    """
    if isinstance(obs, NextObs):
        if obs.num_rows <= chunk:
            return net(obs.rows(slice(0, obs.num_rows)))
        return torch.cat([net(o) for o in obs.chunks(chunk)], dim=0)
    m = next(iter(obs.values())).shape[0]
    if m <= chunk:
        return net(obs)
    return torch.cat([net({k: v[i:i + chunk] for k, v in obs.items()}) for i in range(0, m, chunk)], dim=0)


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
        self.actor = mlp(in_dim, hidden_dim, out, hidden_layers, nn.Tanh, out_gain=0.01 * math.sqrt(2))
        self.critic = mlp(in_dim, hidden_dim, num_values, hidden_layers, nn.Tanh, out_gain=1.0)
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
        """The policy's distribution at ``feat``. No argument validation: it reads the host (2-3 syncs per call on
        a GPU), and non-finite outputs are the divergence guard's to report (``cvm_bench.divergence``), once per
        iteration, naming what diverged."""
        if self.discrete:
            return Categorical(logits=self.actor(feat), validate_args=False)
        mean = self.actor(feat)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp(), validate_args=False)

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
                action = sampling.categorical(dist.probs, generator)  # no host read on an accelerator
            logprob = dist.log_prob(action)
        else:
            if deterministic:
                action = dist.mean
            else:
                noise = torch.randn(dist.mean.shape, device=feat.device, generator=generator)
                action = dist.mean + dist.stddev * noise
            logprob = dist.log_prob(action).sum(-1)
        return action, logprob, self.critic(feat)

    def score_actions(
        self, obs: Obs, action: torch.Tensor, latent: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logprob (B,), entropy (B,), values (B, num_values)) of given actions, with grad (PPO's update)."""
        feat = self.features(obs, latent)
        dist = self.distribution(feat)
        if self.discrete:
            return dist.log_prob(action.long()), dist.entropy(), self.critic(feat)
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(feat)
