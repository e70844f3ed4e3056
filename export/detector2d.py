"""The bundle's 2D detector (``train.detector2d``) exported into a bundle, held equal to PyTorch
and scored.

The head reads the image encoder's features, so it is added to a bundle whose image stage it
was trained on (``scatterdet train-2d --base``): the other graphs are left as they are. The
export writes ``detector2d.onnx`` (weights stored in float16, as trained and shipped), checks
it against eager PyTorch on two synthetic cases and on the first val scene's real keyframes
(their encoder features from the bundle's own ``image_encoder``), then scores it with
onnxruntime on the val split: its own 2D AP, and the 3D detection from images only (the
scenes' ``boxes2d/`` dropped), whose best-F1 score threshold becomes the bundle's default in
that mode. The bundle is rewritten through ``export.staging`` (``<bundle>.partial``, promoted
only when every check passed)::

    .venv/bin/python -m export.detector2d models/scatterdet-synth \\
        models/scatterdet-synth-train/detector2d.safetensors [--score-threshold 0.3]

``scatterdet export --detector2d-weights`` runs the same after the main export.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from runtime.bundle import (
    DETECTOR2D,
    Detector2DParams,
    StageSpec,
    TensorSpec,
    file_sha256,
    load_bundle,
)
from train.detector2d import Detector2DConfig, Detector2DHead

__all__ = ["Detector2DExport", "add_detector2d", "fused_fp16", "head_config"]

Arrays = dict[str, np.ndarray]

CONFIG_NAME = "detector2d_config.json"
"""The head's config beside its weights (``<weights dir>/detector2d_config.json``, or the run's
``config.json`` with a ``head`` entry)."""


class Detector2DExport(nn.Module):
    """Export-only wrapper of ``Detector2DHead`` (STYLE.md rule 9).

    forward(images (F, 3, H, W) float32 RGB in [0, 1], features (F, C, h, w) the image
    encoder's) -> heatmap (F, NC, h, w) float32 in [0, 1] (its peaks are the glue's), boxes
    (F, 4, h, w) float32 ``[x0, y0, x1, y1]`` network pixels. F is dynamic.
    """

    stage = DETECTOR2D

    def __init__(self, head: Detector2DHead) -> None:
        super().__init__()
        self.head = head
        self.cfg = head.cfg

    def forward(self, images: torch.Tensor, features: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(images, features)

    @staticmethod
    def input_specs(cfg: Detector2DConfig) -> tuple[TensorSpec, ...]:
        (w, h), (fw, fh) = cfg.image_size, cfg.feature_size
        return (TensorSpec("images", "float32", ("frames", 3, h, w)),
                TensorSpec("features", "float32", ("frames", cfg.feature_channels, fh, fw)))

    @staticmethod
    def output_specs(cfg: Detector2DConfig) -> tuple[TensorSpec, ...]:
        fw, fh = cfg.feature_size
        return (TensorSpec("heatmap", "float32", ("frames", cfg.num_classes, fh, fw)),
                TensorSpec("boxes", "float32", ("frames", 4, fh, fw)))

    @staticmethod
    def dummy_inputs(cfg: Detector2DConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """Smooth random images and features of 2 + scale frames."""
        from export.wrappers import smooth_images

        rng = np.random.default_rng(seed)
        fw, fh = cfg.feature_size
        frames = 2 + scale
        imgs = smooth_images(cfg.image_size, frames, rng)
        feats = rng.normal(0, 1, (frames, cfg.feature_channels, fh, fw)).astype(np.float32)
        return {"images": imgs, "features": feats}


def fused_fp16(head: Detector2DHead) -> Detector2DHead:
    """An eval-mode copy of ``head`` with every BatchNorm folded into the conv before it and
    every weight rounded to float16, so that the graph stores its weights in float16 (the
    exporter would fold the norms itself, into values float16 cannot hold exactly)."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    out = copy.deepcopy(head).eval()
    for module in out.modules():
        if not isinstance(module, nn.Sequential):
            continue
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module[i] = fuse_conv_bn_eval(conv, bn)
                module[i + 1] = nn.Identity()
    with torch.no_grad():
        for param in out.parameters():
            param.copy_(param.to(torch.float16).to(torch.float32))
    return out


