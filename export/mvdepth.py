"""Give a bundle the plane sweep that refines its image stage's depth over each keyframe's
posed neighbours (``runtime.mvdepth``), or take it away: the manifest's ``multiview_depth``
section. No graph changes (the sweep is glue), so nothing is re-exported; the bundle is
loaded again afterwards to check what was written.

  python -m export.mvdepth BUNDLE [--params JSON | --off] [--out DIR]

``--params`` takes the fields of ``runtime.mvdepth.MultiViewDepthParams`` (e.g.
``'{"neighbours": 2, "hypotheses": 8, "scale_range": [0.7, 1.4]}'``; the ones left out take
their defaults). A bundle exported from a run whose config has ``multiview_depth`` carries the
section already (``export.bundle``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from runtime.bundle import MANIFEST_NAME, MULTIVIEW_DEPTH, load_bundle, write_manifest
from runtime.mvdepth import MultiViewDepthParams


def set_multiview_depth(bundle: str | Path, params: MultiViewDepthParams | None,
                        out: str | Path | None = None) -> dict[str, Any] | None:
    """Write ``params`` as the manifest's ``multiview_depth`` section (None: remove it) of
    ``bundle``, or of a copy at ``out``. Returns the section written (None when removed)."""
    src = Path(bundle)
    load_bundle(src)  # a bundle that does not load is refused before anything is written
    root = src
    if out is not None:
        root = Path(out)
        if root.exists():
            raise FileExistsError(f"{root} exists; give a new folder for the copy")
        shutil.copytree(src, root)
    manifest = json.loads((root / MANIFEST_NAME).read_text(encoding="utf-8"))
    section = None if params is None else params.to_mapping()
    if section is None:
        manifest.pop(MULTIVIEW_DEPTH, None)
    else:
        manifest[MULTIVIEW_DEPTH] = section
    write_manifest(root, manifest)
    load_bundle(root)
    return section


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.mvdepth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", help="bundle directory")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--params", default="{}",
                       help="JSON object of MultiViewDepthParams fields (default: {})")
    group.add_argument("--off", action="store_true", help="remove the sweep")
    p.add_argument("--out", help="write a copy of the bundle here instead of in place")
    args = p.parse_args(argv)
    params = None
    if not args.off:
        try:
            params = MultiViewDepthParams.from_mapping(json.loads(args.params), "--params")
        except (ValueError, json.JSONDecodeError) as exc:
            sys.exit(f"--params: {exc}")
    section = set_multiview_depth(args.bundle, params, args.out)
    print(json.dumps({MULTIVIEW_DEPTH: section}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
