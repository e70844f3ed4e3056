"""Stage 3 on frozen image and point stages: their outputs computed once, reused every step.

After stages 1-2 the image stage (depth, features, surface-filter convolutions) and the point
stage (multi-view aggregation, surface filter) can be frozen; stage 3 then trains only the
sparse U-Net and the VoteNet head, and everything before the backbone is the same function of
(scene, keyframe draw, 2D-box draw). The bank holds, per training scene, ``draws`` such
samples: the scattered points, their aggregated, surface-weighted features, their geometry and
the scene's ground truth, all in the scene's own frame. A training step takes a few of them,
moves each into a random world (:func:`train.data.world_augmentation`: the aggregated image
features do not depend on the world frame, the points, the geometry vectors and the boxes
turn with it) and runs :meth:`train.model.ScatterDet.forward_points`. That turns a stage-3 step
from an image encoder, a point stage and their backward over 32 frames into a backbone and a
head (measured in docs/MODEL.md, "The recipe").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from runtime.boxes import move_boxes
from runtime.geometry import rotate_geometry
from runtime.mvdepth import multiview_depth
from runtime.preprocess import images_to_tensor
from train.config import TrainConfig
from train.data import CachedScene, make_sample, world_augmentation
from train.model import ScatterDet
from train.predicted_boxes import with_predicted

BANK_VERSION = 1


@dataclass(frozen=True, eq=False)
class BankDraw:
    """One cached draw of a scene, in the scene's own world frame.

    points: (P, 3) float32 metres; features: (P, D) float16, the point stage's output
    (surface-weighted); geometry: (P, 6) float16 or None; gt_boxes: (M, 7) float64;
    gt_labels: (M,) int64; boxes: whether the draw was scattered inside 2D boxes.
    """

    points: np.ndarray
    features: np.ndarray
    geometry: np.ndarray | None
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    boxes: bool
    predicted: bool = False  # scattered inside the bundle's predicted 2D boxes


@torch.no_grad()
def compute_draws(model: ScatterDet, scene: CachedScene, cfg: TrainConfig,
                  rng: np.random.Generator, with_boxes: Sequence[bool],
                  predicted: CachedScene | None = None,
                  use_predicted: Sequence[bool] = ()) -> list[BankDraw]:
    """Keyframe and 2D-box draws of ``scene`` through the frozen image and point stages, with
    the trainer's box augmentation (or no 2D boxes, where ``with_boxes`` says False) and no
    world motion. Where ``use_predicted`` says True the draw takes ``predicted``'s boxes (the
    scene with a 2D detector's boxes, ``train.predicted_boxes.with_predicted``) as they are,
    unaugmented. The image stage runs once over all of the scene's frames; each draw takes
    its keyframes' maps from that."""
    t = model._t
    maps = [a.cpu() for a in model.image(t(images_to_tensor(scene.images)))]
    depth_all, _, feats_all, sfeats_all = maps  # (N, 1, h, w), ..., (N, C, h, w), (N, Cs, h, w)
    glue = model.glue.with_point_budget(cfg.train_max_points)
    sweep = None if cfg.oracle_depth else cfg.multiview_depth_params()
    out = []
    flags = list(use_predicted) or [False] * len(with_boxes)
    for use_boxes, pred in zip(with_boxes, flags, strict=True):
        if pred and (predicted is None or not use_boxes):
            raise ValueError(f"{scene.scene_id}: a predicted-box draw needs 2D boxes and the "
                             "scene's predicted ones")
        if pred:
            sample = make_sample(predicted, cfg.keyframes, rng,  # type: ignore[arg-type]
                                 cfg=cfg.model, rotation=0.0)
        else:
            sample = make_sample(scene, cfg.keyframes, rng, cfg=cfg.model,
                                 no_box_fraction=0.0 if use_boxes else 1.0,
                                 jitter=cfg.box_jitter, drop=cfg.box_drop,
                                 spurious=cfg.box_spurious, rotation=0.0)
        keys = torch.from_numpy(sample.frames)
        scatter = (sample.depth if cfg.oracle_depth
                   else depth_all[keys].squeeze(1).numpy())
        if sweep is not None:  # the runtime's plane sweep over the draw's keyframes
            scatter = multiview_depth(scatter, sample.images, sample.K, sample.poses,
                                      sweep).depth
        pin, pf, _ = model.point_stage(sample, scatter, feats_all[keys].to(model.device),
                                       sfeats_all[keys].to(model.device), rng, glue)
        pf_np = (np.zeros((0, model.cfg.point_channels), np.float16) if pf is None
                 else pf.cpu().numpy().astype(np.float16))
        geom = None if pin.geometry is None else pin.geometry.astype(np.float16)
        out.append(BankDraw(points=pin.points, features=pf_np, geometry=geom,
                            gt_boxes=sample.gt_boxes, gt_labels=sample.gt_labels,
                            boxes=sample.boxes is not None, predicted=pred))
    return out


