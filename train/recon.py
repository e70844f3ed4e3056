"""Training stage ``recon`` (the fourth stage): the shape-code head on a frozen detector.

The detector runs its ``detect`` forward without gradients (eval mode: BatchNorm on running
statistics, as deployed); the positive proposals (base vote within ``losses.NEAR`` of a
ground-truth centre, VoteNet's rule) feed their proposal feature to
:class:`train.shape_decoder.ShapeCodeHead`. The loss (paper Sec. 3.3, adapted to an implicit
decoder):

    L_recon = L_code + W_OCC * L_occ + W_REG * L_reg

- ``L_code = mean |c_hat - c|^2`` against the object's ground-truth code (fitted offline by
  ``scatterdet shape-decoder`` together with the decoder);
- ``L_occ``: binary cross-entropy of the frozen decoder's occupancy at the object's library
  sample points (unit box frame) given the predicted code. This is the occupancy-consistency
  stand-in for the paper's Chamfer term: Chamfer distance between decoded and ground-truth
  surface points would need the surface extracted differentiably (marching cubes is not),
  whereas the occupancy of fixed points is one batched decoder call and penalises the same
  thing, decoded geometry that departs from the object's;
- ``L_reg = mean |c_hat|^2``: the auto-decoder's Gaussian code prior, which keeps predicted
  codes where the decoder was trained (TMNet's edge / normal / smoothness regularisers have no
  counterpart for an implicit surface).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fn

from train.config import TrainConfig
from train.data import CachedScene, Sample
from train.feature_bank import BankDraw, moved_draw
from train.losses import NEAR
from train.model import ForwardOutput, ScatterDet, train_only
from train.shape_fit import ShapeRun, load_decoder_weights, load_shape_run, shape_fields
from train.vote_head import Proposals

W_CODE = 1.0
W_OCC = 1.0
W_REG = 1e-3
OCC_POINTS = 512
"""Library sample points per positive proposal for L_occ."""


@dataclass(frozen=True)
class SceneTargets:
    """Per ground-truth object of one scene (rows of ``Scene.gt_boxes()``): has (M,) bool (a
    code exists), codes (M, D), occ_points (M, N, 3) unit frame, occupancy (M, N) bool."""

    has: np.ndarray
    codes: np.ndarray
    occ_points: np.ndarray
    occupancy: np.ndarray


def scene_targets(run: ShapeRun, scenes: list[CachedScene]) -> dict[str, SceneTargets]:
    """The reconstruction targets of every cached scene, from a shape-decoder run."""
    index = run.library.index()
    lib = run.library
    out = {}
    for s in scenes:
        m = len(s.gt_labels)
        rows = np.array([index.get((s.scene_id, i), -1) for i in range(m)], dtype=np.int64)
        has = rows >= 0
        r = np.where(has, rows, 0)
        out[s.scene_id] = SceneTargets(has=has, codes=run.codes[r], occ_points=lib.occ_points[r],
                                       occupancy=lib.occupancy[r])
    return out


def _shape_run(cfg: TrainConfig) -> ShapeRun:
    if not cfg.shape_library:
        raise ValueError("stage recon needs a shape library: pass --shape-library RUN (a "
                         "`scatterdet shape-decoder` run directory)")
    return load_shape_run(Path(cfg.shape_library))


def recon_config(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with the shape library's decoder fields (code size, layers, grid) in its model
    config, so that the model is built with the reconstruction branch."""
    run = _shape_run(cfg)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **shape_fields(run.cfg)))


def recon_setup(model: ScatterDet, cfg: TrainConfig, scenes: list[CachedScene]
                ) -> tuple[list[torch.nn.Parameter], dict[str, SceneTargets]]:
    """Before stage recon: the library's decoder weights into ``model.shape_decoder`` (the
    ground-truth codes belong to exactly that decoder), everything but the head frozen; returns
    the head's parameters and the targets of every scene."""
    run = _shape_run(cfg)
    if not cfg.model.shape_code_dim or not hasattr(model, "shape_head"):
        raise ValueError("stage recon: the model has no reconstruction branch (shape_code_dim "
                         "is 0 in its config)")
    if shape_fields(run.cfg) != shape_fields(cfg.model):
        raise ValueError(f"stage recon: the model's decoder fields {shape_fields(cfg.model)} "
                         f"differ from the shape library's {shape_fields(run.cfg)}")
    model.shape_decoder.load_state_dict(load_decoder_weights(run.root / "decoder.safetensors"))
    return freeze_for_recon(model), scene_targets(run, scenes)


