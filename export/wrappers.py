"""Export-only wrappers of the four learned stages (STYLE.md rule 9).

These modules exist only to be traced by ``torch.onnx.export`` (and to run the same graph in
eager PyTorch for parity and benchmarks, ``export.torch_runner``); training never uses them.
Each one takes and returns flat tensors in a fixed order whose names, dtypes and shapes (with
named dynamic axes) are declared by ``input_specs(cfg)`` / ``output_specs(cfg)``: the manifest,
the ONNX graph and the runtime all use these names. ``dummy_inputs(cfg)`` builds realistic
example inputs through the real glue (``runtime.glue``), so the index maps are valid; its keys
are the ONNX input names, in graph order.

    image_encoder   images -> depth, features, surface_features
    point_features  points, maps, cameras, knn [, view_mask] -> point_features, surface_score
    backbone        point_features, voxel index maps -> seed_features, vote_xyz, vote_features
    proposal        votes, FPS centres, ball-query groups -> decoded boxes and scores
                    [, shape codes: when the model has the reconstruction branch]
    shape_decoder   shape codes, unit-frame points -> occupancy logits (reconstruction only)
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from runtime.bundle import TensorSpec
from runtime.glue import GlueParams, build_point_inputs, build_proposal_inputs, build_voxel_inputs
from runtime.meshing import unit_grid
from runtime.preprocess import stack_class_maps
from train.config import ModelConfig
from train.model import ScatterDet

__all__ = [
    "WRAPPERS",
    "BackboneExport",
    "ImageEncoderExport",
    "PointFeaturesExport",
    "ProposalExport",
    "RECON_WRAPPERS",
    "ShapeDecoderExport",
    "StageExport",
    "make_wrapper",
    "model_stages",
    "smooth_images",
    "synthetic_cameras",
    "wrapper_class",
]

Arrays = dict[str, np.ndarray]


def _glue(cfg: ModelConfig) -> GlueParams:
    return GlueParams.from_config(cfg.to_dict())


def synthetic_cameras(
    cfg: ModelConfig, frames: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A small synthetic capture for example inputs: cameras on an arc looking at a box-shaped
    room, and the depth each one would see of a smooth wavy wall plus a floor.

    Returns depth (F, h, w) float32 metres at feature resolution, intrinsics (F, 3, 3) float64
    at feature resolution, poses (F, 4, 4) float64 camera-to-world.
    """
    w, h = cfg.feature_size
    K = np.array([[0.9 * w, 0.0, w / 2.0], [0.0, 0.9 * w, h / 2.0], [0.0, 0.0, 1.0]])
    intr = np.repeat(K[None], frames, axis=0)
    poses = np.zeros((frames, 4, 4))
    target = np.array([0.0, 2.5, 0.8])
    for i in range(frames):
        a = -0.6 + 1.2 * i / max(frames - 1, 1) + rng.uniform(-0.05, 0.05)
        eye = np.array([1.5 * np.sin(a), -0.5 + 0.3 * np.cos(a), 1.4 + rng.uniform(-0.1, 0.1)])
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        poses[i, :3, :3] = np.stack([x, y, z], axis=1)
        poses[i, :3, 3] = eye
        poses[i, 3, 3] = 1.0
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    depth = np.empty((frames, h, w), dtype=np.float32)
    for i in range(frames):
        base = 2.6 + 0.4 * np.sin(u / w * 3.0 + i) + 0.3 * np.cos(v / h * 2.0)
        floor = np.where(v > 0.7 * h, 1.0 - 0.5 * (v / h - 0.7), 1.0)  # nearer at the bottom
        d = base * floor + rng.normal(0.0, 0.01, size=base.shape)
        depth[i] = np.clip(d, cfg.depth_min + 0.05, cfg.depth_max - 0.05)
    return depth, intr, poses


class StageExport(nn.Module):
    """Base of the export wrappers: the stage name and its typed interface."""

    stage: str = ""

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        raise NotImplementedError

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        raise NotImplementedError

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        raise NotImplementedError


