"""Per-task facts are class attributes (cvm_bench.tasks.facts), read from the class everywhere; no side tables."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from cvm_bench.tasks import LAZY_TASKS, cvm_task_ids, task_fact, task_facts
from cvm_bench.tasks.facts import FACT_NAMES, TaskFacts, static_facts
from cvm_bench.tasks.room_task import ROOM_TIERS

PACKAGE = Path(__file__).resolve().parents[2] / "cvm_bench"
TASKS = cvm_task_ids()


def test_static_facts_equal_the_classes():
    """What import time reads from source (LAZY_TASKS' horizons) is what the classes say."""
    assert len(static_facts()) == len(TASKS) == len(set(TASKS)) == 6
    for uid, static in zip(TASKS, static_facts()):
        cls = task_facts(uid)
        assert cls.UID == uid
        assert dict(static) == {k: getattr(cls, k, getattr(TaskFacts, k)) for k in FACT_NAMES}, uid
        assert LAZY_TASKS[uid] == (cls.MANISKILL_MODULE, cls.MAX_EPISODE_STEPS)


def test_facts_classes_are_the_task_classes_bases():
    """Both backends' task classes inherit their id's facts class, so a fact has one home."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cvm_bench.sim import TORCH_TASK_IDS, task_class
    from cvm_bench.tasks import load_task_modules

    load_task_modules()
    for uid in TASKS:
        spec = REGISTERED_ENVS[uid]
        assert issubclass(spec.cls, task_facts(uid)) and spec.max_episode_steps == task_fact(uid, "MAX_EPISODE_STEPS")
    for uid in TORCH_TASK_IDS:
        assert task_facts(uid) is ROOM_TIERS[uid] and issubclass(task_class(uid), ROOM_TIERS[uid])
    # another ManiSkill task: its registered class, the defaults for what it does not say
    assert task_facts("PushCube-v1") is REGISTERED_ENVS["PushCube-v1"].cls
    assert task_fact("PushCube-v1", "PRESET") == "maniskill" and task_fact("no-such-task", "SOLVER") == ""


@pytest.mark.parametrize("task", TASKS)
def test_every_reader_follows_the_class(task, monkeypatch):
    """Change a fact on the class and every reader sees it: none keeps a copy."""
    from cvm_bench.agents.config import TrainConfig, preset_for_task
    from cvm_bench.offline.data import OfflineData
    from cvm_bench.offline.datasets import default_episodes
    from cvm_bench.suites.leaderboard import short_task, task_sort_key
    from cvm_bench.tasks.solutions import get_solver

    cls = task_facts(task)
    assert preset_for_task(task) == cls.PRESET == TrainConfig.for_task(task).preset
    assert default_episodes(task) == cls.DATASET_EPISODES and short_task(task) == cls.LEADERBOARD_COLUMN
    fn, kwargs = get_solver(task)
    assert f"{fn.__module__}:{fn.__name__}" == cls.SOLVER and kwargs == dict(cls.SOLVER_KWARGS)
    assert sorted(TASKS, key=task_sort_key) == list(TASKS)  # the paper's column order

    other = "maniskill" if cls.PRESET == "habitat" else "habitat"
    monkeypatch.setattr(cls, "PRESET", other)
    monkeypatch.setattr(cls, "DATASET_EPISODES", 7)
    monkeypatch.setattr(cls, "LEADERBOARD_COLUMN", "Renamed")
    monkeypatch.setattr(cls, "SOLVER", "cvm_bench.tasks.facts:load_facts_class")
    monkeypatch.setattr(cls, "SOLVER_KWARGS", {"x": 1})
    monkeypatch.setattr(cls, "domain", "elsewhere")
    assert preset_for_task(task) == other and TrainConfig.for_task(task).preset == other
    assert default_episodes(task) == 7 and short_task(task) == "Renamed"
    assert get_solver(task)[0].__name__ == "load_facts_class" and get_solver(task)[1] == {"x": 1}
    data = OfflineData(frames={"state": torch.zeros(3, 2)}, obs_index=torch.zeros(2, dtype=torch.long),
                       actions=torch.zeros(2, 1), rewards=torch.zeros(2), terminated=torch.zeros(2, dtype=torch.bool),
                       truncated=torch.zeros(2, dtype=torch.bool), success=torch.zeros(2, dtype=torch.bool),
                       traj_id=torch.zeros(2, dtype=torch.long), lengths=torch.tensor([2]),
                       starts=torch.tensor([0]), card={"task": task}, env_info={}, discrete=False)
    assert data.spec(1).domain == "elsewhere"


# --------------------------------------------------------------------------- no side tables
def _docstring_nodes(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            for a, b in zip(body, body[1:] + [None]):
                # a module's / class's / function's docstring, and the attribute docstring after an assignment
                if isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(a, (ast.Assign, ast.AnnAssign)):
                    out.add(id(b.value))
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _allowed_nodes(tree: ast.AST) -> set[int]:
    """A task id's one home: the ``UID`` of its facts class; argparse help texts (examples for users) and
    ``__all__`` (class names) are no facts."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            out.update(id(c) for c in ast.walk(node.value))
        if isinstance(node, ast.ClassDef):
            for stmt in node.body:
                if isinstance(stmt, ast.Assign) and any(
                        isinstance(t, ast.Name) and t.id == "UID" or isinstance(t, ast.Tuple) and any(
                            isinstance(e, ast.Name) and e.id == "UID" for e in t.elts) for t in stmt.targets):
                    out.update(id(c) for c in ast.walk(stmt.value))
        if isinstance(node, ast.keyword) and node.arg == "help":
            out.update(id(c) for c in ast.walk(node.value))
    return out


def test_no_per_task_table_outside_the_task_classes():
    """No module (the torch simulator's aside) names a task id or matches on a task's name: the facts are the
    classes' (a reader asks task_fact). A per-task dict, list or substring test fails here."""
    needles = (*TASKS, "RoomCoverage", "Grasp-v1", "Handover-v1")
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if "sim" in path.relative_to(PACKAGE).parts[:1]:
            continue  # the torch simulator's own list of the ids it runs (cvm_bench.sim.TORCH_TASK_IDS)
        tree = ast.parse(path.read_text(), str(path))
        skip = _docstring_nodes(tree) | _allowed_nodes(tree)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip
                    and any(n in node.value for n in needles)):
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: {node.value[:60]!r}")
    assert not found, "per-task facts outside the task classes:\n" + "\n".join(found)


def test_the_table_check_can_fail(tmp_path):
    """The check above finds a planted table and substring test (it is not vacuous)."""
    src = 'EPISODES = {"CVM-Grasp-v1": 100}\ndef f(task):\n    """CVM-Grasp-v1 in a docstring is fine."""\n' \
          '    return "RoomCoverage" in task\nclass F:\n    UID = "CVM-Grasp-v1"\n'
    tree = ast.parse(src)
    skip = _docstring_nodes(tree) | _allowed_nodes(tree)
    hits = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in skip and ("CVM-Grasp-v1" in n.value or "RoomCoverage" in n.value)]
    assert sorted(hits) == [1, 4]
