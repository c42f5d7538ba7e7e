"""ManiSkill tasks of cvm-bench, registered lazily.

``import cvm_bench`` (which imports this package) registers every task id with gymnasium
under a small entry point that imports the task modules only when an env is made, so
importing the package (and ``cvm_bench.coverage``, and ``cvm-bench --help``) does not pull
in SAPIEN or ManiSkill. The first ``gym.make`` of a CVM id imports every task module; their
``@register_env`` decorators then register the ids with ManiSkill, and with gymnasium again
with ManiSkill's own entry point (same ``max_episode_steps`` and ManiSkill time-limit
wrapper as the lazy spec, so the first env and every later one are built the same way).

ManiSkill's registry is the truth about which tasks exist: ``task_ids()`` reads it. The only
hand-kept table is ``LAZY_TASKS`` (id -> module, horizon), needed to register before the
modules are imported; ``tests/test_foundation.py`` holds it equal to the registry.

A new task: a module with an ``@register_env`` class, plus its line in ``LAZY_TASKS``.
"""

from __future__ import annotations

import importlib
import warnings
from functools import partial
from typing import Any

LAZY_TASKS: dict[str, tuple[str, int]] = {
    # id: (module that registers it, max_episode_steps of its @register_env)
    "CVM-Grasp-v1": ("cvm_bench.tasks.grasp", 100),
    "CVM-Handover-v1": ("cvm_bench.tasks.handover", 200),
    "CVM-TargetedHandover-v1": ("cvm_bench.tasks.targeted_handover", 250),
    "CVM-RoomCoverage-Easy-v1": ("cvm_bench.tasks.room_coverage", 3000),
    "CVM-RoomCoverage-Medium-v1": ("cvm_bench.tasks.room_coverage", 3000),
    "CVM-RoomCoverage-Hard-v1": ("cvm_bench.tasks.room_coverage", 3000),
}
TASK_MODULES: tuple[str, ...] = tuple(dict.fromkeys(m for m, _ in LAZY_TASKS.values()))

# A task module imported directly (before any gym.make) re-registers its ids over the lazy
# specs; that replacement is the intended hand-over, not a user error.
warnings.filterwarnings("ignore", message=r".*Overriding environment CVM-")


def load_task_modules() -> None:
    """Import every task module (registers the ids with ManiSkill and gymnasium). Idempotent."""
    from gymnasium.envs.registration import registry

    lazy = {uid: registry.pop(uid) for uid in LAZY_TASKS
            if uid in registry and getattr(registry[uid].entry_point, "func", None) is _make_lazy}
    try:
        for name in TASK_MODULES:
            importlib.import_module(name)
    except BaseException:
        for uid, spec in lazy.items():  # keep the ids makeable (and the error repeatable)
            registry.setdefault(uid, spec)
        raise


def task_ids() -> list[str]:
    """Every cvm-bench task id, read from ManiSkill's registry (imports the task modules)."""
    load_task_modules()
    from mani_skill.utils.registration import REGISTERED_ENVS

    return [uid for uid, spec in REGISTERED_ENVS.items() if spec.cls.__module__.startswith(__name__ + ".")]


def task_id_of(cls: type) -> str:
    """The registered id of task class ``cls`` (ManiSkill's registry), e.g. for episode records."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    for uid, spec in REGISTERED_ENVS.items():
        if spec.cls is cls:
            return uid
    raise ValueError(f"{cls.__name__} is not a registered ManiSkill task")


def _make_lazy(env_id: str, **kwargs: Any):
    load_task_modules()
    from mani_skill.utils.registration import make

    return make(env_id, **kwargs)


def _make_vec_lazy(env_id: str, **kwargs: Any):
    load_task_modules()
    from mani_skill.utils.registration import make_vec

    return make_vec(env_id, **kwargs)


def _register_lazy() -> None:
    """Register every id of ``LAZY_TASKS`` with gymnasium as ManiSkill's ``register_env`` would."""
    import gymnasium as gym
    from gymnasium.envs.registration import WrapperSpec

    for uid, (_, steps) in LAZY_TASKS.items():
        if uid in gym.registry:  # the task module is imported already
            continue
        gym.register(
            uid, entry_point=partial(_make_lazy, env_id=uid), vector_entry_point=partial(_make_vec_lazy, env_id=uid),
            max_episode_steps=steps, disable_env_checker=True, kwargs={},
            additional_wrappers=[WrapperSpec("MSTimeLimit", entry_point="mani_skill.utils.registration:TimeLimitWrapper",
                                             kwargs=dict(max_episode_steps=steps))],
        )


def __getattr__(name: str):
    # ``TASK_IDS``: the registry's list, kept for older callers
    if name == "TASK_IDS":
        return task_ids()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_register_lazy()
