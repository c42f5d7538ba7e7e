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
            bad = {d for d in deps if d in ("cvm_bench.agents.ppo", "cvm_bench.agents.rundir",
                                            "cvm_bench.agents.evaluation", "cvm_bench.offline.train")}
            assert not bad, f"{name} imports {bad}"
        if name.startswith("cvm_bench.coverage"):
            assert not any(d.startswith(("cvm_bench.tasks", "cvm_bench.agents")) for d in deps), (name, deps)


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
