"""Training of the bundle's 2D detector (``train.detector2d``) on the frozen image stage.

The encoder is frozen (it serves depth and the points), so its features are computed once per
frame and cached; each training frame is cached twice, as rendered and mirrored with a random
change of look (``train.data.photometric``), each with its own encoder features. Training
then runs the head alone, and every ``eval_every`` steps scores it on the val frames: VOC AP
at 2D IoU 0.5 per class (``runtime.metrics.evaluate_boxes2d``) with the runtime's decoding
(``runtime.boxes2d.decode_boxes2d``). The run directory gets ``config.json``, ``log.jsonl``,
``metrics.json`` and ``detector2d.safetensors`` (float16, the best val checkpoint).

    scatterdet train-2d --data data/synth --base models/scatterdet-synth-train/model.safetensors \\
        --out runs/det2d --steps 4000
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from runtime.boxes2d import FrameBoxes, decode_boxes2d
from runtime.metrics import evaluate_boxes2d
from runtime.preprocess import images_to_tensor
from runtime.scene import CLASSES
from train.data import build_cache, load_cached, photometric
from train.detector2d import (
    Detector2DConfig,
    Detector2DHead,
    count_parameters,
    detector2d_loss,
    make_targets,
    stack_targets,
)

DECODE_MAX = 32  # boxes kept per frame when scoring AP (more than any frame's objects)
EVAL_THRESHOLD = 0.02  # the least score AP sees


@dataclass(frozen=True)
class FitConfig:
    """A run of the 2D head. base: the checkpoint whose frozen image stage feeds it."""

    data: str = "data/synth"
    base: str = "models/scatterdet-synth-train/model.safetensors"
    out: str = "runs/det2d"
    steps: int = 4000
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    box_weight: float = 5.0
    eval_every: int = 500
    log_every: int = 50
    seed: int = 0
    threads: int = 2
    train_scenes: int = 0  # 0: all
    val_scenes: int = 0
    head: dict[str, Any] | None = None
    extra_data: tuple[str, ...] = ()  # datasets whose train scenes are all added to training
    train_frames_per_scene: int = 0  # at most this many training frames a scene, evenly spaced
    init: str = ""  # a head's weights to start from ("": from scratch)
    probe: tuple[str, ...] = ()  # datasets whose train scenes are scored at every evaluation,
    # logged beside val and never used to choose the checkpoint


@dataclass
class FrameSet:
    """Frames at network resolution with the frozen encoder's features and their targets.

    images: (N, H, W, 3) uint8; features: (N, C, h, w) float16; boxes/labels: per frame the
    ground-truth 2D boxes (network pixels) and class ids."""

    images: np.ndarray
    features: np.ndarray
    boxes: list[np.ndarray]
    labels: list[np.ndarray]


def _mirror(image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) image and (M, 4) boxes mirrored left-right."""
    w = image.shape[1]
    b = boxes.copy()
    b[:, [0, 2]] = w - boxes[:, [2, 0]]
    return np.ascontiguousarray(image[:, ::-1]), b


@torch.no_grad()
def encode_frames(image_stage: torch.nn.Module, images: np.ndarray, batch: int = 64
                  ) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, C, h, w) float16 encoder features (eval mode)."""
    out = []
    for i in range(0, len(images), batch):
        x = torch.from_numpy(images_to_tensor(images[i:i + batch]))
        out.append(image_stage.encoder(x).numpy().astype(np.float16))
    return np.concatenate(out)


def _frame_count(path: Path) -> int:
    """Frames of a cached scene, from its per-frame box counts alone (the images unread)."""
    with np.load(path) as z:
        return len(z["counts"])


def spaced_frames(count: int, limit: int) -> np.ndarray:
    """Indices of at most ``limit`` of ``count`` frames, evenly spaced from the first (all
    with 0): frame ``i * count // limit`` for i < limit."""
    if limit <= 0 or count <= limit:
        return np.arange(count)
    return np.arange(limit) * count // limit


