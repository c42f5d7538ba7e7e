"""ManiSkill tasks of cvm-bench, registered lazily.

``import cvm_bench`` (which imports this package) registers every task id with gymnasium
under a small entry point that imports the task modules only when an env is made, so
importing the package (and ``cvm_bench.coverage``, and ``cvm-bench --help``) does not pull
in SAPIEN or ManiSkill. The first ``gym.make`` of a CVM id imports every task module; their
``@register_env`` decorators then register the ids with ManiSkill (and with gymnasium, where the
lazy specs are put back: :func:`restore_lazy_specs`). The lazy entry point chooses the backend:
``gym.make(id, sim_backend="torch")`` builds the batched torch simulator of :mod:`cvm_bench.sim`
(room coverage; no SAPIEN import), anything else the ManiSkill env; :func:`time_limit` gives
either its batched time limit. So the first env and every later one are built the same way.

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
SIM_BACKENDS = ("auto", "cpu", "physx_cpu", "gpu", "cuda", "physx_cuda", "torch")
"""The ``sim_backend`` values ``gym.make`` takes for a CVM id (ManiSkill's names, and the torch simulator)."""
TASK_MODULES: tuple[str, ...] = tuple(dict.fromkeys(m for m, _ in LAZY_TASKS.values()))

# A task module imported directly (before any gym.make) re-registers its ids over the lazy
# specs; that replacement is the intended hand-over, not a user error.
warnings.filterwarnings("ignore", message=r".*Overriding environment CVM-")


def load_task_modules() -> None:
    """Import every task module (registers the ids with ManiSkill). Idempotent.

    ManiSkill's ``register_env`` also registers each id with gymnasium; the lazy specs are put back after
    the import (:func:`restore_lazy_specs`), so ``gym.make`` keeps choosing the backend.
    """
    from gymnasium.envs.registration import registry

    for uid in LAZY_TASKS:  # ManiSkill's registrations then replace nothing (no override warnings)
        if uid in registry and getattr(registry[uid].entry_point, "func", None) is _make_lazy:
            registry.pop(uid)
    try:
        for name in TASK_MODULES:
            importlib.import_module(name)
    finally:
        restore_lazy_specs()  # the ids stay makeable (and an import error repeatable)


def restore_lazy_specs(ids=None) -> None:
    """Register ``ids`` (default: every CVM id) with gymnasium under the lazy entry point again, over the
    spec a task module's ``@register_env`` put there: ``gym.make(id, sim_backend="torch")`` then builds the
    torch simulator however the modules were imported. Task modules call it after their registrations."""
    _register_lazy(force=True, ids=ids)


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
    """The entry point of every CVM id: ``sim_backend="torch"`` builds the batched torch simulator (no
    SAPIEN / ManiSkill import; room coverage only), anything else the ManiSkill env."""
    backend = kwargs.get("sim_backend", "auto")
    if not isinstance(backend, str) or backend.split(":")[0] not in SIM_BACKENDS:
        raise ValueError(f"{env_id}: unknown sim_backend {backend!r}; valid: {', '.join(SIM_BACKENDS)} "
                         "(ManiSkill's, 'cuda:K' for a device, and 'torch': the batched torch simulator of room coverage)")
    if backend == "torch":
        from cvm_bench.sim import make_env

        return make_env(env_id, **kwargs)
    load_task_modules()
    from mani_skill.utils.registration import make

    return make(env_id, **kwargs)


def time_limit(env, max_episode_steps: int):
    """The time-limit wrapper of every CVM id (``gym.make`` applies it right after its own ``TimeLimit``).

    Takes the horizon from gymnasium's ``TimeLimit`` (``gym.make(..., max_episode_steps=...)`` sets it there)
    and removes that wrapper, which is not batched; then ManiSkill's batched ``TimeLimitWrapper`` for a
    ManiSkill env, or the torch simulator's own per-env limit (it truncates each env in its ``step``).
    """
    import gymnasium as gym

    outer, cur = None, env
    while isinstance(cur, gym.Wrapper):
        if isinstance(cur, gym.wrappers.TimeLimit):
            max_episode_steps = cur._max_episode_steps
            if outer is None:
                env = cur.env
            else:
                outer.env = cur.env
            break
        outer, cur = cur, cur.env
    base = env.unwrapped
    if getattr(base, "sim_backend", None) == "torch":
        base.set_max_episode_steps(max_episode_steps)
        return env
    from mani_skill.utils.registration import TimeLimitWrapper

    return TimeLimitWrapper(env, max_episode_steps)


def _make_vec_lazy(env_id: str, **kwargs: Any):
    load_task_modules()
    from mani_skill.utils.registration import make_vec

    return make_vec(env_id, **kwargs)


def _register_lazy(force: bool = False, ids=None) -> None:
    """Register every id of ``LAZY_TASKS`` with gymnasium, as ManiSkill's ``register_env`` would, with the
    backend-choosing entry point and time limit (:func:`_make_lazy`, :func:`time_limit`)."""
    import gymnasium as gym
    from gymnasium.envs.registration import WrapperSpec

    for uid, (_, steps) in LAZY_TASKS.items():
        if ids is not None and uid not in ids:
            continue
        spec = gym.registry.get(uid)
        if spec is not None and (not force or getattr(spec.entry_point, "func", None) is _make_lazy):
            continue
        gym.registry.pop(uid, None)
        gym.register(
            uid, entry_point=partial(_make_lazy, env_id=uid), vector_entry_point=partial(_make_vec_lazy, env_id=uid),
            max_episode_steps=steps, disable_env_checker=True, kwargs={},
            additional_wrappers=[WrapperSpec("CVMTimeLimit", entry_point="cvm_bench.tasks:time_limit",
                                             kwargs=dict(max_episode_steps=steps))],
        )


def __getattr__(name: str):
    # ``TASK_IDS``: the registry's list, kept for older callers
    if name == "TASK_IDS":
        return task_ids()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_register_lazy()
