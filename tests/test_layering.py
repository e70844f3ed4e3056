"""The tiers import downwards only: runtime <- sdk <- service / export / bench (and synth on
runtime alone), read from the source so that an import inside a function counts as much as one
at the top of a module (``docs/ARCHITECTURE.md``, "Packages").

The ``scatterdet`` command (``sdk/cli.py``) names the subcommands' modules of every tier as
strings, imported when the parser is built: it is the one place that knows all tiers, and
these contracts do not see it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "synth", "sdk", "service", "export", "bench", "train")
ALLOWED: dict[str, frozenset[str] | None] = {
    "runtime": frozenset(),
    "synth": frozenset({"runtime"}),
    "sdk": frozenset({"runtime", "synth"}),
    "service": frozenset({"runtime", "synth", "sdk"}),
    "export": frozenset({"runtime", "synth", "sdk", "train"}),
    "bench": None,  # the top: it measures every tier below, the service and export included
    "train": frozenset({"runtime", "synth", "sdk", "export"}),
}
"""The project packages each package may import (None: any)."""


def imported_packages(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in a file, at any depth (inside
    functions, ``if TYPE_CHECKING:`` blocks), and of ``importlib.import_module("literal")``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and (getattr(node.func, "attr", None) == "import_module"
                   or getattr(node.func, "id", None) in ("import_module", "__import__"))):
            found.append((node.lineno, node.args[0].value.split(".")[0]))
    return found


def upward_imports(package: str) -> list[str]:
    """``file:line imports X`` for every project package X that ``package`` may not import."""
    allowed = ALLOWED[package]
    if allowed is None:
        return []
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, top in imported_packages(path):
            if top in PACKAGES and top != package and top not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {top}")
    return bad


def test_every_package_has_a_contract():
    assert set(ALLOWED) == set(PACKAGES)
    assert all((ROOT / p / "__init__.py").is_file() for p in PACKAGES)


@pytest.mark.parametrize("package", [p for p in PACKAGES if ALLOWED[p] is not None])
def test_package_imports_only_the_tiers_below_it(package):
    assert upward_imports(package) == []


def test_no_tier_below_may_import_the_benchmark_or_the_service():
    assert [p for p, allowed in ALLOWED.items() if allowed is not None and "bench" in allowed] == []
    assert [p for p in ("runtime", "synth", "sdk") if "service" in (ALLOWED[p] or ())] == []


def test_the_walk_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import runtime.scene\n"
                   "def f():\n"
                   "    from export.checkpoint import load_model\n"
                   "    import importlib\n"
                   "    importlib.import_module('service.app')\n"
                   "    from . import sibling\n")
    assert sorted(imported_packages(src)) == [(1, "runtime"), (3, "export"), (4, "importlib"),
                                      (5, "service")]