def _save(path: Path, draws: Sequence[BankDraw]) -> None:
    arrays: dict[str, np.ndarray] = {"version": np.array(BANK_VERSION)}
    for i, d in enumerate(draws):
        arrays[f"{i}_points"] = d.points
        arrays[f"{i}_features"] = d.features
        if d.geometry is not None:
            arrays[f"{i}_geometry"] = d.geometry
        arrays[f"{i}_gt_boxes"] = d.gt_boxes
        arrays[f"{i}_gt_labels"] = d.gt_labels
        arrays[f"{i}_boxes"] = np.array(d.boxes)
        if d.predicted:
            arrays[f"{i}_predicted"] = np.array(True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _load(path: Path, with_boxes: Sequence[bool], use_predicted: Sequence[bool] = ()
          ) -> list[BankDraw] | None:
    """The draws stored at ``path`` when they are the ones asked for (their count, which of
    them scatter inside 2D boxes and which inside predicted ones), else None."""
    draws = len(with_boxes)
    try:
        z = np.load(path)
    except (OSError, ValueError):
        return None
    if int(z["version"]) != BANK_VERSION or f"{draws - 1}_points" not in z:
        return None
    if [bool(z[f"{i}_boxes"]) for i in range(draws)] != list(with_boxes):
        return None
    stored = [f"{i}_predicted" in z for i in range(draws)]
    if stored != (list(use_predicted) or [False] * draws):
        return None
    out = []
    for i in range(draws):
        out.append(BankDraw(
            points=z[f"{i}_points"], features=z[f"{i}_features"],
            geometry=z[f"{i}_geometry"] if f"{i}_geometry" in z else None,
            gt_boxes=z[f"{i}_gt_boxes"], gt_labels=z[f"{i}_gt_labels"],
            boxes=bool(z[f"{i}_boxes"]), predicted=stored[i]))
    return out


def bank_folder(cfg: TrainConfig, run: Path) -> Path:
    """Where a run's cached draws live: ``cfg.bank_dir``, else the run directory's bank/."""
    return Path(cfg.bank_dir) if cfg.bank_dir else run / "bank"


def read_draws(path: Path) -> list[BankDraw]:
    """Every draw of one bank file, whatever its draw layout (for inspection tools; the
    trainer's :func:`build_bank` checks the layout against its config instead)."""
    with np.load(path) as z:
        n = sum(1 for k in z.files if k.endswith("_points"))
        with_boxes = [bool(z[f"{i}_boxes"]) for i in range(n)]
        predicted = [f"{i}_predicted" in z for i in range(n)]
    return _load(path, with_boxes, predicted) or []


def build_bank(model: ScatterDet, scenes: Sequence[CachedScene], cfg: TrainConfig,
               folder: Path, progress: bool = True, shard: tuple[int, int] = (0, 1)
               ) -> list[list[BankDraw]]:
    """``cfg.cache_draws`` draws per scene, computed with ``model``'s frozen stages or read
    back from ``folder`` (one .npz per scene; a run directory's ``bank/``, valid for the
    weights the run's stage 3 starts from). The last ``round(draws * no_box_fraction)`` draws
    of every scene scatter whole images (no 2D boxes), the others use the augmented boxes.
    ``shard=(k, n)`` computes only scenes ``i % n == k`` (the others are left out of the
    answer): n processes fill one folder side by side, each file the same as one run's.
    The last ``cfg.bank_predicted_draws`` of the draws with boxes take the 2D detector's
    boxes stored in ``cfg.bank_predicted_boxes`` (``train.predicted_boxes``)."""
    n_boxes = cfg.cache_draws - int(round(cfg.cache_draws * cfg.no_box_fraction))
    with_boxes = [k < n_boxes for k in range(cfg.cache_draws)]
    n_pred = cfg.bank_predicted_draws
    if n_pred and (n_pred > n_boxes or not cfg.bank_predicted_boxes):
        raise ValueError(f"bank_predicted_draws {n_pred} needs bank_predicted_boxes and at "
                         f"most the {n_boxes} draws with boxes")
    use_predicted = [n_boxes - n_pred <= k < n_boxes for k in range(cfg.cache_draws)]
    folder.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    bank: list[list[BankDraw]] = []
    try:
        for i, scene in enumerate(tqdm(scenes, desc="feature bank", unit="scene",
                                       disable=not progress)):
            if i % shard[1] != shard[0]:
                continue
            path = folder / f"{scene.scene_id}.npz"
            draws = _load(path, with_boxes, use_predicted) if path.exists() else None
            if draws is None:
                rng = np.random.default_rng([cfg.seed, 7, i])
                predicted = (with_predicted(scene, Path(cfg.bank_predicted_boxes))
                             if n_pred else None)
                draws = compute_draws(model, scene, cfg, rng, with_boxes, predicted,
                                      use_predicted)
                _save(path, draws)
            bank.append(draws)
    finally:
        model.train(was_training)
    return bank


def pick_draw(draws: Sequence[BankDraw], no_box_share: float, rng: np.random.Generator
              ) -> BankDraw | None:
    """One of a scene's cached draws: uniformly (``no_box_share`` < 0), else a draw without 2D
    boxes with probability ``no_box_share`` (uniformly among those; when the scene has no
    draw of the kind picked, among the others). Draws without a point (2D boxes that cover
    no valid depth, a 2D detector that found nothing) teach nothing and are never picked;
    None when the scene has no other."""
    if no_box_share > 1:
        raise ValueError(f"bank_no_box_share must be in [0, 1] (or -1), got {no_box_share!r}")
    draws = [d for d in draws if len(d.points)]
    if not draws:
        return None
    if no_box_share < 0:
        return draws[int(rng.integers(len(draws)))]
    want_boxes = bool(rng.random() >= no_box_share)
    pool = [d for d in draws if d.boxes == want_boxes] or list(draws)
    return pool[int(rng.integers(len(pool)))]


def moved_draw(model: ScatterDet, draw: BankDraw, cfg: TrainConfig, rng: np.random.Generator
               ) -> tuple[np.ndarray, torch.Tensor, np.ndarray | None, np.ndarray]:
    """A cached draw moved into a random world (:func:`train.data.world_augmentation`):
    points (P, 3) float32, features (P, D) tensor, geometry (P, 6) or None, gt boxes (M, 7)."""
    M = world_augmentation(rng, cfg.world_rotation, cfg.world_flip)
    points = (draw.points.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32)
    geom = None if draw.geometry is None else rotate_geometry(draw.geometry, M[:3, :3])
    return (points, model._t(draw.features.astype(np.float32)), geom,
            move_boxes(draw.gt_boxes, M))


def bank_step(model: ScatterDet, draw: BankDraw, cfg: TrainConfig,
              rng: np.random.Generator) -> tuple[torch.Tensor, dict[str, float]]:
    """The stage-3 loss of one cached draw moved into a random world."""
    points, feats, geom, gt_boxes = moved_draw(model, draw, cfg, rng)
    loss, parts, _, _ = model.forward_points(points, feats, geom, gt_boxes, draw.gt_labels)
    parts["points"] = float(len(points))
    return loss, parts