def head_config(weights: Path) -> Detector2DConfig:
    """The config of the head whose weights are ``weights``."""
    for path in (weights.parent / CONFIG_NAME, weights.parent / "config.json"):
        if path.is_file():
            data = json.loads(path.read_text())
            return Detector2DConfig.from_dict(data.get("head", data))
    raise ValueError(f"{weights}: no {CONFIG_NAME} (or a run's config.json with 'head') "
                     "beside it")


def _check_fits(cfg: Detector2DConfig, bundle: Any) -> None:
    """The head must read this bundle's encoder: its image size, features and classes."""
    feats = next(t for t in bundle.stages["image_encoder"].outputs if t.name == "features")
    problems = []
    if tuple(cfg.image_size) != tuple(bundle.glue.image_size):
        problems.append(f"image size {cfg.image_size} vs the bundle's {bundle.glue.image_size}")
    if cfg.feature_channels != feats.shape[1]:
        problems.append(f"{cfg.feature_channels} feature channels vs {feats.shape[1]}")
    if cfg.num_classes != bundle.num_classes:
        problems.append(f"{cfg.num_classes} classes vs {bundle.num_classes}")
    if problems:
        raise ValueError(f"the 2D detector does not fit the bundle at {bundle.root}: "
                         + "; ".join(problems))


