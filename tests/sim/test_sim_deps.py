"""sim_bridge's side of the dependency rule: pybullet is imported at module level only by the ``bullet_*``
modules, and the fast-simulator stack (worlds ... gym_env) loads neither pybullet nor torch/training."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import hdlrm.sim_bridge

SIM_DIR = Path(hdlrm.sim_bridge.__file__).resolve().parent
FAST_STACK = ("worlds", "pedestrians", "fastsim", "reward", "energy", "metrics", "baselines", "evaluate", "gym_env")


def _module_level_imports(path: Path) -> list[str]:
    """Modules imported by statements that run at import time (top level, incl. inside if/try blocks)."""
    names: list[str] = []
    todo = list(ast.parse(path.read_text(encoding="utf-8"), str(path)).body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names.append(node.module or "")
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            todo += [c for c in ast.iter_child_nodes(node) if isinstance(c, ast.stmt)]
            for h in getattr(node, "handlers", []):
                todo += h.body
    return names


def test_only_bullet_modules_import_pybullet_at_module_level():
    bad = [
        p.name
        for p in sorted(SIM_DIR.glob("*.py"))
        if not p.name.startswith("bullet") and any(n.split(".")[0] == "pybullet" for n in _module_level_imports(p))
    ]
    assert bad == []


def test_fast_simulator_stack_loads_no_pybullet_torch_or_training():
    code = (
        "import importlib, sys\n"
        f"for m in {FAST_STACK!r}:\n"
        "    importlib.import_module('hdlrm.sim_bridge.' + m)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'torch') or m.startswith('hdlrm.training')]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
