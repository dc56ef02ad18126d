"""The package's two rooms: the library imports nothing from the zoo, and ``import sb3_emix`` stays light."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "sb3_emix"
LIBRARY = sorted(p for p in PACKAGE.rglob("*.py") if "zoo" not in p.relative_to(PACKAGE).parts)


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, at any depth of its code (a function's lazy import included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_no_library_module_imports_from_the_zoo():
    assert len(LIBRARY) > 15  # the walk found the library
    upward = {
        str(path.relative_to(PACKAGE)): sorted(n for n in imported_modules(path) if n.startswith("sb3_emix.zoo"))
        for path in LIBRARY
    }
    assert {path: names for path, names in upward.items() if names} == {}


def test_the_check_sees_an_import_from_the_zoo(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from sb3_emix.zoo.presets import get_preset\n")
    assert "sb3_emix.zoo.presets" in imported_modules(module)


def test_importing_the_library_loads_none_of_the_zoo():
    code = (
        "import sys, importlib, pkgutil, sb3_emix, sb3_emix.envs\n"
        "for info in pkgutil.iter_modules(sb3_emix.__path__, 'sb3_emix.'):\n"
        "    if info.name != 'sb3_emix.zoo':\n"
        "        importlib.import_module(info.name)\n"
        "print(sorted(m for m in sys.modules if m.startswith('sb3_emix.zoo')))\n"
        # The zoo's own extras (matplotlib is not among them: SB3's older loggers import it).
        "print('optuna' in sys.modules, 'huggingface_hub' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-2:] == ["[]", "False False"]
