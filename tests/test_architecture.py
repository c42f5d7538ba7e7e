"""The layout's promises (docs/architecture.md): one-way imports, docs that match the tree."""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "cvm_bench"


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Every cvm_bench module ``path`` imports, at module level or inside functions."""
    pkg_parts = path.relative_to(ROOT).with_suffix("").parts
    pkg_parts = pkg_parts[:-1]  # the package the file lives in
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(pkg_parts[: len(pkg_parts) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        found.update(n for n in names if n in modules)
    return found


@functools.cache
def _graph() -> dict[str, frozenset[str]]:
    """Module -> the cvm_bench modules it imports (parsed once per session: every file of the package)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        deps = _imports(path, modules) - {name}
        # a package and its own submodules import each other by Python's semantics: not a cycle
        graph[name] = frozenset(d for d in deps if not d.startswith(name + ".") and not name.startswith(d + "."))
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            advanced = False
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    advanced = True
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_has_no_cycle():
    assert _cycles(_graph()) == []


def test_plug_ins_do_not_depend_on_the_trainers():
    graph = _graph()
    for name, deps in graph.items():
        if name.startswith("cvm_bench.agents.intrinsic"):
            bad = {d for d in deps if d.startswith(("cvm_bench.agents.ppo", "cvm_bench.agents.evaluation",
                                                    "cvm_bench.training", "cvm_bench.offline"))}
            assert not bad, f"{name} imports {bad}"
        if name.startswith("cvm_bench.coverage"):
            assert not any(d.startswith(("cvm_bench.tasks", "cvm_bench.agents")) for d in deps), (name, deps)


# --- the package table of docs/architecture.md ("Dependencies go one way") ------------------------
def _package(module: str) -> str:
    """``cvm_bench.agents.ppo`` -> ``agents``; the package's own ``__init__`` -> ``cvm_bench``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "cvm_bench"


def _allowed_imports(text: str) -> dict[str, set[str]]:
    """The ``package  may import`` table of the doc's dependency section: package -> the packages it may import."""
    section = text.split("## Dependencies go one way", 1)[1].split("\n## ", 1)[0]
    lines = iter(section.splitlines())
    for line in lines:
        if re.match(r"^    package +may import\s*$", line):
            break
    else:
        raise AssertionError("docs/architecture.md: no 'package  may import' table under 'Dependencies go one way'")
    table = {}
    for line in lines:
        if not line.startswith("    ") or not line.strip():
            break
        name, *deps = line.split()
        table[name] = set() if deps == ["-"] else set(deps)
    return table


def _package_edges(graph: dict[str, frozenset[str]]) -> dict[str, dict[str, set[str]]]:
    """package -> {imported package: the importing modules}, between different packages."""
    edges: dict[str, dict[str, set[str]]] = {}
    for name, deps in graph.items():
        for d in deps:
            a, b = _package(name), _package(d)
            if a != b and b != "cvm_bench":
                edges.setdefault(a, {}).setdefault(b, set()).add(name)
    return edges


def _forbidden(table: dict[str, set[str]], edges: dict[str, dict[str, set[str]]]) -> list[str]:
    return [f"{a} -> {b} ({', '.join(sorted(mods))})" for a, targets in sorted(edges.items())
            for b, mods in sorted(targets.items()) if b not in table.get(a, set())]


def test_imports_follow_the_package_table_of_the_docs():
    table = _allowed_imports((ROOT / "docs" / "architecture.md").read_text())
    packages = {_package(m) for m in _modules()} - {"cvm_bench"}
    assert packages <= set(table), f"packages missing from the docs' dependency table: {sorted(packages - set(table))}"
    assert not set().union(*table.values()) - packages - {"commands"}, "the table names packages that do not exist"
    bad = _forbidden(table, _package_edges(_graph()))
    assert not bad, "imports the dependency table of docs/architecture.md does not allow: " + "; ".join(bad)
    # the promises the table makes, spelled out (a table edited to allow them fails here)
    assert not table["agents"] & {"offline", "training", "suites", "commands"}
    assert [p for p, deps in table.items() if "commands" in deps] == ["__main__"]
    assert not table["metrics"] and not table["io"] and not table["seeding"] and not table["process"]


def test_the_package_table_check_finds_a_planted_import():
    table = {"agents": {"io"}, "offline": {"agents"}}
    edges = _package_edges({"cvm_bench.agents.rundir": frozenset({"cvm_bench.offline.train", "cvm_bench.io"}),
                            "cvm_bench.offline.train": frozenset({"cvm_bench.agents.types"})})
    assert _forbidden(table, edges) == ["agents -> offline (cvm_bench.agents.rundir)"]


# --- modules that import neither SAPIEN nor ManiSkill --------------------------------------------
SIMULATOR = ("sapien", "mani_skill")
NO_SIMULATOR = ("cvm_bench.coverage", "cvm_bench.sim", "cvm_bench.metrics", "cvm_bench.io", "cvm_bench.seeding",
                "cvm_bench.process", "cvm_bench.agents.types", "cvm_bench.agents.config", "cvm_bench.agents.vec_base",
                "cvm_bench.tasks.room_task", "cvm_bench.tasks.rover_spec", "cvm_bench.tasks.actions")


