"""Gymnasium spaces and state flattening for batched torch observations (ManiSkill's conventions, torch only).

- :func:`flatten_obs`: a nested dict of (N, ...) tensors -> (N, D) float32, keys in insertion order, as
  ManiSkill's ``flatten_state_dict`` builds the ``state`` observation from ``state_dict``;
- :func:`space_of`: the space of an observation (single-env shapes, or batched with the env axis);
- :func:`batch_action_space`: ManiSkill's batched action space of N envs;
- :class:`FlattenObservation`: the wrapper that gives a gym.make'd torch env the trainers' observation keys.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

__all__ = ["FlattenObservation", "batch_action_space", "flatten_obs", "space_of"]


def flatten_obs(obs: dict) -> torch.Tensor:
    """(N, D) float32: every leaf of the nested dict ``obs`` reshaped to (N, -1) and concatenated in order."""
    parts = []

    def walk(d: dict) -> None:
        for v in d.values():
            if isinstance(v, dict):
                walk(v)
            else:
                parts.append(v.reshape(v.shape[0], -1).float())

    walk(obs)
    return torch.cat(parts, 1)


def _box(t: torch.Tensor, batched: bool) -> gym.spaces.Box:
    shape = tuple(t.shape) if batched else tuple(t.shape[1:])
    dtype = np.dtype(str(t.dtype).replace("torch.", ""))
    if dtype == np.uint8:
        return gym.spaces.Box(0, 255, shape=shape, dtype=np.uint8)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return gym.spaces.Box(info.min, info.max, shape=shape, dtype=dtype)
    if dtype == np.bool_:
        return gym.spaces.Box(0, 1, shape=shape, dtype=np.bool_)
    return gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)


def space_of(obs, batched: bool) -> gym.spaces.Space:
    """The Box (tensor) or Dict (nested dict) space of a batched observation; ``batched``: keep the env axis."""
    if isinstance(obs, dict):
        return gym.spaces.Dict({k: space_of(v, batched) for k, v in obs.items()})
    return _box(obs, batched)


def batch_action_space(single: gym.spaces.Space, num_envs: int) -> gym.spaces.Space:
    """ManiSkill's batched action space: Discrete(n) -> MultiDiscrete([n] * N), Box(S) -> Box((N, *S))."""
    if isinstance(single, gym.spaces.Discrete):
        return gym.spaces.MultiDiscrete(np.full(num_envs, single.n))
    return gym.vector.utils.batch_space(single, num_envs)


class FlattenObservation(gym.ObservationWrapper):
    """The torch simulator's observations as the trainers' VecEnv sees them (ManiSkill's
    ``FlattenRGBDObservationWrapper`` layout): ``state`` stays a tensor; the other modes become
    ``{"state": agent + extra flattened, "rgb": uint8, "depth": int16}`` (the image keys the mode has)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = space_of(self.observation(env.unwrapped._get_obs()), batched=True)

    def observation(self, obs):
        if isinstance(obs, torch.Tensor):
            return obs
        images = obs.get("sensor_data", {}).get("rover_camera", {})
        out = {"state": flatten_obs({k: v for k, v in obs.items() if k not in ("sensor_data", "sensor_param")})}
        out.update({k: images[k] for k in ("rgb", "depth") if k in images})
        return out
