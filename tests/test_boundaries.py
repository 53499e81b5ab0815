"""Package boundaries: ``capo/`` knows no scenario by its module, and ``planners/`` and ``scenarios/`` never import
``capo``. Every import statement counts, function-local ones included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``path``; ``from a import b`` gives ``a`` and ``a.b``;
    ``import_module("a")`` and ``__import__("a")`` with a literal name give ``a``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if func in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                out.append((node.lineno, node.args[0].value))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return out


def offenders(package: str, forbidden: str) -> list[str]:
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module in imported_modules(path):
            if module == forbidden or module.startswith(forbidden + "."):
                found.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return found


def test_the_checker_sees_every_kind_of_import(tmp_path):
    code = ("import importlib\nimport scenarios.jaywalk.sim\nfrom scenarios import jaywalk\n"
            "def f():\n    from scenarios.jaywalk import JaywalkConfig\n"
            "    return importlib.import_module('scenarios.jaywalk.highway')\n")
    (tmp_path / "m.py").write_text(code)
    modules = [m for _, m in imported_modules(tmp_path / "m.py")]
    assert modules.count("scenarios.jaywalk") == 2 and "scenarios.jaywalk.sim" in modules
    assert "scenarios.jaywalk.JaywalkConfig" in modules and "scenarios.jaywalk.highway" in modules


def test_capo_does_not_import_the_jaywalk_scenario():
    assert offenders("capo", "scenarios.jaywalk") == []


@pytest.mark.parametrize("package", ["planners", "scenarios"])
def test_planners_and_scenarios_do_not_import_capo(package):
    assert offenders(package, "capo") == []
