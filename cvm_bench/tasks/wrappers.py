"""Wrappers that let ManiSkill's tools work with every cvm-bench task.

ManiSkill's ``RecordEpisode`` (video + ``.h5``/``.json`` trajectories) assumes one Box action space:
it records actions as a float ``(T, A)`` array and batches a sampled action with ``.repeat``. The
bimanual tasks take a Dict (one Box per arm) and the rover's default ``se2_discrete`` mode takes a
Discrete index, and both fail inside ``RecordEpisode``. :class:`BoxActionWrapper` presents every task's
action space as one Box, so that recording works for all six task ids::

    env = gym.make("CVM-Handover-v1", obs_mode="rgb", render_mode="rgb_array")
    env = RecordEpisode(BoxActionWrapper(env), output_dir="videos", save_trajectory=True)

The recorded ``actions`` are then the wrapper's flat actions (see the class docstring for the
layout), readable with ``mani_skill.trajectory.dataset.ManiSkillTrajectoryDataset``. See
docs/architecture.md for where the tasks sit in the package.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from cvm_bench.tasks.common import check_array_action

__all__ = ["BoxActionWrapper"]


class BoxActionWrapper(gym.ActionWrapper):
    """One ``Box`` action space for any cvm-bench task (put it directly on the ``gym.make``'d env).

    - Dict of Box (bimanual tasks): the entries concatenated in the Dict's key order, so
      ``[left arm (8), right arm (8)]`` = 16 floats, as ManiSkill's ``FlattenActionSpaceWrapper`` does.
    - Discrete(n) (rover, ``se2_discrete``): ``Box(0, n - 1, (1,))`` holding the action index; the value
      is rounded to the nearest index (as the rover's controller does for float actions), so a sampled
      ``[3.2]`` drives action 3 and the recorded float replays to the same index.
    - Box (rover, ``se2_vel``): unchanged.

    ``step`` takes ``(A,)`` or ``(num_envs, A)`` (numpy or torch); a wrong shape, NaN or inf is a
    ValueError naming the value and the expected shape, before anything reaches the env. Index
    rounding and splitting run batched on the action's device (no per-env loop).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        inner = self.env.unwrapped.single_action_space
        self._inner = inner
        self._slices: dict[str, slice] = {}
        if isinstance(inner, spaces.Dict):
            lows, highs, start = [], [], 0
            for key, sub in inner.items():
                if not isinstance(sub, spaces.Box) or len(sub.shape) != 1:
                    raise ValueError(f"BoxActionWrapper: Dict entry {key!r} is {sub}; need a 1-d Box per entry")
                self._slices[key] = slice(start, start + sub.shape[0])
                start += sub.shape[0]
                lows.append(np.broadcast_to(sub.low, sub.shape))
                highs.append(np.broadcast_to(sub.high, sub.shape))
            single = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)
        elif isinstance(inner, spaces.Discrete):
            lo, hi = int(inner.start), int(inner.start + inner.n - 1)
            single = spaces.Box(float(lo), float(hi), shape=(1,), dtype=np.float32)
        elif isinstance(inner, spaces.Box):
            single = inner
        else:
            raise ValueError(f"BoxActionWrapper: unsupported action space {inner}; need Dict of Box, Discrete or Box")
        self.num_envs = int(self.env.unwrapped.num_envs)
        self.single_action_space = single
        self.action_space = batch_space(single, self.num_envs) if self.num_envs > 1 else single

    @property
    def base_env(self):
        """The ManiSkill ``BaseEnv`` underneath (ManiSkill's wrappers look for this attribute)."""
        return self.env.unwrapped

    def action(self, action: Any) -> Any:
        """Flat ``(A,)`` / ``(num_envs, A)`` action -> what the task takes (Dict, index tensor or Box)."""
        name = f"{type(self.env.unwrapped).__name__} action (through BoxActionWrapper)"
        check_array_action(name, action, self.single_action_space, self.num_envs)
        a = action if isinstance(action, torch.Tensor) else torch.as_tensor(np.asarray(action))
        if isinstance(self._inner, spaces.Box):
            return action
        if tuple(a.shape) == self.single_action_space.shape:
            a = a[None]  # (1, A): the one env of a num_envs=1 env
        if isinstance(self._inner, spaces.Discrete):
            return a[:, 0].round().long()  # (N,) indices; out-of-range ones are refused by the env's hook
        return {key: a[:, sl] for key, sl in self._slices.items()}