class ImageEncoderExport(StageExport):
    """Export-only wrapper of ``ImageStage``.

    forward(images (F, 3, H, W) float32 RGB in [0, 1], network size) -> depth (F, h, w)
    float32 metres, features (F, C, h, w), surface_features (F, Cs, h, w); h, w = H/s, W/s.
    The frame count F is dynamic; the image size is the bundle's (static).
    """

    stage = "image_encoder"

    def __init__(self, model: ScatterDet) -> None:
        super().__init__()
        self.cfg = model.cfg
        self.image = model.image

    def forward(self, images: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        depth, _, feats, sfeats = self.image(images)
        return depth.squeeze(1), feats, sfeats

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        w, h = cfg.image_size
        return (TensorSpec("images", "float32", ("frames", 3, h, w)),)

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        w, h = cfg.feature_size
        return (
            TensorSpec("depth", "float32", ("frames", h, w)),
            TensorSpec("features", "float32", ("frames", cfg.feature_channels, h, w)),
            TensorSpec("surface_features", "float32", ("frames", cfg.surface_channels, h, w)),
        )

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """Smooth random images of 2 + scale frames."""
        return {"images": smooth_images(cfg.image_size, 2 + scale, np.random.default_rng(seed))}


def smooth_images(size: tuple[int, int], frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames, 3, H, W) float32 in [0, 1]: smooth random waves with a little noise, example
    images of the stages that take images; size: (W, H)."""
    w, h = size
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    imgs = np.empty((frames, 3, h, w), dtype=np.float32)
    for i in range(frames):
        for c in range(3):
            ph = rng.uniform(0, 2 * np.pi, size=2)
            smooth = 0.5 + 0.3 * np.sin(6 * u + ph[0]) * np.cos(4 * v + ph[1])
            imgs[i, c] = np.clip(smooth + rng.normal(0, 0.05, size=u.shape), 0, 1)
    return imgs


class PointFeaturesExport(StageExport):
    """Export-only wrapper of ``PointFeatureNet``.

    forward(points (P, 3) float32 world metres, features (F, C, h, w), class_maps (F, N, h, w),
    surface_features (F, Cs, h, w), intrinsics (F, 3, 3) float32 at feature resolution,
    world_to_camera (F, 4, 4) float32, knn (P, K) int64 [, view_mask (P, F) float32 only when
    ``cfg.multiview`` is False or ``cfg.visibility`` > 0]) -> point_features (P, D) float32,
    surface_score (P,) float32 in (0, 1), the sigmoid of the surface-filter logit (about 1 when
    the filter is off).
    """

    stage = "point_features"

    def __init__(self, model: ScatterDet) -> None:
        super().__init__()
        self.cfg = model.cfg
        self.points = model.points

    def forward(
        self,
        points: torch.Tensor,
        features: torch.Tensor,
        class_maps: torch.Tensor,
        surface_features: torch.Tensor,
        intrinsics: torch.Tensor,
        world_to_camera: torch.Tensor,
        knn: torch.Tensor,
        view_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        feats, logit = self.points(points, features, class_maps, surface_features, intrinsics,
                                   world_to_camera, knn, view_mask)
        return feats, torch.sigmoid(logit)

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        w, h = cfg.feature_size
        specs = [
            TensorSpec("points", "float32", ("points", 3)),
            TensorSpec("features", "float32", ("frames", cfg.feature_channels, h, w)),
            TensorSpec("class_maps", "float32", ("frames", cfg.num_classes, h, w)),
            TensorSpec("surface_features", "float32", ("frames", cfg.surface_channels, h, w)),
            TensorSpec("intrinsics", "float32", ("frames", 3, 3)),
            TensorSpec("world_to_camera", "float32", ("frames", 4, 4)),
            TensorSpec("knn", "int64", ("points", cfg.knn_k)),
        ]
        if not cfg.multiview or cfg.visibility > 0:
            specs.append(TensorSpec("view_mask", "float32", ("points", "frames")))
        return tuple(specs)

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        return (
            TensorSpec("point_features", "float32", ("points", cfg.point_channels)),
            TensorSpec("surface_score", "float32", ("points",)),
        )

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """2 + scale synthetic frames scattered by the real glue (whole images, or the grid),
        at most 150 * scale points; random feature maps; class maps of random 2D boxes."""
        rng = np.random.default_rng(seed)
        frames = 2 + scale
        depth, intr, poses = synthetic_cameras(cfg, frames, rng)
        glue = _glue(cfg).with_point_budget(min(cfg.max_points, 150 * scale + 7))
        if glue.point_sampling == "grid":
            glue = replace(glue, grid_spacing=max(glue.grid_spacing, 0.5 / scale))
        pin = build_point_inputs(depth, intr, poses, None, glue, rng)
        w, h = cfg.feature_size
        boxes, labels = [], []
        for _ in range(frames):
            m = int(rng.integers(1, 4))
            xy0 = rng.uniform(0, [w * 0.6, h * 0.6], size=(m, 2))
            xy1 = xy0 + rng.uniform(2, [w * 0.5, h * 0.5], size=(m, 2))
            boxes.append(np.concatenate([xy0, xy1], axis=1).astype(np.float32))
            labels.append(rng.integers(0, cfg.num_classes, size=m))
        out = {
            "points": pin.points.astype(np.float32),
            "features": rng.normal(size=(frames, cfg.feature_channels, h, w)).astype(np.float32),
            "class_maps": stack_class_maps(boxes, labels, (h, w), cfg.num_classes),
            "surface_features": rng.normal(
                size=(frames, cfg.surface_channels, h, w)).astype(np.float32),
            "intrinsics": intr.astype(np.float32),
            "world_to_camera": np.linalg.inv(poses).astype(np.float32),
            "knn": pin.knn,
        }
        if pin.view_mask is not None:
            out["view_mask"] = pin.view_mask
        return out


class BackboneExport(StageExport):
    """Export-only wrapper of ``BackboneStage``, its list arguments flattened.

    forward(point_features (P, D) float32, point_to_voxel (P,) int64, voxel_xyz (V0, 3) float32
    world metres, neighbours_0..neighbours_{L-1} (V_l, 27) int64, down_0..down_{L-2}
    (V_{l+1}, 8) int64, up_index_0..up_index_{L-2} (V_l,) int64) -> seed_features (V0, C0),
    vote_xyz (V0, 3) world metres, vote_features (V0, C0) (unit rows). Index-map conventions
    are runtime/voxelize.py's; L = len(cfg.unet_channels).
    """

    stage = "backbone"

    def __init__(self, model: ScatterDet) -> None:
        super().__init__()
        self.cfg = model.cfg
        self.levels = len(model.cfg.unet_channels)
        self.backbone = model.backbone

    def forward(self, point_features: torch.Tensor, point_to_voxel: torch.Tensor,
                voxel_xyz: torch.Tensor, *maps: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = self.levels
        neighbours = list(maps[:n])
        down = list(maps[n:2 * n - 1])
        up_index = list(maps[2 * n - 1:3 * n - 2])
        return self.backbone(point_features, point_to_voxel, voxel_xyz, neighbours, down,
                             up_index)

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        n = len(cfg.unet_channels)
        return (
            TensorSpec("point_features", "float32", ("points", cfg.backbone_channels)),
            TensorSpec("point_to_voxel", "int64", ("points",)),
            TensorSpec("voxel_xyz", "float32", ("voxels_0", 3)),
            *(TensorSpec(f"neighbours_{l}", "int64", (f"voxels_{l}", 27)) for l in range(n)),
            *(TensorSpec(f"down_{l}", "int64", (f"voxels_{l + 1}", 8)) for l in range(n - 1)),
            *(TensorSpec(f"up_index_{l}", "int64", (f"voxels_{l}",)) for l in range(n - 1)),
        )

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        c0 = cfg.unet_channels[0]
        return (
            TensorSpec("seed_features", "float32", ("voxels_0", c0)),
            TensorSpec("vote_xyz", "float32", ("voxels_0", 3)),
            TensorSpec("vote_features", "float32", ("voxels_0", c0)),
        )

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """Points on a few random surfaces (planes and a blob), voxelised by the real glue
        (``build_voxel_inputs``): 400 * scale + 13 points; random point features."""
        rng = np.random.default_rng(seed)
        n = 400 * scale + 13
        span = 40.0 * cfg.voxel_size
        pts = rng.uniform(0.0, span, size=(n, 3))
        pts[: n // 3, 2] = 0.3 * cfg.voxel_size  # a floor
        pts[n // 3: 2 * n // 3, 0] = span * 0.7  # a wall
        pts[2 * n // 3:] = span / 2 + rng.normal(0, 3 * cfg.voxel_size, size=(n - 2 * n // 3, 3))
        pts = pts.astype(np.float32)
        vin = build_voxel_inputs(pts, _glue(cfg))
        return {
            "point_features": rng.normal(size=(n, cfg.backbone_channels)).astype(np.float32),
            "point_to_voxel": vin.point_to_voxel,
            "voxel_xyz": vin.voxel_xyz,
            **{f"neighbours_{l}": a for l, a in enumerate(vin.neighbours)},
            **{f"down_{l}": a for l, a in enumerate(vin.down)},
            **{f"up_index_{l}": a for l, a in enumerate(vin.up_index)},
        }


class ProposalExport(StageExport):
    """Export-only wrapper of ``ProposalModule``, returning only the decoded outputs.

    forward(vote_xyz (N, 3) float32 world metres, vote_features (N, C0), center_index (K,)
    int64 FPS picks, group_index (K, S) int64 ball query) -> center (K, 3) metres, size (K, 3)
    metres, yaw (K,) radians, objectness (K,) probability, class_probs (K, NC)
    [, shape_code (K, D): the reconstruction head on the proposal feature, when the model's
    config has ``shape_code_dim`` > 0].
    """

    stage = "proposal"

    def __init__(self, model: ScatterDet) -> None:
        super().__init__()
        self.cfg = model.cfg
        self.proposal = model.proposal
        self.shape_head = model.shape_head if model.cfg.shape_code_dim else None

    def forward(self, vote_xyz: torch.Tensor, vote_features: torch.Tensor,
                center_index: torch.Tensor, group_index: torch.Tensor
                ) -> tuple[torch.Tensor, ...]:
        p = self.proposal(vote_xyz, vote_features, center_index, group_index)
        if self.shape_head is not None:
            code = self.shape_head(p.features)  # (K, D)
            return p.center, p.size, p.yaw, p.objectness, p.class_probs, code
        return p.center, p.size, p.yaw, p.objectness, p.class_probs

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        c0 = cfg.unet_channels[0]
        return (
            TensorSpec("vote_xyz", "float32", ("votes", 3)),
            TensorSpec("vote_features", "float32", ("votes", c0)),
            TensorSpec("center_index", "int64", ("proposals",)),
            TensorSpec("group_index", "int64", ("proposals", cfg.vote_nsample)),
        )

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        return (
            TensorSpec("center", "float32", ("proposals", 3)),
            TensorSpec("size", "float32", ("proposals", 3)),
            TensorSpec("yaw", "float32", ("proposals",)),
            TensorSpec("objectness", "float32", ("proposals",)),
            TensorSpec("class_probs", "float32", ("proposals", cfg.num_classes)),
            *((TensorSpec("shape_code", "float32", ("proposals", cfg.shape_code_dim)),)
              if cfg.shape_code_dim else ()),
        )

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """300 * scale + 11 votes clustered around a few object centres, grouped by the real
        glue (``build_proposal_inputs``); scale 1 samples ``cfg.num_proposals`` proposals,
        other scales a different count."""
        rng = np.random.default_rng(seed)
        n = 300 * scale + 11
        centres = rng.uniform(-2.0, 2.0, size=(5, 3))
        xyz = centres[rng.integers(0, 5, size=n)] + rng.normal(0, 0.3, size=(n, 3))
        xyz = xyz.astype(np.float32)
        feats = rng.normal(size=(n, cfg.unet_channels[0]))
        feats /= np.linalg.norm(feats, axis=1, keepdims=True)
        glue = _glue(cfg)
        if scale != 1:
            glue = replace(glue, num_proposals=max(2, cfg.num_proposals // 2 + 3))
        prin = build_proposal_inputs(xyz, glue)
        return {"vote_xyz": xyz, "vote_features": feats.astype(np.float32),
                "center_index": prin.center_index, "group_index": prin.group_index}


class ShapeDecoderExport(StageExport):
    """Export-only wrapper of ``ShapeDecoder`` (the reconstruction branch's mesh decoder).

    forward(shape_code (B, D) float32, points (Q, 3) float32 unit box frame, shared by every
    code) -> occupancy_logits (B, Q) float32, > 0 inside. The runtime evaluates it on the
    marching-cubes grid (``runtime.meshing``).
    """

    stage = "shape_decoder"

    def __init__(self, model: ScatterDet) -> None:
        super().__init__()
        self.cfg = model.cfg
        self.decoder = model.shape_decoder

    def forward(self, shape_code: torch.Tensor, points: torch.Tensor
                ) -> tuple[torch.Tensor]:
        return (self.decoder(shape_code, points.unsqueeze(0)),)  # (B, Q)

    @staticmethod
    def input_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        return (
            TensorSpec("shape_code", "float32", ("codes", cfg.shape_code_dim)),
            TensorSpec("points", "float32", ("grid_points", 3)),
        )

    @staticmethod
    def output_specs(cfg: ModelConfig) -> tuple[TensorSpec, ...]:
        return (TensorSpec("occupancy_logits", "float32", ("codes", "grid_points")),)

    @staticmethod
    def dummy_inputs(cfg: ModelConfig, *, scale: int = 1, seed: int = 0) -> Arrays:
        """3 * scale + 1 random codes (about the spread of trained ones) on a coarse grid
        (4 + 2 * scale cells per axis) of the unit box."""
        rng = np.random.default_rng(seed)
        codes = rng.normal(0.0, 0.1, size=(3 * scale + 1, cfg.shape_code_dim))
        return {"shape_code": codes.astype(np.float32), "points": unit_grid(4 + 2 * scale)}


WRAPPERS: dict[str, type[StageExport]] = {
    "image_encoder": ImageEncoderExport,
    "point_features": PointFeaturesExport,
    "backbone": BackboneExport,
    "proposal": ProposalExport,
}
"""Stage name -> export wrapper class, in pipeline order (= runtime.bundle.STAGES)."""

RECON_WRAPPERS: dict[str, type[StageExport]] = {"shape_decoder": ShapeDecoderExport}
"""The optional stages of the reconstruction branch (= runtime.bundle.OPTIONAL_STAGES),
exported when the model's config has ``shape_code_dim`` > 0."""


def model_stages(cfg: ModelConfig) -> tuple[str, ...]:
    """The stages a model of ``cfg`` exports: the four, then the reconstruction ones."""
    return (*WRAPPERS, *(RECON_WRAPPERS if cfg.shape_code_dim else ()))


def wrapper_class(stage: str) -> type[StageExport]:
    """The export wrapper class of a stage name; ValueError for an unknown one."""
    cls = WRAPPERS.get(stage) or RECON_WRAPPERS.get(stage)
    if cls is None:
        raise ValueError(f"unknown stage {stage!r}; stages are "
                         f"{[*WRAPPERS, *RECON_WRAPPERS]}")
    return cls


def make_wrapper(model: ScatterDet, stage: str) -> StageExport:
    """The eval-mode export wrapper of one stage of ``model``."""
    return wrapper_class(stage)(model).eval()