def _import_time_imports(source: str, pkg_parts: tuple[str, ...] = ()) -> tuple[set[str], set[str]]:
    """(cvm_bench modules, other top-level packages) that importing a module (its ``source``, in package
    ``pkg_parts``) imports: its statements outside functions and ``if TYPE_CHECKING:`` blocks (a lazy
    import in a function runs only when it is called)."""
    modules = _modules()
    inner: set[str] = set()
    outer: set[str] = set()

    def visit(stmts):
        for node in stmts:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                visit(node.orelse)
                continue
            if isinstance(node, ast.Import):
                for a in node.names:
                    (inner if a.name in modules else outer).add(a.name if a.name in modules else a.name.split(".")[0])
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(pkg_parts[: len(pkg_parts) - node.level + 1]) if node.level else ""
                mod = ".".join(x for x in (base, node.module or "") if x)
                if mod.split(".")[0] == "cvm_bench":
                    inner.update(n for n in [mod] + [f"{mod}.{a.name}" for a in node.names] if n in modules)
                else:
                    outer.add(mod.split(".")[0])
            for field in ("body", "orelse", "finalbody", "handlers"):
                visit(getattr(node, field, []) or [])

    visit(ast.parse(source).body)
    return inner, outer


def _simulator_imports(module: str) -> list[str]:
    """The import chains from ``module`` to SAPIEN or ManiSkill at import time (parent packages' ``__init__`` included)."""
    modules = _modules()
    seen, chains, todo = set(), [], [(module, [module])]
    while todo:
        name, chain = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        path = modules[name]
        inner, outer = _import_time_imports(path.read_text(), path.relative_to(ROOT).with_suffix("").parts[:-1])
        chains += [" -> ".join([*chain, ext]) for ext in sorted(outer & set(SIMULATOR))]
        todo += [(m, [*chain, m]) for m in sorted(inner | set(parents)) if m in modules and m not in seen]
    return chains


def test_simulator_free_modules_never_import_sapien_or_maniskill():
    targets = [m for m in _modules() if m.startswith(NO_SIMULATOR)]
    assert len(targets) > 20, targets
    bad = [c for m in sorted(targets) for c in _simulator_imports(m)]
    assert not bad, "import chains to the simulator: " + "; ".join(bad)


def test_the_simulator_check_finds_a_planted_import():
    source = ("import os\nif TYPE_CHECKING:\n    import sapien\ndef f():\n    import mani_skill\n"
              "try:\n    from mani_skill.utils import x\nexcept ImportError:\n    import torch\n"
              "from . import metrics\n")
    inner, outer = _import_time_imports(source, ("cvm_bench", "agents"))
    assert outer == {"os", "mani_skill", "torch"} and inner == {"cvm_bench.agents"}
    inner, _ = _import_time_imports("from .. import metrics", ("cvm_bench", "agents"))
    assert inner == {"cvm_bench", "cvm_bench.metrics"}


def _layout_paths(text: str) -> list[str]:
    """Paths named in the indented layout block of a markdown file (``dir/`` or ``name.py``)."""
    block = text.split("## Layout", 1)[1]
    paths, stack = [], []
    for line in block.splitlines():
        if line.startswith("## "):
            break
        m = re.match(r"^(    +)(\S+)", line)
        if not m:
            continue
        depth = (len(m.group(1)) - 4) // 2
        names = [w for w in re.split(r"\s+", line.strip().split("  ")[0]) if re.fullmatch(r"[\w.*]+/?", w)]
        if not names:
            continue
        stack = stack[:depth]
        for n in names:
            if "*" not in n:
                paths.append("/".join([*stack, n]).rstrip("/"))
        if names[0].endswith("/"):
            stack.append(names[0].rstrip("/"))
    return paths


def test_architecture_layout_matches_the_tree():
    paths = _layout_paths((ROOT / "docs" / "architecture.md").read_text())
    assert len(paths) > 40, paths
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert not missing, f"docs/architecture.md names paths that do not exist: {missing}"
    named = set(paths)
    modules = [p.relative_to(ROOT).as_posix() for p in PKG.rglob("*.py")
               if p.name not in ("__init__.py", "__main__.py") and "solutions" not in p.parts]
    unnamed = [m for m in modules if m not in named]
    assert not unnamed, f"modules missing from docs/architecture.md's layout: {unnamed}"


# The team's own design notes live outside the repository; users never have them. Built from
# parts so that this guard does not itself name the path it forbids.
_OUTSIDE = ("/".join(("..", "shared")), "/".join(("shared", "DESIGN.md")))


def test_docs_do_not_point_outside_the_project():
    for p in [ROOT / "README.md", *ROOT.glob("docs/*.md"), *PKG.rglob("*.py")]:
        text = p.read_text()
        assert not any(s in text for s in _OUTSIDE), p
