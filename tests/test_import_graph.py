"""The package's import graph has no cycle, counting every import in gondola_rt's source
(function-level ones too: a lazy import still ties the two modules together), and importing
`gondola_rt.bundle` pulls in neither the simulator nor the planner's code."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "gondola_rt"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def import_graph() -> dict[str, set[str]]:
    """module -> the gondola_rt modules it imports (`from pkg import name` counts as pkg.name
    where that is a module, else as pkg)."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in modules}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    if sub in modules:
                        edges.add(sub)
                    elif target in modules:
                        edges.add(target)
        edges.discard(name)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_find_cycle_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_reads_relative_and_from_imports():
    graph = import_graph()
    assert "gondola_rt.sim.world" in graph["gondola_rt.sim.tasks.base"]
    assert "gondola_rt.sim.arm" in graph["gondola_rt.sim"]  # `from .arm import SimArm`


def test_every_gondola_rt_import_names_a_module_that_exists():
    modules = _modules()
    bad = []
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: relative import (write gondola_rt.…)")
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("gondola_rt"):
                if node.module not in modules and node.module != "gondola_rt._core":
                    bad.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: no module {node.module}")
                elif node.module == "gondola_rt":
                    bad += [f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: no module gondola_rt.{a.name}"
                            for a in node.names if a.name not in ("_core", "__version__")
                            and f"gondola_rt.{a.name}" not in modules]
            elif isinstance(node, ast.Import):
                bad += [f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: no module {a.name}" for a in node.names
                        if a.name.startswith("gondola_rt.") and a.name not in modules and a.name != "gondola_rt._core"]
    assert not bad, "\n".join(bad)


def test_no_import_cycle_in_gondola_rt():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)



def test_importing_the_bundle_loads_neither_sim_nor_oracle_nor_planner_code():
    code = ("import gondola_rt.bundle, sys; "
            "bad = sorted(m for m in sys.modules if m.startswith(('gondola_rt.sim', 'gondola_rt.planner.oracle', "
            "'gondola_rt.planner.onnx_planner', 'pybullet'))); "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PACKAGE.parent)
    assert proc.returncode == 0, proc.stderr
