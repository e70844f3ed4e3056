"""Build step of the wheel: the shipped bundle and the browser viewer's page travel as package
data.

The one copy of the shipped bundle is ``models/scatterdet-synth`` in the repository. A wheel
(``pip install .``, ``pip wheel .``, ``python -m build``) gets the files its manifest names
(``manifest.json`` and every stage's ``.onnx``) under ``sdk/bundles/scatterdet-synth``, where
``sdk.detector.default_bundle_path`` finds them, so that ``Detector()``, ``scatterdet detect``
and ``scatterdet serve`` work from an installed package.

The viewer's page goes the same way, to ``sdk/viewer_page/viewer.html``
(``sdk.viewer.viewer_template_path``). From a checkout it is built here with npm from
``viewer/`` (``npm ci`` when ``viewer/node_modules`` is missing or older than the lock file,
then ``npm run build``) whenever ``viewer/dist/viewer.html`` is missing or older than a
source; an sdist carries the built page and none of its sources, and a wheel built from
it ships that page. Without npm and without a built page the build stops with a message that
says what to install: no wheel is made without its viewer. Editable installs read the
repository's copies and skip this step. Everything else about the package is in pyproject.toml.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "models" / "scatterdet-synth"
TARGET = ("sdk", "bundles", "scatterdet-synth")  # inside the wheel
MANIFEST = "manifest.json"
VIEWER_DIR = HERE / "viewer"
VIEWER = VIEWER_DIR / "dist" / "viewer.html"
VIEWER_TARGET = ("sdk", "viewer_page")  # inside the wheel
VIEWER_SOURCES = ("package.json", "package-lock.json", "build.mjs", "src")
DATA_SLOT = "/*SCATTERDET_DATA*/"  # sdk.viewer.DATA_SLOT: the page is a template with it once


def bundle_files(root: Path) -> list[Path]:
    """The manifest and the stage files it names (a stray file beside them is not shipped)."""
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise SystemExit(f"setup.py: no bundle at {root} (the wheel ships {root.name})")
    stages = json.loads(manifest.read_text(encoding="utf-8"))["stages"]
    return [manifest, *(root / spec["file"] for spec in stages.values())]


def _viewer_sources() -> list[Path]:
    """The files ``npm run build`` reads (none in an sdist, which carries the built page)."""
    found: list[Path] = []
    for name in VIEWER_SOURCES:
        path = VIEWER_DIR / name
        found += sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else (
            [path] if path.is_file() else [])
    return found


def _npm(npm: str, *args: str) -> None:
    print(f"setup.py: npm {' '.join(args)} (in viewer/)", file=sys.stderr, flush=True)
    try:
        subprocess.run([npm, *args], cwd=VIEWER_DIR, check=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"setup.py: `npm {' '.join(args)}` in {VIEWER_DIR} failed ({exc}); the "
                         "wheel needs the viewer's page (viewer/dist/viewer.html): fix the npm "
                         "error, or build the page where npm works and build again") from None


def viewer_page() -> Path:
    """The viewer's built page, built now when npm is there and the page is missing or older
    than its sources; SystemExit where there is none to ship."""
    sources = _viewer_sources()
    built = VIEWER.is_file()
    stale = built and any(p.stat().st_mtime > VIEWER.stat().st_mtime for p in sources)
    npm = shutil.which("npm")
    if sources and (not built or stale):
        if npm is not None:
            lock, installed = VIEWER_DIR / "package-lock.json", VIEWER_DIR / "node_modules" / (
                ".package-lock.json")
            if not installed.is_file() or lock.stat().st_mtime > installed.stat().st_mtime:
                _npm(npm, "ci", "--no-audit", "--no-fund", "--loglevel=error")
            _npm(npm, "run", "--silent", "build")
        elif stale:
            print(f"setup.py: warning: {VIEWER} is older than its sources in viewer/ and npm is "
                  "not installed: the wheel ships the page as it was built", file=sys.stderr)
    if not VIEWER.is_file():
        raise SystemExit(f"setup.py: the viewer's page {VIEWER} is not built and npm is not "
                         "installed to build it. Install Node.js with npm (Debian: apt-get "
                         "install nodejs npm) and build again, or build the page elsewhere "
                         "(cd viewer && npm ci && npm run build); the wheel is not made without "
                         "it")
    count = VIEWER.read_text(encoding="utf-8").count(DATA_SLOT)
    if count != 1:
        raise SystemExit(f"setup.py: {VIEWER} holds the data slot {DATA_SLOT} {count} times, not "
                         "once: not a viewer template; rebuild it (cd viewer && npm run build)")
    return VIEWER


class BuildPyWithBundle(build_py):
    """``build_py`` that also copies the shipped bundle and the viewer's page into the build
    tree."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        out = Path(self.build_lib, *TARGET)
        self.mkpath(str(out))
        for f in bundle_files(SOURCE):
            self.copy_file(str(f), str(out / f.name))
        page = Path(self.build_lib, *VIEWER_TARGET)
        self.mkpath(str(page))
        self.copy_file(str(viewer_page()), str(page / VIEWER.name))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            out = Path(self.build_lib, *TARGET)
            outputs += [str(out / f.name) for f in bundle_files(SOURCE)]
            outputs.append(str(Path(self.build_lib, *VIEWER_TARGET, VIEWER.name)))
        return outputs


class SdistWithViewer(sdist):
    """``sdist`` whose tree carries the viewer's built page (built first where needed) at
    ``viewer/dist/viewer.html``, and none of its sources: a wheel built from it ships that page."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        target = Path(base_dir, VIEWER.relative_to(HERE))
        self.mkpath(str(target.parent))
        self.copy_file(str(viewer_page()), str(target))


setup(cmdclass={"build_py": BuildPyWithBundle, "sdist": SdistWithViewer})
