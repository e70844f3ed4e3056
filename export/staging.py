"""Bundle directories of ``scatterdet export``: written into ``<out>.partial/``, promoted to
``<out>`` only once every check passed, and a failed one set aside as ``<out>.failed/`` whose
manifest is renamed ``manifest.failed.json`` (with ``"status": "failed"`` and the parity
report), so that ``load_bundle`` refuses it and a previous bundle at ``<out>`` is untouched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from export.parity import ExportParityError


def check_target(out: Path) -> None:
    """``out`` may be absent, empty, or a bundle (replaced only after a passing export)."""
    if out.exists() and (not out.is_dir() or (
            any(out.iterdir()) and not (out / "manifest.json").is_file())):
        raise ValueError(f"{out} exists and is not a bundle directory; refusing to overwrite it")


def fresh_dir(path: Path) -> Path:
    import shutil

    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def write_manifest(root: Path, manifest: dict[str, Any], name: str = "manifest.json") -> None:
    from export.bundle import _jsonable
    from runtime.bundle import write_manifest as write

    write(root, _jsonable(manifest), name)


def promote(staging: Path, out: Path) -> None:
    import shutil

    if out.exists():
        shutil.rmtree(out)
    staging.replace(out)
    failed = out.with_name(out.name + ".failed")
    if failed.exists():
        shutil.rmtree(failed)


class SetAside:
    """``with SetAside(staging, out):`` an error inside (other than a failed parity check,
    which sets the bundle aside itself) moves the staging directory to ``<out>.failed``."""

    def __init__(self, staging: Path, out: Path) -> None:
        self.staging, self.out = staging, out

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, exc: Any, tb: Any) -> None:
        if kind is not None and not issubclass(kind, ExportParityError) and \
                self.staging.exists():
            set_aside_failed(self.staging, self.out, None)


def set_aside_failed(staging: Path, out: Path, manifest: dict[str, Any] | None) -> Path:
    """Set a bundle that failed its check aside as ``<out>.failed`` with no manifest.json
    (the manifest it would have had, if any, as manifest.failed.json)."""
    import shutil

    (staging / "manifest.json").unlink(missing_ok=True)
    if manifest is not None:
        write_manifest(staging, {**manifest, "status": "failed"}, "manifest.failed.json")
    failed = out.with_name(out.name + ".failed")
    if failed.exists():
        shutil.rmtree(failed)
    staging.replace(failed)
    return failed



def conclude(staging: Path, out: Path, manifest: dict[str, Any], report: dict[str, Any],
             failure: str | None) -> None:
    """End a staged export: with ``failure`` (what failed, in words) set the bundle aside and
    raise :class:`ExportParityError` carrying ``report``; else write its manifest, check that
    it loads and promote it to ``out``."""
    from runtime.bundle import load_bundle

    if failure is not None:
        failed = set_aside_failed(staging, out, manifest)
        raise ExportParityError(f"{failure}; left as {failed}", report, failed)
    write_manifest(staging, manifest)
    load_bundle(staging)  # what was written must load
    promote(staging, out)
