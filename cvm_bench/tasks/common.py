"""What the task families share: the action-validation hook, the arm base poses, the robot_uids check.

Both families (manipulation: :mod:`cvm_bench.tasks.bimanual`; navigation:
:mod:`cvm_bench.tasks.room_coverage`) call :func:`check_action` first thing in their
``_step_action`` override and :func:`check_robot_uids` first thing in ``__init__``.
See docs/architecture.md for where the task modules sit in the package.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch
from gymnasium import spaces
from transforms3d.euler import euler2quat

from cvm_bench.devices import host_reads_free
from cvm_bench.tasks.actions import _as_tensor, _describe, check_array_action

__all__ = ["ARM_BASE_Y", "arm_base_poses", "check_action", "check_array_action", "check_reconfiguration",
           "check_robot_uids", "render_material"]

# ----------------------------------------------------------------- arm base poses
ARM_BASE_Y = 0.75
"""Distance (m) of each Panda's base from the table centre line y = 0 (bimanual scene)."""


def arm_base_poses() -> tuple[sapien.Pose, sapien.Pose]:
    """World poses of the (left, right) arm bases: y = -ARM_BASE_Y facing +y, y = +ARM_BASE_Y facing -y.

    Fresh ``sapien.Pose`` objects on every call (they are mutable), used both when the agents are
    loaded and when every episode puts the bases back.
    """
    return (
        sapien.Pose([0.0, -ARM_BASE_Y, 0.0], q=euler2quat(0, 0, np.pi / 2)),
        sapien.Pose([0.0, ARM_BASE_Y, 0.0], q=euler2quat(0, 0, -np.pi / 2)),
    )


# --------------------------------------------------------------- render materials
def render_material(cache: dict, rgba) -> sapien.render.RenderMaterial:
    """One ``RenderMaterial`` per colour in ``cache`` (a dict the caller keeps for one scene build): each one costs
    ~30 ms without a renderer, and a scene's many objects share a few colours. Per build, never across builds
    (a material belongs to the render engine it was made in)."""
    key = tuple(round(float(c), 6) for c in rgba)
    mat = cache.get(key)
    if mat is None:
        mat = cache[key] = sapien.render.RenderMaterial(base_color=list(key))
    return mat


# ------------------------------------------------------------------- robot uids
def _normalise_uids(robot_uids: Any) -> Any:
    """Lists (e.g. from JSON/TOML env_kwargs) become tuples, the form ManiSkill's _load_agent expects."""
    if isinstance(robot_uids, list):
        return tuple(_normalise_uids(u) for u in robot_uids)
    if isinstance(robot_uids, tuple) and len(robot_uids) == 1:
        return robot_uids[0]  # BaseEnv unwraps one-element tuples the same way
    return robot_uids


def check_robot_uids(task: str, robot_uids: Any, supported: list) -> Any:
    """Return ``robot_uids`` normalised (lists -> tuples), or raise a ValueError naming the valid ones.

    ManiSkill only warns about a robot outside ``SUPPORTED_ROBOTS`` and then fails later with an
    AttributeError deep in scene loading; the tasks' scenes, observations and rewards are written for
    their robots only, so anything else is refused here, before any scene is built.
    """
    uids = _normalise_uids(robot_uids)
    if uids not in supported:
        raise ValueError(
            f"{task}: unsupported robot_uids {robot_uids!r}; supported: {', '.join(repr(s) for s in supported)}"
        )
    return uids


# ------------------------------------------------------- reconfiguration of batched envs
def check_reconfiguration(task: str, num_envs: Any, reconfiguration_freq: Any) -> None:
    """ValueError for ``reconfiguration_freq > 0`` with ``num_envs > 1`` (ManiSkill's GPU sim): a reconfiguration
    rebuilds every sub-scene of the one PhysX GPU scene on the host, and this project's tasks redraw layouts and
    objects per sub-scene at build time; a batch keeps its per-sub-scene draw instead (``reconfiguration_freq=0``,
    the default there), or uses the torch room-coverage simulator, which redraws layouts per env."""
    if reconfiguration_freq is None or isinstance(num_envs, bool) or not isinstance(num_envs, int):
        return
    if num_envs > 1 and reconfiguration_freq > 0:
        raise ValueError(f"{task}: reconfiguration_freq={reconfiguration_freq!r} with num_envs={num_envs} (the GPU "
                         f"sim) is not supported: a batch draws its layouts and objects once per sub-scene; pass "
                         f"reconfiguration_freq=0 (the default for a batch), or sim_backend='torch' for room "
                         f"coverage with new layouts per episode")


# --------------------------------------------------------------- action hook
# ManiSkill's own check, BaseAgent.set_action, cannot serve as the hook: it tests NaN only (inf passes),
# only on the CPU sim, never the shape (a wrong shape fails inside a controller, or is silently
# broadcast), and a MultiAgent dict with a missing key ends in a KeyError. Discrete actions (the rover)
# are not checked at all. So both families call check_action from their _step_action override, the one
# place every action passes (env.step and every wrapper) before ManiSkill converts it.


def check_action(env: Any, action: Any) -> None:
    """Raise a ValueError for an action the env cannot take; return None otherwise.

    ``env`` is the ManiSkill ``BaseEnv`` (its ``_orig_single_action_space`` and ``num_envs`` define
    what is valid). Valid: ``None`` (no control); for a Box space, shape ``S`` or ``(num_envs, *S)``,
    finite (out-of-bounds values are clipped by ManiSkill, as documented for ``BaseEnv.step``); for a
    Discrete space, shape ``()`` or ``(num_envs,)``, integer values in range; for a Dict space (one
    entry per robot), a dict with exactly its keys, each entry valid. ``{"control_mode": m, "action": a}``
    (ManiSkill's mode switch) checks ``a`` against the current space when ``m`` is the current mode, and
    only for finite values otherwise. Numpy arrays, CPU/CUDA tensors and Python numbers are accepted;
    values are only checked for host (CPU) data.
    """
    if action is None:
        return
    task = type(env).__name__
    space = env._orig_single_action_space
    num_envs = int(env.num_envs)
    if isinstance(action, dict) and "control_mode" in action and "action" in action:
        if action["control_mode"] != env.control_mode:
            _check_finite(f"{task} action", action["action"])
            return
        action = action["action"]
    if isinstance(space, spaces.Dict):
        if not isinstance(action, dict):
            raise ValueError(
                f"{task} takes a dict action {{robot uid: array}} with entries "
                f"{ {k: _describe(s) for k, s in space.items()} }, got {type(action).__name__}; wrap the env "
                "in mani_skill.utils.wrappers.FlattenActionSpaceWrapper to pass one flat array"
            )
        if set(action) != set(space.keys()):
            raise ValueError(f"{task} action keys {sorted(action)} != robot uids {sorted(space.keys())}")
        for uid, sub in space.items():
            check_array_action(f"{task} action for {uid!r}", action[uid], sub, num_envs)
        return
    if isinstance(action, dict):
        raise ValueError(f"{task} takes an array action for {_describe(space)}, got a dict with keys {sorted(action)}")
    check_array_action(f"{task} action", action, space, num_envs)


def _check_finite(name: str, value: Any) -> None:
    leaves = value.values() if isinstance(value, dict) else [value]
    for leaf in leaves:
        a = _as_tensor(leaf)
        if host_reads_free(a.device) and a.is_floating_point() and not bool(torch.isfinite(a).all()):
            raise ValueError(f"{name} contains NaN or inf: {value!r}")
