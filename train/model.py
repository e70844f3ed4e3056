"""The whole detector: the four learned stages (each one exported as one ONNX graph) and the
training-time forward that chains them through the runtime's glue (``runtime.glue``).

    ImageStage       images -> depth, features F, surface-filter features
    PointFeatureNet  points x frames -> aggregated, surface-weighted point features
    BackboneStage    voxel scatter-mean -> sparse U-Net -> seeds -> votes
    ProposalModule   grouped votes -> decoded boxes, objectness, classes
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from runtime.boxes import move_boxes
from runtime.glue import (
    BackboneFrame,
    GlueParams,
    PointInputs,
    backbone_frame,
    build_point_inputs,
    build_proposal_inputs,
    build_voxel_inputs,
    feature_boxes,
)
from runtime.preprocess import stack_class_maps
from runtime.scene import scale_intrinsics
from train.config import ModelConfig
from train.data import Sample
from train.depth import DepthHead, ImageEncoder, depth_loss, feature_drift
from train.losses import detection_loss
from train.point_features import PointFeatureNet
from train.shape_decoder import ShapeCodeHead, ShapeDecoder
from train.sparse_unet import SparseUNet, scatter_mean
from train.surface_filter import SurfaceImageConvs, focal_loss
from train.vote_head import ProposalModule, Proposals, VotingModule


class ImageStage(nn.Module):
    """forward(images (F, 3, H, W) in [0, 1]) -> depth (F, 1, h, w) metres, ordinal logits
    (F, K-1, h, w), features (F, C, h, w), surface features (F, Cs, h, w); h, w = H/4, W/4."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = ImageEncoder(cfg)
        self.depth = DepthHead(cfg)
        self.surface = SurfaceImageConvs(cfg)

    def forward(self, images: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        feats = self.encoder(images)
        depth, logits, _ = self.depth(feats)
        return depth, logits, feats, self.surface(images)


class BackboneStage(nn.Module):
    """forward(point_feats (P, D), point_to_voxel (P,), voxel_xyz (V0, 3), neighbours, down,
    up_index) -> seed_feats (V0, C0), vote_xyz (V0, 3), vote_feats (V0, C0).

    D = cfg.backbone_channels: the point stage's features, then (with ``point_geometry``)
    the glue's normals and viewing directions."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.unet = SparseUNet(cfg, cfg.backbone_channels)
        self.voting = VotingModule(cfg.unet_channels[0])

    def forward(
        self,
        point_feats: torch.Tensor,
        point_to_voxel: torch.Tensor,
        voxel_xyz: torch.Tensor,
        neighbours: list[torch.Tensor],
        down: list[torch.Tensor],
        up_index: list[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        vox = scatter_mean(point_feats, point_to_voxel, voxel_xyz.shape[0])  # (V0, D)
        seeds = self.unet(vox, neighbours, down, up_index)  # (V0, C0)
        vote_xyz, vote_feats = self.voting(voxel_xyz, seeds)
        return seeds, vote_xyz, vote_feats


@dataclass
class ForwardOutput:
    """What one training forward produced, for losses, logging and evaluation."""

    loss: torch.Tensor
    parts: dict[str, float]
    proposals: Proposals | None = None
    points: np.ndarray | None = None  # (P, 3)
    surface_logit: torch.Tensor | None = None  # (P,)
    frame_motion: np.ndarray | None = None  # (4, 4) world -> the proposals' frame


STAGES = ("depth", "surface", "detect")


class BackboneVotes(NamedTuple):
    """:meth:`ScatterDet.votes`: the backbone's frame, the seeds (voxel centres, V0 x 3 numpy)
    and their votes (V0 x 3) and vote features (V0 x C), all in that frame."""

    frame: BackboneFrame
    seed_xyz: np.ndarray
    vote_xyz: torch.Tensor
    vote_feats: torch.Tensor


class ScatterDet(nn.Module):
    """The four learned stages and their training forward."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.glue = GlueParams.from_config(cfg.to_dict())
        self.image = ImageStage(cfg)
        self.points = PointFeatureNet(cfg)
        self.backbone = BackboneStage(cfg)
        self.proposal = ProposalModule(cfg, cfg.unet_channels[0])
        if cfg.shape_code_dim:  # the reconstruction branch (train/shape_decoder.py, stage recon)
            self.shape_head = ShapeCodeHead(cfg)
            self.shape_decoder = ShapeDecoder(cfg)

    @property
    def device(self) -> torch.device:
        return self.proposal.mean_sizes.device

    def _t(self, array: np.ndarray) -> torch.Tensor:
        """A numpy array as a tensor on the model's device (float64 becomes float32)."""
        t = torch.from_numpy(np.ascontiguousarray(array))
        if t.dtype == torch.float64:
            t = t.float()
        return t.to(self.device)

    def frame_inputs(self, sample: Sample) -> tuple[np.ndarray, np.ndarray, list | None]:
        """Feature-resolution intrinsics (F, 3, 3), world-to-camera (F, 4, 4), boxes."""
        s = 1.0 / self.cfg.feature_stride
        kf = scale_intrinsics(sample.K, s, s)
        intr = np.repeat(kf[None], len(sample.poses), axis=0)
        w2c = np.linalg.inv(sample.poses)
        return intr, w2c, feature_boxes(sample.boxes, self.glue)

    def forward_sample(
        self, sample: Sample, stage: str, rng: np.random.Generator, oracle_depth: bool = False,
        max_points: int | None = None, reference: nn.Module | None = None, anchor: float = 0.0,
        log_weight: float = 0.0,
    ) -> ForwardOutput:
        """One training (or evaluation) forward of a sample through ``stage``'s losses.

        stage "depth": depth loss only; "surface": + surface focal loss; "detect": + VoteNet.
        oracle_depth scatters from the sample's ground-truth depth instead of the prediction.
        ``reference`` (an :class:`ImageEncoder`, frozen) adds ``anchor`` times the features'
        drift from its own (:func:`train.depth.feature_drift`), the ``feature_anchor`` of
        stage 1; ``log_weight`` is the depth loss's relative term (``depth_log_weight``).
        """
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        cfg = self.cfg
        t = self._t
        images = t(sample.images)
        depth_gt = t(sample.depth).unsqueeze(1)
        depth, logits, feats, sfeats = self.image(images)
        loss, parts = depth_loss(self.image.depth, depth, logits, depth_gt, log_weight)
        if reference is not None:
            with torch.no_grad():
                ref = reference(images)
            drift = feature_drift(feats, ref)
            loss = loss + anchor * drift
            parts["anchor"] = float(drift.detach())
        if stage == "depth":
            return ForwardOutput(loss=loss, parts=parts)

        scatter_depth = (sample.depth if oracle_depth
                         else depth.detach().squeeze(1).cpu().numpy())
        glue = self.glue
        if max_points is not None:
            glue = glue.with_point_budget(max_points)
        pin, point_feats, slogit = self.point_stage(sample, scatter_depth, feats, sfeats, rng,
                                                    glue, min_points=8)
        parts["points"] = float(len(pin.points))
        if point_feats is None or slogit is None:
            return ForwardOutput(loss=loss, parts=parts)
        if cfg.surface_filter and len(sample.surface):
            dist, _ = cKDTree(sample.surface).query(pin.points, k=1)
            positive = t(dist < cfg.surface_tau)
            sf = focal_loss(slogit, positive)
            loss = loss + sf
            parts["surface"] = float(sf.detach())
            parts["on_surface"] = float(positive.float().mean())
        if stage == "surface":
            return ForwardOutput(loss=loss, parts=parts, points=pin.points, surface_logit=slogit)

        det, dparts, prop, motion = self.forward_points(pin.points, point_feats, pin.geometry,
                                                        sample.gt_boxes, sample.gt_labels, glue)
        parts.update(dparts)
        return ForwardOutput(loss=loss + det, parts=parts, proposals=prop, points=pin.points,
                             surface_logit=slogit, frame_motion=motion)

    def point_stage(
        self, sample: Sample, depth: np.ndarray, feats: torch.Tensor, sfeats: torch.Tensor,
        rng: np.random.Generator, glue: GlueParams, min_points: int = 1,
    ) -> tuple[PointInputs, torch.Tensor | None, torch.Tensor | None]:
        """Scatter ``sample``'s keyframes from ``depth`` (F, h, w) metres and aggregate the image
        maps at the points: the point inputs, the point features (P, D) and the surface logit
        (P,); the last two None when fewer than ``min_points`` points were scattered. Shared by
        the training forward and the feature bank (``train.feature_bank``)."""
        intr, w2c, fboxes = self.frame_inputs(sample)
        pin = build_point_inputs(depth, intr, sample.poses, fboxes, glue, rng)
        if len(pin.points) < min_points:
            return pin, None, None
        t = self._t
        fh, fw = sample.depth.shape[1:]
        cmaps = stack_class_maps(fboxes or [None] * len(intr), sample.labels or [None] * len(intr),
                                 (fh, fw), self.cfg.num_classes)
        point_feats, slogit = self.points(
            t(pin.points), feats, t(cmaps), sfeats, t(intr), t(w2c), t(pin.knn),
            None if pin.view_mask is None else t(pin.view_mask),
        )
        return pin, point_feats, slogit

    def votes(
        self, points: np.ndarray, point_feats: torch.Tensor, geometry: np.ndarray | None,
        glue: GlueParams | None = None,
    ) -> BackboneVotes:
        """The backbone half of the 3D stages: the backbone's frame (canonical yaw), voxelise,
        backbone, votes. points: (P, 3) float32 world, metres; point_feats: (P, D) the point
        stage's output; geometry: (P, 6) float32 normals and viewing directions (world), or
        None. Everything returned is in the backbone's frame."""
        glue = self.glue if glue is None else glue
        t = self._t
        frame = backbone_frame(points, geometry, glue)
        feats = point_feats
        extra = frame.extra  # geometry, centroid offsets
        if extra is not None:
            feats = torch.cat([point_feats, t(extra)], dim=1)  # (P, D + E)
        vin = build_voxel_inputs(frame.points, glue)
        _, vote_xyz, vote_feats = self.backbone(
            feats, t(vin.point_to_voxel), t(vin.voxel_xyz),
            [t(a) for a in vin.neighbours], [t(a) for a in vin.down], [t(a) for a in vin.up_index],
        )
        return BackboneVotes(frame, vin.voxel_xyz, vote_xyz, vote_feats)

    def forward_points(
        self, points: np.ndarray, point_feats: torch.Tensor, geometry: np.ndarray | None,
        gt_boxes: np.ndarray, gt_labels: np.ndarray, glue: GlueParams | None = None,
    ) -> tuple[torch.Tensor, dict[str, float], Proposals, np.ndarray]:
        """The 3D half of a training forward: :meth:`votes`, proposals, VoteNet loss.

        points, point_feats, geometry: as :meth:`votes`; gt_boxes: (M, 7) world; gt_labels:
        (M,). Returns the loss, its parts, the proposals (in the backbone's frame) and that
        frame's (4, 4) motion from the world. Shared by the end-to-end stage 3 and the one on
        cached point features (``train.feature_bank``).
        """
        cfg = self.cfg
        glue = self.glue if glue is None else glue
        t = self._t
        v = self.votes(points, point_feats, geometry, glue)
        gt_boxes = move_boxes(gt_boxes, v.frame.motion)
        prin = build_proposal_inputs(v.vote_xyz.detach().cpu().numpy(), glue)
        prop = self.proposal(v.vote_xyz, v.vote_feats, t(prin.center_index),
                             t(prin.group_index))
        det, parts = detection_loss(
            t(v.seed_xyz), v.vote_xyz, prop, t(gt_boxes), t(gt_labels),
            self.proposal.mean_sizes, cfg.heading_bins, cfg.heading_cls_weight, cfg.sem_weight,
            cfg.vote_object_mean,
        )
        parts["voxels"] = float(len(v.seed_xyz))
        return det, parts, prop, v.frame.motion


def train_only(model: nn.Module, *parts: nn.Module) -> list[nn.Parameter]:
    """Everything of ``model`` but ``parts`` frozen and in eval mode (BatchNorm statistics
    included), ``parts`` trainable and in train mode; returns their parameters."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    params = []
    for part in parts:
        part.train()
        params.extend(part.parameters())
    for p in params:
        p.requires_grad_(True)
    return params
