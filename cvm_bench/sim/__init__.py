"""The batched torch simulator of the room-coverage tasks (``sim_backend="torch"``).

``gym.make("CVM-RoomCoverage-<Tier>-v1", num_envs=N, sim_backend="torch", device=...)`` builds
:class:`cvm_bench.sim.room_env.TorchRoomCoverageEnv` through :func:`make_env`; nothing here imports SAPIEN
or ManiSkill, so it runs on any machine with torch (a GPU node without SAPIEN's PhysX GPU library, a
laptop). The parts: ``room_env`` (the task, batched), ``rover_dynamics`` (the rover's motion),
``camera`` (depth and flat-shaded RGB), ``spaces`` (gymnasium spaces of batched tensors).
"""

from __future__ import annotations

from typing import Any

__all__ = ["TORCH_TASK_IDS", "make_env", "task_class"]

TORCH_TASK_IDS = ("CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1")
"""The task ids the torch simulator runs (the room-coverage tiers; manipulation stays on ManiSkill)."""

_CLASSES: dict[str, type] = {}


def task_class(env_id: str) -> type:
    """The torch simulator's task class of ``env_id`` (one subclass per tier, its facts from the tier class)."""
    if env_id not in TORCH_TASK_IDS:
        raise ValueError(f"sim_backend='torch' runs the room-coverage tasks only; got {env_id!r}. "
                         f"Valid: {', '.join(TORCH_TASK_IDS)} (manipulation tasks: sim_backend 'cpu' or 'physx_cuda')")
    if env_id not in _CLASSES:
        from cvm_bench.sim.room_env import TorchRoomCoverageEnv
        from cvm_bench.tasks.room_task import ROOM_TIERS

        tier = ROOM_TIERS[env_id]
        name = "Torch" + env_id.split("-")[1] + env_id.split("-")[2] + "Env"
        _CLASSES[env_id] = type(name, (tier, TorchRoomCoverageEnv), {"__doc__": TorchRoomCoverageEnv.__doc__,
                                                                      "__module__": "cvm_bench.sim.room_env"})
    return _CLASSES[env_id]


def make_env(env_id: str, **kwargs: Any):
    """Build the torch simulator's env of ``env_id`` with ``gym.make``'s keyword arguments."""
    return task_class(env_id)(**kwargs)
