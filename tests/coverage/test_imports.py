"""The coverage package's import graph is one-way, and importing it does not start a simulator."""

import ast
import subprocess
import sys
from pathlib import Path

import cvm_bench.coverage

PKG = Path(cvm_bench.coverage.__file__).parent


def imported_modules(path: Path) -> set[str]:
    """Sibling modules of cvm_bench.coverage that ``path`` imports anywhere (function-local imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "cvm_bench.coverage":
                out |= {a.name for a in node.names if (PKG / f"{a.name}.py").exists()}
            elif node.module.startswith("cvm_bench.coverage."):
                out.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[2] for a in node.names if a.name.startswith("cvm_bench.coverage.")}
    return out


def test_the_coverage_import_graph_has_no_cycle():
    graph = {p.stem: imported_modules(p) - {p.stem} for p in PKG.glob("*.py") if p.stem != "__init__"}
    assert {"fog", "render", "raycast", "floorplan"} <= set(graph)
    assert "render" not in graph["fog"] and not graph["render"] & {"fog", "raycast", "pictures"}
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph.get(m, ())):
            assert state.get(n) != 1, f"import cycle: {' -> '.join(path + [n])}"
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_no_module_reads_another_modules_private_names():
    for p in PKG.glob("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("cvm_bench"):
                assert not [a.name for a in node.names if a.name.startswith("_")], f"{p.name} imports a private name"
            # obj._name where obj is not self/cls: reaching into another object's private state
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = node.value
                assert isinstance(base, ast.Name) and base.id in ("self", "cls"), \
                    f"{p.name}:{node.lineno} reads private attribute {node.attr!r} of another object"


def test_importing_coverage_does_not_import_the_simulator():
    code = "import sys, cvm_bench.coverage; print(sorted(m for m in ('sapien', 'mani_skill') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"import cvm_bench.coverage imported {out.stdout.strip()}"
