"""The paper's three-stage schedule (Sec. 4.2): (1) depth, (2) depth + surface filter from
(1), (3) everything from (2); Adam at 5e-4. An optional fourth stage ``recon`` trains the
reconstruction head on the frozen detector (``train/recon.py``; needs ``shape_library``).
CPU or CUDA with the same command, a progress
bar with the losses, safetensors checkpoints (never pickle), resumable, and the run's config
and log beside its checkpoints.

Run directory::

    config.json            the TrainConfig (with the mean sizes measured on the train split)
    log.jsonl              one line per logged step: stage, step, losses, seconds
    last.safetensors       weights + optimiser state of the latest checkpoint
    state.json             which stage and step last.safetensors holds
    snapshots/<stage>_<step>.safetensors  weights every ``snapshot_every`` steps, with the
                           run's training hours in their metadata (the learning curve,
                           ``scripts/learning_curve.py``)
    <stage>.safetensors    the weights at the end of each stage
    model.safetensors      the final weights (= detect.safetensors)
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from train.config import ModelConfig, StageConfig, TrainConfig
from train.data import (
    CachedScene,
    Sample,
    build_cache,
    class_mean_sizes,
    load_split,
    make_sample,
    photometric,
)
from train.model import ForwardOutput, ScatterDet, train_only


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(name)


def depth_batch(scenes: Sequence[CachedScene], n: int, rng: np.random.Generator,
                jitter: bool = False) -> Sample:
    """A stage-1 batch: ``n`` random frames from random scenes (poses are not used), each
    mirrored with probability 1/2 and, with ``jitter``, given a random look
    (:func:`train.data.photometric`)."""
    picks = [(int(rng.integers(len(scenes))), 0) for _ in range(n)]
    imgs, deps = [], []
    for si, _ in picks:
        s = scenes[si]
        fi = int(rng.integers(s.num_frames))
        img = s.images[fi]
        dep = s.depth[fi]
        if rng.random() < 0.5:  # horizontal flip: depth is invariant to it
            img = img[:, ::-1]
            dep = dep[:, ::-1]
        imgs.append(img)
        deps.append(dep)
    if jitter:  # after the frames are drawn: the same rng state picks the same frames
        imgs = [photometric(np.ascontiguousarray(img), rng) for img in imgs]
    from runtime.preprocess import images_to_tensor

    images = images_to_tensor(np.stack(imgs))
    empty = np.zeros((0, 4, 4))
    return Sample(images=images, depth=np.ascontiguousarray(np.stack(deps)), K=scenes[0].K,
                  poses=empty, boxes=None, labels=None, gt_boxes=np.zeros((0, 7)),
                  gt_labels=np.zeros(0, np.int64), surface=np.zeros((0, 3), np.float32))


def _optimizer_tensors(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {}
    for i, (pid, st) in enumerate(opt.state_dict()["state"].items()):
        for k, v in st.items():
            t = v if torch.is_tensor(v) else torch.tensor(v)
            out[f"opt.{pid}.{k}"] = t.detach().cpu().contiguous()
        del i
    return out


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    sd["state"] = state
    opt.load_state_dict(sd)


def save_checkpoint(path: Path, model: ScatterDet, opt: torch.optim.Optimizer | None = None,
                    metadata: dict[str, str] | None = None) -> None:
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if opt is not None:
        tensors.update(_optimizer_tensors(opt))
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata={"format": "scatterdet-checkpoint/1", **(metadata or {})})
    tmp.replace(path)


def load_weights(model: ScatterDet, path: Path, opt: torch.optim.Optimizer | None = None,
                 strict: bool = True) -> None:
    """Load a checkpoint's weights (and optimiser state). strict=False (for ``init``) takes
    every tensor whose name and shape match and leaves the rest as initialised, except that a
    matrix that has grown only in its columns (a linear layer given more input channels, such
    as the backbone's stem when centroid offsets are appended to its input) takes the
    checkpoint's columns first and zeros after them, so the widened model starts out computing
    what the checkpoint did."""
    if not Path(path).exists():
        raise ValueError(f"{path}: no such checkpoint")
    tensors = load_file(str(path))
    weights = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    if not strict:
        own = model.state_dict()
        widened = {}
        for k, v in weights.items():
            o = own.get(k)
            if (o is not None and o.ndim == 2 and v.ndim == 2 and o.shape[0] == v.shape[0]
                    and o.shape[1] > v.shape[1]):
                w = torch.zeros_like(o)
                w[:, :v.shape[1]] = v
                widened[k] = w
        weights = {k: v for k, v in weights.items() if k in own and own[k].shape == v.shape}
        weights.update(widened)
    missing, unexpected = model.load_state_dict(weights, strict=False)
    if strict and unexpected:
        raise ValueError(f"{path}: unexpected weights {unexpected[:5]}")
    if strict and missing:
        raise ValueError(f"{path}: missing weights {missing[:5]}")
    if opt is not None:
        opt_t = {k: v for k, v in tensors.items() if k.startswith("opt.")}
        if opt_t:
            _load_optimizer(opt, opt_t)


def with_class_hulls(model_cfg: ModelConfig, cfg: TrainConfig) -> ModelConfig:
    """``model_cfg`` with the refinement's class hulls from the shape library when
    ``cfg.refine_hulls`` asks for them (``train.shape_library.class_hulls``), else itself."""
    if not cfg.refine_hulls:
        return model_cfg
    if model_cfg.refine is None:
        raise ValueError("refine_hulls needs the multi-view refinement (model.refine, e.g. {})")
    if not cfg.shape_library:
        raise ValueError("refine_hulls needs shape_library (a `scatterdet shape-decoder` run "
                         "directory): the hulls come from its training objects")
    from train.shape_library import ShapeLibrary, class_hulls

    lib = ShapeLibrary.load(Path(cfg.shape_library) / "library_train.npz")
    hulls = class_hulls(lib, len(model_cfg.classes), cfg.refine_hulls)
    return dataclasses.replace(model_cfg, refine={**model_cfg.refine, "hulls": hulls})


def _lr_at(stage: StageConfig, step: int) -> float:
    """Adam at the stage's rate, a short warm-up, cosine decay to 10% over the stage."""
    warm = min(50, stage.steps // 10)
    if step < warm:
        return stage.lr * (step + 1) / warm
    t = (step - warm) / max(stage.steps - warm, 1)
    return stage.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


def train(cfg: TrainConfig, device: str = "auto", resume: bool = True,
          progress: bool = True) -> Path:
    """Run (or resume) every stage of ``cfg``; returns the final weights' path."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = pick_device(device)
    data = Path(cfg.data)
    cache = build_cache(data, "train", cfg.model)
    scenes = load_split(cache)
    saved = out / "config.json"
    if resume and saved.exists():
        cfg = TrainConfig.load(saved)
    else:
        if any(s.name == "recon" for s in cfg.stages):  # the shape library fixes the decoder
            from train.recon import recon_config

            cfg = recon_config(cfg)
        model_cfg = dataclasses.replace(cfg.model, mean_sizes=class_mean_sizes(scenes))
        cfg = dataclasses.replace(cfg, model=with_class_hulls(model_cfg, cfg))
        cfg.save(saved)
    torch.manual_seed(cfg.seed)
    model = ScatterDet(cfg.model).to(dev)
    if cfg.init:
        load_weights(model, Path(cfg.init), strict=False)
    state_path = out / "state.json"
    state = json.loads(state_path.read_text()) if resume and state_path.exists() else {}
    log = (out / "log.jsonl").open("a")
    try:
        for si, stage in enumerate(cfg.stages):
            done = out / f"{stage.name}.safetensors"
            if resume and done.exists():
                if si == len(cfg.stages) - 1 or not (out / f"{cfg.stages[si + 1].name}"
                                                     ".safetensors").exists():
                    load_weights(model, done)
                continue
            _run_stage(model, cfg, stage, scenes, out, state, log, progress)
            save_checkpoint(done, model)
            state = {}
            state_path.unlink(missing_ok=True)  # the stage checkpoint supersedes it
    finally:
        log.close()
    final = out / "model.safetensors"
    save_checkpoint(final, model)
    return final


def _as_pair(out: ForwardOutput) -> tuple[torch.Tensor, dict[str, float]]:
    return out.loss, out.parts


def _sample_loss(model: ScatterDet, cfg: TrainConfig, stage: StageConfig, sample: Sample,
                 targets: Any, rng: np.random.Generator,
                 reference: torch.nn.Module | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of one sample of images: the recon head's (``targets`` given) or the stage's
    (with the features' drift from ``reference``, an encoder, under ``cfg.feature_anchor``)."""
    if targets is not None:
        from train.recon import recon_forward

        return _as_pair(recon_forward(model, sample, targets, rng,
                                      max_points=cfg.train_max_points))
    return _as_pair(model.forward_sample(sample, stage.name, rng, oracle_depth=cfg.oracle_depth,
                                         max_points=cfg.train_max_points,
                                         reference=reference, anchor=cfg.feature_anchor,
                                         log_weight=cfg.depth_log_weight))


def _run_stage(model: ScatterDet, cfg: TrainConfig, stage: StageConfig,
               scenes: list[CachedScene], out: Path, state: dict, log, progress: bool) -> None:
    recon = stage.name == "recon"  # the fourth stage: shape-code head, detector frozen
    # stage 3 (and recon) on the frozen image and point stages' cached outputs
    cached = stage.name in ("detect", "recon") and cfg.cache_draws > 0
    head_only = stage.name == "depth" and cfg.depth_head_only
    anchored = stage.name == "depth" and cfg.feature_anchor > 0
    if anchored and head_only:
        raise ValueError("feature_anchor trains the encoder, depth_head_only freezes it: set "
                         "one of them")
    params: list[torch.nn.Parameter] = []
    targets: dict = {}
    for p in model.parameters():  # a depth-head-only stage before this one froze the rest
        p.requires_grad_(True)
    if recon:
        from train.recon import recon_bank_forward, recon_setup

        params, targets = recon_setup(model, cfg, scenes)
    elif cached:  # stage 3: the backbone and the head train
        params = [*model.backbone.parameters(), *model.proposal.parameters()]
    elif head_only:  # the encoder's BatchNorm statistics stay those the 3D stages know
        params = train_only(model, model.image.depth)
    elif anchored:  # the encoder and the depth head, held near the encoder as it is now
        params = train_only(model, model.image.encoder, model.image.depth)
    else:
        params = list(model.parameters())
    # the encoder this stage starts from, before a resumed run loads its last checkpoint
    reference = None
    if anchored:
        import copy

        reference = copy.deepcopy(model.image.encoder).eval()
        for p in reference.parameters():
            p.requires_grad_(False)
    opt = torch.optim.Adam(params, lr=stage.lr)
    start = 0
    if state.get("stage") == stage.name and (out / "last.safetensors").exists():
        load_weights(model, out / "last.safetensors", opt)
        start = int(state["step"])
    bank = None
    if cached:
        from train.feature_bank import bank_folder, bank_step, build_bank, pick_draw

        # the bank is a function of the weights stage 3 starts from: a resumed run has them
        # back from last.safetensors (frozen parts unchanged), and reads the bank it wrote
        bank = build_bank(model, scenes, cfg, bank_folder(cfg, out), progress=progress)
        # a scene whose every draw is empty (2D boxes over no valid depth) teaches nothing:
        # scenes are drawn among the others (all of them, the same draws, in a bank without)
        usable = [i for i, draws in enumerate(bank) if any(len(d.points) for d in draws)]
        if not usable:
            raise ValueError(f"{bank_folder(cfg, out)}: no scene of the feature bank has a "
                             "draw with points")
    # crc32, not hash(): str hashes change between processes, and a resumed run must draw
    # the same samples
    rng = np.random.default_rng([cfg.seed, zlib.crc32(stage.name.encode()), start])
    model.train(not (recon or cached or head_only or anchored))
    if head_only or anchored:
        model.image.depth.train()
    if anchored:
        model.image.encoder.train()
    if recon:
        model.shape_head.train()
    elif cached:
        model.backbone.train()
        model.proposal.train()
    if (stage.name != "depth" and cfg.freeze_image_bn) or anchored:
        for m in model.image.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
    bar = tqdm(range(start, stage.steps), initial=start, total=stage.steps,
               desc=f"{stage.name:>7}", disable=not progress, dynamic_ncols=True)
    avg: dict[str, float] = {}
    t0 = time.perf_counter()
    # training seconds of this stage before this process (a resumed run goes on counting)
    before = float(state.get("seconds", 0.0)) if state.get("stage") == stage.name else 0.0
    batch = 1 if stage.name == "depth" else max(1, cfg.batch_scenes)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _lr_at(stage, step)
        losses: list[torch.Tensor] = []
        step_parts: list[dict[str, float]] = []
        for _ in range(batch):
            if stage.name == "depth":
                frames = depth_batch(scenes, cfg.depth_batch, rng, cfg.photometric)
                loss, p = _sample_loss(model, cfg, stage, frames, None, rng, reference)
            else:
                draw = None
                if bank is not None:
                    scene_index = usable[int(rng.integers(len(usable)))]
                    draw = pick_draw(bank[scene_index], cfg.bank_no_box_share, rng)
                else:
                    scene_index = int(rng.integers(len(scenes)))
                scene = scenes[scene_index]
                tgt = targets[scene.scene_id] if recon else None
                if draw is not None:
                    loss, p = (_as_pair(recon_bank_forward(model, draw, cfg, tgt, rng)) if recon
                               else bank_step(model, draw, cfg, rng))
                else:
                    # no mirror here: a mirrored pose is no rigid camera (the scattering refuses
                    # it); cached draws (train.feature_bank) are mirrored as points instead
                    sample = make_sample(scene, cfg.keyframes, rng, cfg=cfg.model,
                                         no_box_fraction=cfg.no_box_fraction,
                                         jitter=cfg.box_jitter, drop=cfg.box_drop,
                                         spurious=cfg.box_spurious, rotation=cfg.world_rotation)
                    loss, p = _sample_loss(model, cfg, stage, sample, tgt, rng)
            losses.append(loss)
            step_parts.append(p)
        total = torch.stack(losses).mean()
        opt.zero_grad(set_to_none=True)
        if total.requires_grad:
            total.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()
        merged: dict[str, list[float]] = {}
        for p in step_parts:
            for k, v in p.items():
                merged.setdefault(k, []).append(v)
        parts = {"loss": float(total.detach()),
                 **{k: float(np.mean(v)) for k, v in merged.items()}}
        for k, v in parts.items():
            avg[k] = v if k not in avg else 0.9 * avg[k] + 0.1 * v
        shown = ("loss", "depth_l1", "depth_log_l1", "anchor", "surface", "vote", "objectness",
                 "center", "code", "occ")
        bar.set_postfix({k: f"{avg[k]:.3g}" for k in shown if k in avg})
        if (step + 1) % cfg.log_every == 0 or step + 1 == stage.steps:
            rec = {"stage": stage.name, "step": step + 1, "lr": _lr_at(stage, step),
                   "seconds": round(time.perf_counter() - t0, 2),
                   "stage_seconds": round(before + time.perf_counter() - t0, 2),
                   **{k: round(v, 5) for k, v in avg.items()}}
            log.write(json.dumps(rec) + "\n")
            log.flush()
        if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < stage.steps:
            save_checkpoint(out / "last.safetensors", model, opt)
            (out / "state.json").write_text(json.dumps(
                {"stage": stage.name, "step": step + 1,
                 "seconds": round(before + time.perf_counter() - t0, 2)}))
        if cfg.snapshot_every and (step + 1) % cfg.snapshot_every == 0:
            snap = out / "snapshots"
            snap.mkdir(exist_ok=True)
            save_checkpoint(snap / f"{stage.name}_{step + 1:06d}.safetensors", model,
                            metadata={"stage": stage.name, "step": str(step + 1),
                                      "stage_seconds": f"{before + time.perf_counter() - t0:.1f}"})
    bar.close()
