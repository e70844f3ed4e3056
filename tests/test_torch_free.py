"""The deployment path never loads torch: importing sdk, runtime, service (and synth, and the
benchmark, whose eager-PyTorch rows import it only when they run) leaves torch out of
sys.modules; nor Ray, which only ``scatterdet batch --engine ray`` imports. Run in a fresh
interpreter so other tests cannot mask it."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_FREE = ("sdk", "runtime", "service", "synth", "bench")
LOADED = "sorted(k for k in sys.modules if k.split('.')[0] in ('torch', 'ray'))"
"""An expression naming the torch and ray modules a fresh interpreter has loaded."""


def _fresh(code: str) -> str:
    """What ``code`` prints, run in a fresh interpreter at the repository root."""
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()


def _modules() -> list[str]:
    names = []
    for pkg in TORCH_FREE:
        names.append(pkg)
        for info in pkgutil.walk_packages([str(ROOT / pkg)], prefix=f"{pkg}."):
            names.append(info.name)
    return names


def test_importing_deployment_packages_does_not_import_torch_or_ray():
    modules = _modules()
    assert "runtime.scene" in modules and "sdk.batch_ray" in modules
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        f"print({LOADED})\n"
    )
    assert _fresh(code) == "[]", "torch or ray imported by the deployment path"


def test_cli_help_does_not_import_torch():
    code = (
        "import sys\n"
        "from sdk.cli import build_parser\n"
        "build_parser()\n"
        "print('torch' in sys.modules)\n"
    )
    assert _fresh(code) == "False"


def test_batch_with_the_local_engine_imports_neither_ray_nor_torch(tiny_scene_dir, tmp_path):
    code = (
        "import sys\n"
        "from sdk.cli import main\n"
        f"rc = main(['batch', {str(tiny_scene_dir.parent)!r}, '--out', {str(tmp_path)!r},"
        " '--no-progress', '--max-frames', '3'])\n"
        f"print(rc, {LOADED})\n"
    )
    assert _fresh(code).splitlines()[-1] == "0 []"
