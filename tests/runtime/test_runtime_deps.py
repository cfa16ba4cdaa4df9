"""The dependency rule, checked on every runtime module: hdlrm.runtime never imports torch, pybullet,
gymnasium, onnx, hdlrm.sim_bridge or hdlrm.training -- neither at import time nor lazily inside a function."""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import hdlrm.runtime

FORBIDDEN_TOP = ("torch", "pybullet", "gymnasium", "onnx")
FORBIDDEN_PKG = ("hdlrm.sim_bridge", "hdlrm.training")
RUNTIME_DIR = Path(hdlrm.runtime.__file__).resolve().parent
MODULES = sorted(m.name for m in pkgutil.iter_modules([str(RUNTIME_DIR)]))


def _imported_names(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import statement in the file, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against hdlrm.runtime
                base = ["hdlrm", "runtime"][: 2 - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return out


def _forbidden(name: str) -> bool:
    return name.split(".")[0] in FORBIDDEN_TOP or name.startswith(FORBIDDEN_PKG)


def test_every_runtime_module_is_checked():
    assert {"cli", "control_loop", "policy", "transport", "can_motor", "zenoh_can_bus"} <= set(MODULES)


def test_no_runtime_source_names_a_forbidden_module():
    bad = [
        f"runtime/{mod}.py:{line}: {name}"
        for mod in MODULES
        for line, name in _imported_names(RUNTIME_DIR / f"{mod}.py")
        if _forbidden(name)
    ]
    assert bad == []


def test_forbidden_import_is_detected(tmp_path):
    # the checker itself: a lazy and a relative import of forbidden modules are both found
    src = tmp_path / "x.py"
    src.write_text("def f():\n    import torch\n    from ..sim_bridge import fastsim\n")
    assert [n for _, n in _imported_names(src) if _forbidden(n)] == ["torch", "hdlrm.sim_bridge"]


def test_importing_every_runtime_module_loads_none_of_them():
    code = (
        "import importlib, sys\n"
        f"for m in {MODULES!r}:\n"
        "    importlib.import_module('hdlrm.runtime.' + m)\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN_TOP!r} or m.startswith({FORBIDDEN_PKG!r})]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