def add_detector2d(
    bundle_dir: str | Path,
    weights: str | Path,
    *,
    out: str | Path | None = None,
    data: str | Path = "data/synth",
    split: str = "val",
    scenes: int | None = None,
    frames: int = 50,
    score_threshold: float = Detector2DParams.score_threshold,
    max_per_frame: int = Detector2DParams.max_per_frame,
    nms_iou: float = Detector2DParams.nms_iou,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Add (or replace) the 2D detector of the bundle at ``bundle_dir`` (written to ``out``,
    default in place); see the module docstring. Returns a summary: parity, 2D AP, the
    images-only 3D metrics and the chosen default threshold."""
    from export.onnx_export import eval_mode, export_wrapper
    from export.parity import metrics_section
    from export.staging import SetAside, conclude, fresh_dir, write_manifest
    from sdk.detector import Detector
    from sdk.evaluate import evaluate, evaluate_detector2d, scene_dirs
    from train.detector2d_fit import load_head

    src = Path(bundle_dir)
    dst = Path(out) if out is not None else src
    wpath = Path(weights)
    if not wpath.is_file():
        raise ValueError(f"{wpath}: no such weights file")
    params = Detector2DParams(score_threshold=score_threshold, max_per_frame=max_per_frame,
                              nms_iou=nms_iou)
    Detector2DParams.from_manifest(params.to_dict(), "--score-threshold/--max-per-frame")
    base = load_bundle(src)
    cfg = head_config(wpath)
    _check_fits(cfg, base)
    head = fused_fp16(load_head(wpath, cfg))  # float16 values in float32: what the graph stores
    val = scene_dirs(Path(data), split, scenes)

    # the real case: the first val scene's keyframes through the bundle's own encoder
    plain = Detector(base, threads=threads, detector2d=None)
    net = plain.prepare(val[0], max_frames=frames)
    feats = plain.pipeline.encode([net.images]).outputs["features"]
    wrapper = Detector2DExport(head).eval()
    cases = [("dummy", Detector2DExport.dummy_inputs(cfg, scale=1, seed=0)),
             ("dummy_resized", Detector2DExport.dummy_inputs(cfg, scale=2, seed=1)),
             ("scene", {"images": net.images, "features": feats})]
    ref_meta = {p.key: p.value for p in onnx.load(str(base.stage_path("image_encoder")),
                                                  load_external_data=False).metadata_props
                if p.key not in ("stage", "exporter")}
    spec = _stage_spec(cfg)

    staging = fresh_dir(dst.with_name(dst.name + ".partial"))
    for f in base.root.iterdir():
        if f.is_file() and f.name != f"{DETECTOR2D}.onnx":
            shutil.copy2(f, staging / f.name)
    with SetAside(staging, dst):
        with eval_mode(head):
            exported = export_wrapper(wrapper, spec, cases, staging / f"{DETECTOR2D}.onnx",
                                      label=DETECTOR2D, metadata=ref_meta, weights_fp16=True)
        manifest = json.loads((staging / "manifest.json").read_text())
        manifest["stages"][DETECTOR2D] = exported.spec.to_dict()
        run_dir = wpath.parent
        run_metrics = (json.loads((run_dir / "detector2d_metrics.json").read_text())
                       if (run_dir / "detector2d_metrics.json").is_file() else None)
        manifest[DETECTOR2D] = {
            **params.to_dict(), "head": cfg.to_dict(), "weights_file": wpath.name,
            "graph_weights": "BatchNorm folded into the convs, then rounded to float16",
            "weights_sha256": file_sha256(wpath), "exporter": exported.exporter,
            "training_run": run_metrics}
        manifest.setdefault("parity", {})[DETECTOR2D] = [p.to_dict() for p in exported.parity]
        write_manifest(staging, manifest)

        det = Detector(load_bundle(staging), threads=threads)
        ap = evaluate_detector2d(det, val, max_frames=frames, progress=progress)
        ev = evaluate(det, val, max_frames=frames, images_only=True, progress=progress)
        settings = {"data": str(data), "split": split, "scenes": [p.name for p in val],
                    "keyframes": frames, "seed": 0, "images_only": True}
        manifest[DETECTOR2D]["val_ap"] = ap
        manifest.setdefault("metrics", {})[DETECTOR2D] = metrics_section(
            ev, settings, None, "onnx bundle, its 2D detector's boxes (images only)")
        key = "default_score_threshold_detector2d"
        if ev.best_f1 is not None:
            manifest.setdefault("decode", {})[key] = round(ev.best_f1["threshold"], 4)
            manifest["decode"][f"{key}_choice"] = {
                "rule": "best F1 at 3D IoU 0.25 over all classes", "split": split,
                "scenes": len(val), **ev.best_f1}
        conclude(staging, dst, manifest, {"passed": True}, None)
    m = manifest["metrics"][DETECTOR2D]
    return {"bundle": str(dst), "exporter": exported.exporter,
            "parity_max_rel": max(p.max_rel for p in exported.parity),
            "ap2d": {k: ap[k] for k in ("mAP@0.5", "mAP@0.75", "recall@0.5")},
            "per_class_ap2d@0.5": ap["per_class_ap@0.5"],
            "images_only": {k: m[k] for k in ("mAP@0.25", "mAP@0.5")},
            "default_score_threshold_detector2d": manifest.get("decode", {}).get(key)}


def _stage_spec(cfg: Detector2DConfig) -> StageSpec:
    return StageSpec(name=DETECTOR2D, file=f"{DETECTOR2D}.onnx", sha256="",
                     inputs=Detector2DExport.input_specs(cfg),
                     outputs=Detector2DExport.output_specs(cfg))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.detector2d", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle", help="bundle directory whose image stage the head was trained on")
    p.add_argument("weights", help="the head's .safetensors (float16), its config beside it")
    p.add_argument("--out", help="write the bundle here instead of in place")
    p.add_argument("--data", default="data/synth")
    p.add_argument("--split", default="val")
    p.add_argument("--scenes", type=int, help="first N scenes of the split (default all)")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--score-threshold", type=float, default=Detector2DParams.score_threshold)
    p.add_argument("--max-per-frame", type=int, default=Detector2DParams.max_per_frame)
    p.add_argument("--nms-iou", type=float, default=Detector2DParams.nms_iou)
    p.add_argument("--threads", type=int)
    args = p.parse_args(argv)
    summary = add_detector2d(args.bundle, args.weights, out=args.out, data=args.data,
                             split=args.split, scenes=args.scenes, frames=args.frames,
                             score_threshold=args.score_threshold,
                             max_per_frame=args.max_per_frame, nms_iou=args.nms_iou,
                             threads=args.threads)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
