"""The deployment path never loads torch: importing sdk, runtime, service (and synth) leaves
torch out of sys.modules. Run in a fresh interpreter so other tests cannot mask it."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_FREE = ("sdk", "runtime", "service", "synth")


def _modules() -> list[str]:
    names = []
    for pkg in TORCH_FREE:
        names.append(pkg)
        for info in pkgutil.walk_packages([str(ROOT / pkg)], prefix=f"{pkg}."):
            names.append(info.name)
    return names


def test_importing_deployment_packages_does_not_import_torch():
    modules = _modules()
    assert "runtime.scene" in modules
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(k for k in sys.modules if k == 'torch' or k.startswith('torch.'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "", f"torch imported by the deployment path: {out.stdout[:200]}"


def test_cli_help_does_not_import_torch():
    code = (
        "import sys\n"
        "from sdk.cli import build_parser\n"
        "build_parser()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
