"""Build step of the wheel: the shipped bundle travels as package data.

The one copy of the shipped bundle is ``models/scatterdet-synth`` in the repository. A wheel
(``pip install .``, ``pip wheel .``, ``python -m build``) gets the files its manifest names
(``manifest.json`` and every stage's ``.onnx``) under ``sdk/bundles/scatterdet-synth``, where
``sdk.detector.default_bundle_path`` finds them, so that ``Detector()``, ``scatterdet detect``
and ``scatterdet serve`` work from an installed package. Editable installs read the
repository's copy and skip this step. The browser viewer's built page goes the same way
(``sdk/viewer_page/viewer.html``). Everything else about the package is in pyproject.toml.
"""

from __future__ import annotations

import json
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SOURCE = Path(__file__).resolve().parent / "models" / "scatterdet-synth"
TARGET = ("sdk", "bundles", "scatterdet-synth")  # inside the wheel
MANIFEST = "manifest.json"
# the browser viewer's built page (scripts/setup.sh builds it with npm), when it is there
VIEWER = Path(__file__).resolve().parent / "viewer" / "dist" / "viewer.html"
VIEWER_TARGET = ("sdk", "viewer_page")


def bundle_files(root: Path) -> list[Path]:
    """The manifest and the stage files it names (a stray file beside them is not shipped)."""
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise SystemExit(f"setup.py: no bundle at {root} (the wheel ships {root.name})")
    stages = json.loads(manifest.read_text(encoding="utf-8"))["stages"]
    return [manifest, *(root / spec["file"] for spec in stages.values())]


class BuildPyWithBundle(build_py):
    """``build_py`` that also copies the shipped bundle into the build tree."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        out = Path(self.build_lib, *TARGET)
        self.mkpath(str(out))
        for f in bundle_files(SOURCE):
            self.copy_file(str(f), str(out / f.name))
        if VIEWER.is_file():
            page = Path(self.build_lib, *VIEWER_TARGET)
            self.mkpath(str(page))
            self.copy_file(str(VIEWER), str(page / VIEWER.name))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            out = Path(self.build_lib, *TARGET)
            outputs += [str(out / f.name) for f in bundle_files(SOURCE)]
            if VIEWER.is_file():
                outputs.append(str(Path(self.build_lib, *VIEWER_TARGET, VIEWER.name)))
        return outputs


setup(cmdclass={"build_py": BuildPyWithBundle})
