"""Scripted / motion-planned solvers: proof that every task is solvable.

A solver is a function ``solve_episode(env, seed) -> dict`` that resets ``env``
(the ``gym.make``'d env, ``num_envs=1``, CPU sim) with ``seed``, drives it to the
end of the episode and returns at least ``{"success": bool}`` (room coverage also
returns ``"coverage"``: final coverage fraction). A task names its solver as a fact,
``SOLVER = "module:function"`` and ``SOLVER_KWARGS`` (the ``gym.make`` kwargs the solver
needs, e.g. its control mode; :mod:`cvm_bench.tasks.facts`). A task whose class cannot
say (someone else's) registers one with ``@register_solver(task_id, **env_kwargs)``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

SOLVERS: dict[str, tuple[Callable[[Any, int], dict], dict[str, Any]]] = {}
"""Solvers registered with :func:`register_solver` (tasks whose class names none)."""


def register_solver(task_id: str, **env_kwargs: Any):
    """Register the decorated function as the solver of ``task_id`` (one without a ``SOLVER`` fact)."""
    def deco(fn):
        SOLVERS[task_id] = (fn, dict(env_kwargs))
        return fn

    return deco


def get_solver(task_id: str) -> tuple[Callable[[Any, int], dict], dict[str, Any]]:
    """(solve_episode, env_kwargs) for ``task_id``: its class's ``SOLVER`` fact, else a registered one;
    ValueError listing the solvable tasks otherwise."""
    from cvm_bench.tasks import cvm_task_ids, task_fact

    if task_id in SOLVERS:
        return SOLVERS[task_id]
    ref = task_fact(task_id, "SOLVER")
    if not ref:
        solvable = [t for t in cvm_task_ids() if task_fact(t, "SOLVER")] + sorted(SOLVERS)
        raise ValueError(f"no solver for task {task_id!r}; tasks with a solver: {', '.join(solvable)}")
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name), dict(task_fact(task_id, "SOLVER_KWARGS"))
