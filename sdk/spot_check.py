"""A bundle's spot check: its mAP on a few of its own val scenes, regenerated from the seed.

The manifest states the bundle's val mAP on all its val scenes (``metrics``), which takes
minutes a mode to reproduce. The spot check is the same evaluation (``sdk.evaluate``) on the
first few of those scenes, in every mode the bundle has: the scenes' 2D boxes, images only
(the bundle's 2D detector finds the boxes) and whole images. The synthetic generator is
deterministic by seed, so anyone can regenerate the scenes from the manifest's ``data`` and
reproduce the figures; the tests do that on every run (``tests/sdk/test_shipped_model.py``).

    .venv/bin/python -m sdk.spot_check models/scatterdet-synth [--scenes 12]

writes ``metrics.spot_check`` into the bundle's manifest (the stages' hashes are untouched).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from runtime.bundle import write_manifest
from sdk.detector import Detector
from sdk.evaluate import evaluate

__all__ = ["MODES", "regenerate_val_scenes", "spot_check", "spot_check_modes"]

DEFAULT_SCENES = 12
MODES: dict[str, dict[str, bool]] = {
    "given": {"use_2d_boxes": True, "images_only": False},
    "images_only": {"use_2d_boxes": True, "images_only": True},
    "whole_images": {"use_2d_boxes": False, "images_only": False},
}
"""The spot check's modes, as ``sdk.evaluate.evaluate`` arguments."""


def regenerate_val_scenes(manifest: Mapping[str, Any], ids: Sequence[str], out: Path,
                          frames: int | None = None) -> list[Path]:
    """Write the val scenes ``ids`` of the manifest's dataset under ``out`` (one directory
    each), regenerated from its ``data`` record's generator seed, frame count (``frames``
    instead, when given) and size."""
    from synth.generate import generate_scene, scene_seed

    data = manifest.get("data") or {}
    missing = [k for k in ("scenes", "generator_seed", "generator_frames", "generator_size")
               if k not in data]
    if missing:
        raise ValueError(f"manifest data: no {missing}; only a bundle trained on "
                         "`scatterdet synth` scenes can regenerate its val scenes")
    val = list(data["scenes"])  # the val split's ids in order: scene j of val is val[j]
    dirs = []
    for sid in ids:
        if sid not in val:
            raise ValueError(f"manifest data.scenes: {sid!r} is not a val scene")
        scene = generate_scene(scene_seed(int(data["generator_seed"]), "val", val.index(sid)),
                               frames=int(data["generator_frames"]) if frames is None
                               else frames,
                               size=tuple(data["generator_size"]))
        dirs.append(scene.write(out / sid, sid))
    return dirs


def spot_check_modes(detector: Detector) -> list[str]:
    """The modes the detector's bundle can run: given boxes and whole images always, images
    only with a 2D detector."""
    return [m for m in MODES if m != "images_only" or detector.pipeline.has_detector2d]


def spot_check(detector: Detector, scenes: Sequence[Path], *, frames: int = 50,
               modes: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    """mAP@0.25 and @0.5 of ``detector`` on ``scenes`` in each mode (default: every mode its
    bundle has)."""
    out: dict[str, dict[str, float]] = {}
    for mode in modes or spot_check_modes(detector):
        ev = evaluate(detector, scenes, max_frames=frames, progress=False, **MODES[mode])
        out[mode] = {}
        for t in (0.25, 0.5):
            ap = ev.report.at(t).mean_ap
            if ap is None:
                raise ValueError(f"spot check, {mode}: no ground truth to score at {t}")
            out[mode][f"mAP@{t}"] = float(ap)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", type=Path)
    p.add_argument("--scenes", type=int, default=DEFAULT_SCENES,
                   help=f"the first N of the manifest's val scenes (default {DEFAULT_SCENES})")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    path = args.bundle / "manifest.json"
    manifest = json.loads(path.read_text(encoding="utf-8"))
    evaluation = (manifest.get("metrics") or {}).get("evaluation") or {}
    ids = list(evaluation.get("scenes") or [])[:args.scenes]
    if args.scenes < 1 or not ids:
        raise SystemExit(f"{path}: metrics.evaluation.scenes holds no val scenes to check")
    frames = int(evaluation.get("frames", 50))
    det = Detector(args.bundle, threads=args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        dirs = regenerate_val_scenes(manifest, ids, Path(tmp))
        figures = spot_check(det, dirs, frames=frames)
    manifest["metrics"]["spot_check"] = {
        "scenes": ids, "frames": frames, "modes": figures,
        "command": f"python -m sdk.spot_check {args.bundle} --scenes {args.scenes}"}
    write_manifest(args.bundle, manifest)
    for mode, fig in figures.items():
        print(f"{mode}: mAP@0.25 {fig['mAP@0.25']:.3f}, mAP@0.5 {fig['mAP@0.5']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