def freeze_for_recon(model: ScatterDet) -> list[torch.nn.Parameter]:
    """Everything but the shape head frozen and in eval mode; returns the head's parameters."""
    return train_only(model, model.shape_head)


def recon_forward(model: ScatterDet, sample: Sample, targets: SceneTargets,
                  rng: np.random.Generator, max_points: int | None = None) -> ForwardOutput:
    """One stage-recon step's loss on ``sample`` (its ground truth in ``targets``' row order),
    the detector run end to end."""
    with torch.no_grad():
        det = model.forward_sample(sample, "detect", rng, max_points=max_points)
    if det.proposals is None or len(sample.gt_boxes) == 0:
        return ForwardOutput(loss=torch.zeros((), device=model.device), parts={})
    motion = np.eye(4) if det.frame_motion is None else det.frame_motion
    return recon_loss(model, det.proposals, sample.gt_boxes, motion, targets, rng)


def recon_bank_forward(model: ScatterDet, draw: BankDraw, cfg: TrainConfig,
                       targets: SceneTargets, rng: np.random.Generator) -> ForwardOutput:
    """One stage-recon step's loss on a cached draw (``train.feature_bank``) moved into a
    random world, the frozen backbone and head run on it."""
    points, feats, geometry, gt_boxes = moved_draw(model, draw, cfg, rng)
    if len(gt_boxes) == 0 or len(points) < 8:
        return ForwardOutput(loss=torch.zeros((), device=model.device), parts={})
    with torch.no_grad():
        _, _, prop, motion = model.forward_points(points, feats, geometry, gt_boxes,
                                                  draw.gt_labels)
    return recon_loss(model, prop, gt_boxes, motion, targets, rng)


def recon_loss(model: ScatterDet, prop: Proposals, gt_boxes: np.ndarray, motion: np.ndarray,
               targets: SceneTargets, rng: np.random.Generator) -> ForwardOutput:
    """The shape head's loss on the positive proposals: ``gt_boxes`` (M, 7) world, rows as in
    ``targets``; ``motion`` (4, 4) takes the world to the proposals' frame."""
    parts: dict[str, float] = {}
    dev = model.device
    zero = torch.zeros((), device=dev)
    if prop.features is None or len(gt_boxes) == 0:
        return ForwardOutput(loss=zero, parts=parts)
    centers = gt_boxes[:, :3] @ motion[:3, :3].T + motion[:3, 3]  # (M, 3) in the proposals' frame
    gt_centers = torch.as_tensor(centers, dtype=torch.float32, device=dev)
    dmin, assign = torch.cdist(prop.base_xyz, gt_centers).min(dim=1)  # (K,)
    has = torch.as_tensor(targets.has, device=dev)
    positive = (dmin < NEAR) & has[assign]
    parts["recon_positives"] = float(positive.sum())
    if not positive.any():
        return ForwardOutput(loss=zero, parts=parts)
    obj = assign[positive].cpu().numpy()  # (Kp,) ground-truth rows
    pred = model.shape_head(prop.features[positive])  # (Kp, D)
    code = torch.as_tensor(targets.codes[obj], device=dev)
    l_code = (pred - code).pow(2).mean()
    n = targets.occ_points.shape[1]
    pick = rng.integers(0, n, size=(len(obj), OCC_POINTS))
    xyz = torch.as_tensor(targets.occ_points[obj[:, None], pick], device=dev)  # (Kp, P, 3)
    occ = torch.as_tensor(targets.occupancy[obj[:, None], pick], dtype=torch.float32,
                          device=dev)  # (Kp, P)
    l_occ = Fn.binary_cross_entropy_with_logits(model.shape_decoder(pred, xyz), occ)
    l_reg = pred.pow(2).mean()
    loss = W_CODE * l_code + W_OCC * l_occ + W_REG * l_reg
    parts.update(code=float(l_code.detach()), occ=float(l_occ.detach()),
                 code_norm=float(l_reg.detach()))
    return ForwardOutput(loss=loss, parts=parts)
