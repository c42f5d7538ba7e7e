"""The core's data types: what the trainers hand to every plug-in.

``EnvSpec`` describes one env batch; ``RolloutBatch`` is one time-major rollout
``(T, N, ...)`` on one device. The trainers (``agents/ppo.py``) and the intrinsic
rewards (``agents/intrinsic/``) both import them from here, so the core does not
depend on the plug-in package.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

Obs = dict[str, torch.Tensor]
Actor = Callable[[Obs, "torch.Generator | None"], torch.Tensor]
"""A policy as evaluation plays it: (obs of Ne envs, on their device; a generator or None) -> the (Ne, *A)
actions on that device. A trainer builds one for an evaluation (``Trainer.actor(num_envs, device)``)."""


@dataclass(frozen=True)
class EnvSpec:
    """What an intrinsic module needs to know about the environment batch.

    obs_shapes: per observation key, the shape of ONE env's observation, e.g.
        ``{"state": (42,)}`` or ``{"state": (29,), "rgb": (128, 128, 9)}``.
        Keys follow ManiSkill's ``FlattenRGBDObservationWrapper``: ``state``
        (float), ``rgb`` (uint8, H x W x 3*cameras), ``depth`` (H x W x cameras).
    action_shape: shape of one env's action; ``()`` for discrete actions.
    num_actions: number of discrete actions, or None for continuous actions.
    num_envs: N, the number of parallel envs.
    device: the batch device (where ``RolloutBatch`` tensors live).
    domain: ``"navigation"`` or ``"manipulation"``: the task family, which keys the
        defaults the paper sets per domain (e.g. the policy-mixture buffer capacity,
        Table 8). The env batch fills it from the task class's ``domain`` attribute.
    """

    obs_shapes: dict[str, tuple[int, ...]]
    action_shape: tuple[int, ...]
    num_actions: int | None
    num_envs: int
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    domain: str = "manipulation"

    @property
    def is_image(self) -> bool:
        return "rgb" in self.obs_shapes or "depth" in self.obs_shapes

    @property
    def action_dim(self) -> int:
        """Width of an action as a model input (one-hot width when discrete)."""
        if self.num_actions is not None:
            return self.num_actions
        n = 1
        for s in self.action_shape:
            n *= s
        return n



@dataclass
class RolloutBatch:
    """One rollout of T steps from N envs.

    obs: observation s_t per key, (T, N, *shape) -- keys as in ``EnvSpec.obs_shapes``
        (``state`` float32, ``rgb``/``depth`` as the env gives them).
    next_obs: s_{t+1} per key, (T, N, *shape). Where an episode ended at step t this is
        the FINAL observation of that episode (not the reset observation), so
        ``(obs[t], next_obs[t])`` is always a real transition.
    actions: a_t, (T, N, *action_shape); int64 (T, N) for discrete actions.
    rewards: extrinsic reward r_ext(s_t, a_t), (T, N) float32.
    terminated: (T, N) bool, the episode ended in a terminal state at step t.
    truncated: (T, N) bool, the episode was cut by the time limit at step t.
    latents: z the policy was conditioned on, (T, N, latent_dim), or None.
    logprobs: log pi(a_t | s_t, z_t) of the acting policy, (T, N) float32, or None.
    values: V(s_t) of the acting critic, (T, N, num_values) float32 (one column per value
        head: extrinsic, then intrinsic with two heads), or None.
    policy_version: index of the policy update that produced the acting policy
        (0 before the first update); the policy-mixture buffer tags data with it.
    """

    obs: Obs
    next_obs: Obs
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    latents: torch.Tensor | None = None
    logprobs: torch.Tensor | None = None
    values: torch.Tensor | None = None
    policy_version: int = 0

    @classmethod
    def allocate(cls, num_steps: int, spec: EnvSpec, obs_dtypes: dict[str, torch.dtype],
                 latent_dim: int | None = None, num_values: int = 1) -> RolloutBatch:
        """Zero-filled storage of T = ``num_steps`` steps for ``spec``'s batch, on ``spec.device``.

        A trainer allocates one batch per run and writes every step into it in place
        (``batch.obs[k][t] = ...``), so a rollout allocates nothing.
        ``obs_dtypes``: dtype per observation key (e.g. uint8 for ``rgb``).
        """
        T, N, dev = num_steps, spec.num_envs, spec.device
        obs = {k: torch.zeros((T, N, *shape), dtype=obs_dtypes[k], device=dev) for k, shape in spec.obs_shapes.items()}
        if spec.num_actions is not None:
            actions = torch.zeros((T, N), dtype=torch.int64, device=dev)
        else:
            actions = torch.zeros((T, N, spec.action_dim), dtype=torch.float32, device=dev)  # policy output width
        return cls(
            obs=obs, next_obs={k: torch.zeros_like(v) for k, v in obs.items()}, actions=actions,
            rewards=torch.zeros((T, N), device=dev),
            terminated=torch.zeros((T, N), dtype=torch.bool, device=dev),
            truncated=torch.zeros((T, N), dtype=torch.bool, device=dev),
            latents=torch.zeros((T, N, latent_dim), device=dev) if latent_dim else None,
            logprobs=torch.zeros((T, N), device=dev),
            values=torch.zeros((T, N, num_values), device=dev),
        )

    @property
    def dones(self) -> torch.Tensor:
        """(T, N) bool: the episode ended at step t (terminated or truncated)."""
        return self.terminated | self.truncated

    @property
    def num_steps(self) -> int:
        return self.rewards.shape[0]

    @property
    def num_envs(self) -> int:
        return self.rewards.shape[1]

    @property
    def device(self) -> torch.device:
        return self.rewards.device

