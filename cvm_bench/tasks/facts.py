"""Per-task facts as class attributes, readable without SAPIEN, ManiSkill or torch.

Every fact the rest of the project needs about a task (its horizon, domain, solver, default
preset, dataset size, leaderboard column) is a class attribute of the task. :class:`TaskFacts`
names them and gives each its default (what a task without it, e.g. a ManiSkill built-in, gets).
The manipulation tasks' facts live here, on small classes their ManiSkill classes inherit
(``class GraspEnv(GraspFacts, BimanualPepperEnv)``); the room-coverage tiers carry theirs on
:mod:`cvm_bench.tasks.room_task`'s tier classes, which both backends inherit.

``FACT_CLASSES`` lists where each cvm-bench task's facts class is, in the paper's column order
(Table 2). ``import cvm_bench`` must register the ids with their horizons before anything heavy is
imported (room_task imports torch), so :func:`static_facts` reads those classes' literal attributes
from their modules' source without running them; ``tests/tasks/test_facts.py`` holds what it reads
equal to the imported classes. Everything else reads the classes themselves
(:func:`cvm_bench.tasks.task_facts`).
"""

from __future__ import annotations

import ast
import importlib.util
from functools import cache
from types import MappingProxyType
from typing import Any

__all__ = ["FACT_CLASSES", "FACT_NAMES", "GraspFacts", "HandoverFacts", "TargetedHandoverFacts", "TaskFacts",
           "load_facts_class", "static_facts"]


class TaskFacts:
    """The facts of a task and their defaults. A task class sets the ones that differ."""

    UID: str = ""
    """The task id registered with gymnasium / ManiSkill."""
    MANISKILL_MODULE: str = ""
    """The module whose ``@register_env`` registers the id with ManiSkill (the first ``gym.make`` imports it)."""
    MAX_EPISODE_STEPS: int = 0
    """The registered horizon (control steps)."""
    domain: str = "manipulation"
    """Task family (``navigation`` or ``manipulation``), read into ``EnvSpec.domain``."""
    PRESET: str = "maniskill"
    """The ``TrainConfig`` preset of ``preset="auto"`` (:data:`cvm_bench.agents.config.PRESETS`)."""
    DATASET_EPISODES: int = 100
    """Episodes of the offline dataset ``collect`` writes by default (the paper's Tables 6/7)."""
    LEADERBOARD_COLUMN: str = ""
    """The leaderboard's column name (empty: the task id)."""
    SOLVER: str = ""
    """The scripted solver, ``"module:function"`` (``cvm_bench.tasks.solutions``); empty: none."""
    SOLVER_KWARGS: MappingProxyType = MappingProxyType({})
    """The ``gym.make`` kwargs the solver needs (e.g. its control mode)."""
    SCENE_VERSION: int = 1
    """Raised whenever the task's scene changes its physics (objects, collision shapes): a dataset records the
    version it was collected on, and an offline run refuses one of another version (its demos were played in
    another scene)."""
    SOLVER_VERSION: int = 1
    """Raised whenever the scripted solver's demos change (its waypoints, grasps, retries): a dataset records the
    version that played it, and the cache (``dataset = "auto"``) keeps each version's demos in their own folder,
    so a suite never trains on an older solver's cached demos. A dataset of another version still loads (its
    demos are of the same task and scene)."""


FACT_NAMES: tuple[str, ...] = tuple(k for k in vars(TaskFacts) if not k.startswith("_"))
"""Every fact's name."""


class GraspFacts(TaskFacts):
    UID, MANISKILL_MODULE, MAX_EPISODE_STEPS = "CVM-Grasp-v1", "cvm_bench.tasks.grasp", 100
    LEADERBOARD_COLUMN = "Grasp"
    DATASET_EPISODES = 100
    SOLVER, SOLVER_KWARGS = "cvm_bench.tasks.solutions.manipulation:solve_grasp", {"control_mode": "pd_joint_pos"}


class HandoverFacts(TaskFacts):
    UID, MANISKILL_MODULE, MAX_EPISODE_STEPS = "CVM-Handover-v1", "cvm_bench.tasks.handover", 200
    LEADERBOARD_COLUMN = "Handover"
    DATASET_EPISODES = 150
    SOLVER, SOLVER_KWARGS = "cvm_bench.tasks.solutions.manipulation:solve_handover", {"control_mode": "pd_joint_pos"}
    SOLVER_VERSION = 2  # 2: the right hand grips 5 cm from the tip, not 3.5 (86% -> 91% solved under 1% noise)