def frame_set(files: Sequence[Path], image_stage: torch.nn.Module, *, augment: bool,
              rng: np.random.Generator, desc: str, frames_per_scene: int = 0) -> FrameSet:
    """The frames of the cached scenes ``files`` (at most ``frames_per_scene`` a scene, evenly
    spaced; 0: all; with ``augment`` also a mirrored, photometrically changed copy of each)
    with their encoder features. Scenes are read and encoded one at a time into arrays
    allocated once: 90,000 frames take 12 GB, with no second copy on the way."""
    copies = 2 if augment else 1
    total = copies * sum(len(spaced_frames(_frame_count(p), frames_per_scene)) for p in files)
    images: np.ndarray | None = None
    feats: np.ndarray | None = None
    boxes: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    pos = 0
    for path in tqdm(files, desc=f"encode {desc}", unit="scene"):
        s = load_cached(path)
        chunk = []
        for i in spaced_frames(s.num_frames, frames_per_scene):
            chunk.append(s.images[i])
            boxes.append(s.boxes[i].astype(np.float32))
            labels.append(s.labels[i].astype(np.int64))
            if augment:
                img, b = _mirror(photometric(s.images[i], rng), s.boxes[i].astype(np.float32))
                chunk.append(img)
                boxes.append(b)
                labels.append(s.labels[i].astype(np.int64))
        stack = np.stack(chunk)
        f = encode_frames(image_stage, stack)
        if images is None or feats is None:
            images = np.empty((total, *stack.shape[1:]), np.uint8)
            feats = np.empty((total, *f.shape[1:]), np.float16)
        images[pos:pos + len(stack)] = stack
        feats[pos:pos + len(stack)] = f
        pos += len(stack)
    if images is None or feats is None or pos != total:
        raise ValueError(f"{desc}: {pos} frames encoded, {total} expected")
    return FrameSet(images, feats, boxes, labels)


@torch.no_grad()
def predict(head: Detector2DHead, frames: FrameSet, score_threshold: float = EVAL_THRESHOLD,
            max_per_frame: int = DECODE_MAX, batch: int = 128) -> list[FrameBoxes]:
    """The head's decoded detections of every frame (the runtime's decoding)."""
    head.eval()
    out: list[FrameBoxes] = []
    for i in range(0, len(frames.images), batch):
        x = torch.from_numpy(images_to_tensor(frames.images[i:i + batch]))
        f = torch.from_numpy(frames.features[i:i + batch].astype(np.float32))
        heat, boxes = head(x, f)
        out.extend(decode_boxes2d(heat.numpy(), boxes.numpy(), score_threshold, max_per_frame,
                                  image_size=head.cfg.image_size))
    return out


def _channels_last(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(array).contiguous(memory_format=torch.channels_last)


def ap_report(pred: Sequence[FrameBoxes], frames: FrameSet) -> dict[str, Any]:
    """AP at 2D IoU 0.5 (and 0.75) per class over the frames."""
    rep = evaluate_boxes2d(pred, list(zip(frames.boxes, frames.labels)), CLASSES,
                           iou_thresholds=(0.5, 0.75))
    r50, r75 = rep.results
    return {
        "mAP@0.5": r50.mean_ap, "mAP@0.75": r75.mean_ap, "recall@0.5": r50.mean_recall,
        "per_class_ap@0.5": {c: a for c, a in zip(CLASSES, r50.ap)},
        "num_ground_truth": dict(zip(CLASSES, rep.num_ground_truth)),
    }


def _load_base(base: str) -> tuple[torch.nn.Module, Any]:
    from export.checkpoint import load_model

    model = load_model(base)
    return model.image.eval(), model.cfg


def save_fp16(head: Detector2DHead, path: Path) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().to(torch.float16).contiguous() for k, v in
               head.state_dict().items() if v.dtype.is_floating_point}
              | {k: v for k, v in head.state_dict().items() if not v.dtype.is_floating_point},
              str(path))


def load_head(path: str | Path, cfg: Detector2DConfig) -> Detector2DHead:
    """A head in eval mode with the (float16 or float32) weights of ``path``."""
    from safetensors.torch import load_file

    head = Detector2DHead(cfg)
    state = load_file(str(path))
    ref = head.state_dict()
    head.load_state_dict({k: v.to(ref[k].dtype) for k, v in state.items()})
    return head.eval()


