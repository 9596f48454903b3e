"""Package-level contracts: the edge runtime never imports torch, and the stubs match the extension."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "gondola_rt"


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_runtime_module_does_not_import_torch(path):
    assert not _imported_modules(path) & {"torch", "transformers", "sam2"}, f"{path} imports the export stack"


def test_importing_the_runtime_loads_no_heavy_stack():
    code = "import sys, gondola_rt, gondola_rt.fusion, gondola_rt.loop, gondola_rt.cli; " \
           "print(sorted(m for m in ('torch', 'pybullet', 'rtde_control', 'pyrealsense2') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_stubs_match_the_extension():
    from gondola_rt import _core

    stub = ast.parse((PACKAGE / "_core.pyi").read_text())
    declared = {n.name for n in stub.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    declared |= {n.target.id for n in stub.body if isinstance(n, ast.AnnAssign)}
    public = {n for n in dir(_core) if not n.startswith("_")} | {"__version__"}
    assert declared == public, f"only in stubs: {declared - public}; only in _core: {public - declared}"
    for cls in ("RobotModel", "Fuser"):
        node = next(n for n in stub.body if isinstance(n, ast.ClassDef) and n.name == cls)
        methods = {f.name for f in node.body if isinstance(f, ast.FunctionDef) and not f.name.startswith("__")}
        real = {m for m in dir(getattr(_core, cls)) if not m.startswith("_")}
        assert methods == real, f"{cls}: stubs {methods} vs extension {real}"
