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

ManiSkill's registry is the truth about which tasks exist: ``task_ids()`` reads it. A task's facts
(horizon, domain, solver, preset, dataset size, leaderboard column: :mod:`cvm_bench.tasks.facts`) are
class attributes; :func:`task_facts` gives the class that holds them, for a cvm-bench id its SAPIEN-free
facts class (the torch simulator's tasks need no ManiSkill), for any other ManiSkill's registered class.
``LAZY_TASKS`` (id -> module, horizon), needed to register before the modules are imported, is read
from the facts classes' source (:func:`cvm_bench.tasks.facts.static_facts`); ``tests/test_foundation.py``
holds it equal to the registry.

A new task: a module with an ``@register_env`` class that inherits its facts class, plus that class's
line in :data:`cvm_bench.tasks.facts.FACT_CLASSES`.
"""

from __future__ import annotations

import importlib
import warnings
from functools import partial
from typing import Any

from cvm_bench.tasks.facts import FACT_CLASSES, TaskFacts, load_facts_class, static_facts

LAZY_TASKS: dict[str, tuple[str, int]] = {f["UID"]: (f["MANISKILL_MODULE"], f["MAX_EPISODE_STEPS"])
                                          for f in static_facts()}
"""id -> (module that registers it, its horizon), from the facts classes (no import of their modules)."""
_FACTS_OF: dict[str, str] = {f["UID"]: ref for f, ref in zip(static_facts(), FACT_CLASSES)}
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


def cvm_task_ids() -> tuple[str, ...]:
    """The cvm-bench task ids in the paper's column order (Table 2), read without importing any task module."""
    return tuple(LAZY_TASKS)


def task_facts(task_id: str) -> type | None:
    """The class holding ``task_id``'s facts (:class:`cvm_bench.tasks.facts.TaskFacts` names them).

    A cvm-bench id: its SAPIEN-free facts class (imports no ManiSkill; the room tiers' import torch), which
    both backends' task classes inherit. Any other id: ManiSkill's registered class (imports ManiSkill), or
    None where ManiSkill is missing or does not know the id.
    """
    if task_id in _FACTS_OF:
        return load_facts_class(_FACTS_OF[task_id])
    try:
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's own tasks)
        from mani_skill.utils.registration import REGISTERED_ENVS
    except ImportError:  # a torch-only machine: no ManiSkill task has facts there
        return None
    spec = REGISTERED_ENVS.get(task_id)
    return None if spec is None else spec.cls


def task_fact(task_id: str, name: str) -> Any:
    """Fact ``name`` of ``task_id`` (:func:`task_facts`), :class:`TaskFacts`' default where the class has none
    (a ManiSkill built-in) or the id is unknown."""
    default = getattr(TaskFacts, name)  # AttributeError for a name that is no fact
    return getattr(task_facts(task_id), name, default)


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