def fit(cfg: FitConfig, progress: bool = True) -> dict[str, Any]:
    """Train the head; returns the final metrics (also written to ``<out>/metrics.json``)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    image_stage, model_cfg = _load_base(cfg.base)
    hcfg = Detector2DConfig.from_dict({
        "num_classes": len(model_cfg.classes), "feature_channels": model_cfg.feature_channels,
        "stride": model_cfg.feature_stride, "image_size": tuple(model_cfg.image_size),
        **(cfg.head or {})})
    (out / "config.json").write_text(json.dumps({"fit": asdict(cfg), "head": hcfg.to_dict()},
                                                indent=2))
    data = Path(cfg.data)
    t0 = time.perf_counter()
    splits: dict[str, list[Path]] = {}
    for split, limit in (("train", cfg.train_scenes), ("val", cfg.val_scenes)):
        cache = build_cache(data, split, model_cfg)
        files = sorted(cache.glob("*.npz"))
        if limit:
            files = files[:limit]
        splits[split] = files

    def train_scenes_of(dataset: str, flag: str) -> list[Path]:
        files = sorted(build_cache(Path(dataset), "train", model_cfg).glob("*.npz"))
        if not files:
            raise ValueError(f"{dataset}: no train scenes ({flag})")
        return files

    for extra in cfg.extra_data:
        splits["train"] += train_scenes_of(extra, "--extra-data")
    train = frame_set(splits["train"], image_stage, augment=True, rng=rng, desc="train",
                      frames_per_scene=cfg.train_frames_per_scene)
    val = frame_set(splits["val"], image_stage, augment=False, rng=rng, desc="val")
    probes = {name: frame_set(train_scenes_of(name, "--probe"), image_stage, augment=False,
                              rng=rng, desc=f"probe {name}") for name in cfg.probe}
    cache_s = time.perf_counter() - t0
    head = load_head(cfg.init, hcfg) if cfg.init else Detector2DHead(hcfg)
    head = head.to(memory_format=torch.channels_last)  # 10% faster here
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 200) * 0.5 * (1 + math.cos(math.pi * s / cfg.steps)))
    log = (out / "log.jsonl").open("w")
    log.write(json.dumps({"event": "start", "train_frames": len(train.images),
                          "val_frames": len(val.images), "parameters": count_parameters(head),
                          "cache_s": round(cache_s, 1)}) + "\n")
    best: dict[str, Any] = {"mAP@0.5": -1.0}
    ema: dict[str, float] = {}
    n = len(train.images)
    order = rng.permutation(n)
    pos = 0
    bar = tqdm(range(cfg.steps), desc="train-2d", disable=not progress)
    t_train = time.perf_counter()
    for step in bar:
        if pos + cfg.batch > n:
            order, pos = rng.permutation(n), 0
        idx = np.sort(order[pos:pos + cfg.batch])
        pos += cfg.batch
        head.train()
        # made per step (12 ms for 64 frames): 90,000 frames' targets would hold 6 GB
        t = stack_targets([make_targets(train.boxes[i], train.labels[i], hcfg) for i in idx])
        loss, parts = detector2d_loss(
            head, _channels_last(images_to_tensor(train.images[idx])),
            _channels_last(train.features[idx].astype(np.float32)),
            torch.from_numpy(t["heat"]), torch.from_numpy(t["boxes"]),
            torch.from_numpy(t["weight"]), torch.from_numpy(t["num_objects"]),
            box_weight=cfg.box_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 10.0)
        opt.step()
        sched.step()
        for k, v in parts.items():
            ema[k] = v if k not in ema else 0.98 * ema[k] + 0.02 * v
        if (step + 1) % cfg.log_every == 0:
            log.write(json.dumps({"step": step + 1, "lr": sched.get_last_lr()[0],
                                  **{k: round(v, 4) for k, v in ema.items()},
                                  "s": round(time.perf_counter() - t_train, 1)}) + "\n")
            log.flush()
            bar.set_postfix({k: f"{v:.3f}" for k, v in ema.items()})
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            rep = ap_report(predict(head, val), val)
            probe_maps = {name: ap_report(predict(head, f), f)["mAP@0.5"]
                          for name, f in probes.items()}
            log.write(json.dumps({"step": step + 1, "eval": rep}
                                 | ({"probe_mAP@0.5": probe_maps} if probe_maps else {}))
                      + "\n")
            log.flush()
            if rep["mAP@0.5"] > best["mAP@0.5"]:
                best = {**rep, "step": step + 1}
                save_fp16(head, out / "detector2d.safetensors")
    log.close()
    # the shipped weights are float16: score what ships
    final = load_head(out / "detector2d.safetensors", hcfg)
    rep = ap_report(predict(final, val), val)
    metrics = {"val": rep, **({"probe": {name: ap_report(predict(final, f), f)
                                         for name, f in probes.items()}} if probes else {}),
               "best_step": best.get("step"), "train_frames": len(train.images),
               "val_frames": len(val.images), "parameters": count_parameters(final),
               "train_s": round(time.perf_counter() - t_train, 1), "cache_s": round(cache_s, 1),
               "head": hcfg.to_dict()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
