"""Validation of one Box or Discrete action batch, with no SAPIEN import (both room-coverage backends use it).

:func:`check_array_action` is the array part of :func:`cvm_bench.tasks.common.check_action` (the hook every
ManiSkill task calls in ``_step_action``); the torch simulator (:mod:`cvm_bench.sim`) calls it directly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from cvm_bench.devices import host_reads_free

__all__ = ["check_array_action"]


def _as_tensor(value: Any) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    return torch.as_tensor(np.asarray(value))


def check_array_action(name: str, value: Any, space: spaces.Space, num_envs: int) -> None:
    """ValueError unless ``value`` is one valid action of a Box or Discrete ``space`` (see check_action).

    ``name`` starts the message (e.g. ``"GraspEnv action for 'panda_wristcam-0'"``).
    """
    try:
        a = _as_tensor(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: cannot read {value!r} as an array ({e}); expected {_describe(space)}") from None
    if isinstance(space, spaces.Discrete):
        shapes = {(), (num_envs,)}
    elif isinstance(space, spaces.Box):
        shapes = {tuple(space.shape), (num_envs, *space.shape)}
    else:
        raise ValueError(f"{name}: unsupported action space {space}")
    if tuple(a.shape) not in shapes:
        raise ValueError(
            f"{name} has shape {tuple(a.shape)}; expected one of {sorted(shapes, key=len)} for {_describe(space)} "
            f"with num_envs={num_envs}"
        )
    # Values are checked on the host only: on a CUDA tensor the check would cost a device sync per step
    # (ManiSkill's own NaN check is CPU-sim only for the same reason).
    if not host_reads_free(a.device) or a.numel() == 0:
        return
    if isinstance(space, spaces.Discrete):
        lo, hi = int(space.start), int(space.start + space.n)
        bad = (a < lo) | (a >= hi)
        if a.is_floating_point():
            bad = bad | ~torch.isfinite(a) | (a != a.round())
        if bool(bad.any()):
            raise ValueError(f"{name} = {value!r}: not an integer in range({lo}, {hi}) ({_describe(space)})")
    elif a.is_floating_point() and not bool(torch.isfinite(a).all()):
        raise ValueError(f"{name} contains NaN or inf: {value!r}; expected finite values for {_describe(space)}")


def _describe(space: spaces.Space) -> str:
    if isinstance(space, spaces.Box):
        return f"Box(shape={tuple(space.shape)}, low={float(np.min(space.low)):g}, high={float(np.max(space.high)):g})"
    return str(space)