class TargetedHandoverFacts(TaskFacts):
    UID, MANISKILL_MODULE, MAX_EPISODE_STEPS = "CVM-TargetedHandover-v1", "cvm_bench.tasks.targeted_handover", 250
    LEADERBOARD_COLUMN = "Targeted Handover"
    DATASET_EPISODES = 200
    SOLVER = "cvm_bench.tasks.solutions.manipulation:solve_targeted_handover"
    SOLVER_KWARGS = {"control_mode": "pd_joint_pos"}
    SCENE_VERSION = 2  # 2: the spheres' and capsules' collision pieces cut to 32 vertices (GPU-compatible)
    SOLVER_VERSION = 2  # 2: the right hand grips 5 cm from the tip, not 3.5 (88% -> 92% solved under 1% noise)


FACT_CLASSES: tuple[str, ...] = (
    # "module:Class", in the paper's column order: the navigation tiers, then manipulation
    "cvm_bench.tasks.room_task:EasyTier",
    "cvm_bench.tasks.room_task:MediumTier",
    "cvm_bench.tasks.room_task:HardTier",
    f"{__name__}:GraspFacts",
    f"{__name__}:HandoverFacts",
    f"{__name__}:TargetedHandoverFacts",
)
"""Where each cvm-bench task's facts class is (a new task: its facts class, and its line here)."""


def load_facts_class(ref: str) -> type:
    """Import the facts class ``"module:Class"``."""
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


@cache
def _module_classes(module: str) -> dict[str, tuple[list[str], dict[str, Any]]]:
    """Class name -> (base names, literal attributes of its body) of ``module``'s top-level classes,
    read from its source (the module is not run)."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        raise ImportError(f"no Python source for {module!r}: its task facts cannot be read before import")
    with open(spec.origin, encoding="utf-8") as f:
        tree = ast.parse(f.read(), spec.origin)
    out: dict[str, tuple[list[str], dict[str, Any]]] = {}
    for node in tree.body:
        if not isinstance(node, ast.ClassDef):
            continue
        attrs: dict[str, Any] = {}
        for stmt in node.body:
            for name, value in _assignments(stmt):
                try:
                    attrs[name] = ast.literal_eval(value)
                except ValueError:  # not a literal (computed): not a fact static reading can give
                    attrs.pop(name, None)
        out[node.name] = ([b.id for b in node.bases if isinstance(b, ast.Name)], attrs)
    return out


def _assignments(stmt: ast.stmt) -> list[tuple[str, ast.expr]]:
    """(name, value) pairs a class-body statement binds: ``A = v``, ``A: T = v``, ``A, B = v, w``."""
    if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and stmt.value is not None:
        return [(stmt.target.id, stmt.value)]
    if not isinstance(stmt, ast.Assign):
        return []
    pairs = []
    for target in stmt.targets:
        if isinstance(target, ast.Name):
            pairs.append((target.id, stmt.value))
        elif (isinstance(target, ast.Tuple) and isinstance(stmt.value, ast.Tuple)
              and len(target.elts) == len(stmt.value.elts)):
            pairs += [(t.id, v) for t, v in zip(target.elts, stmt.value.elts) if isinstance(t, ast.Name)]
    return pairs


def _static_attrs(module: str, name: str) -> dict[str, Any]:
    """The literal attributes class ``name`` of ``module`` has, its bases' (same module) included."""
    classes = _module_classes(module)
    if name not in classes:
        raise ImportError(f"{module} has no top-level class {name!r}")
    bases, own = classes[name]
    merged: dict[str, Any] = {}
    for base in reversed(bases):  # the first base wins, as in the MRO of these single-line hierarchies
        if base in classes:
            merged.update(_static_attrs(module, base))
    merged.update(own)
    return merged


@cache
def static_facts() -> tuple[MappingProxyType, ...]:
    """Each task of ``FACT_CLASSES``: its facts read from source (defaults from :class:`TaskFacts`)."""
    defaults = {k: getattr(TaskFacts, k) for k in FACT_NAMES}
    out = []
    for ref in FACT_CLASSES:
        module, name = ref.split(":")
        attrs = _static_attrs(module, name)
        out.append(MappingProxyType({**defaults, **{k: attrs[k] for k in FACT_NAMES if k in attrs}}))
    return tuple(out)
