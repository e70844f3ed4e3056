"""Configuration of the model and of a training run: plain dataclasses saved beside every
checkpoint as JSON, and copied into the bundle's manifest (parameters travel with the model)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.mvdepth import MultiViewDepthParams
from runtime.scene import CLASSES

# Mean box sizes (dx, dy, dz) per class in metres, the VoteNet size anchors. The trainer
# replaces them with the means of its training split (see train.data.class_mean_sizes).
DEFAULT_MEAN_SIZES: tuple[tuple[float, float, float], ...] = (
    (0.55, 0.55, 0.90),  # chair
    (1.20, 0.80, 0.75),  # table
    (0.55, 0.20, 0.45),  # monitor
    (1.90, 0.90, 0.85),  # sofa
    (2.05, 1.50, 0.90),  # bed
    (0.35, 0.35, 0.55),  # trashbin
    (1.65, 0.75, 0.58),  # bathtub
    (0.90, 0.35, 1.70),  # bookshelf
    (0.90, 0.50, 1.00),  # cabinet
)


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network and its glue. All lengths in metres."""

    classes: tuple[str, ...] = CLASSES
    image_size: tuple[int, int] = (160, 120)  # network input (width, height)
    feature_stride: int = 4  # depth, features, class maps at 1/4 of the input
    depth_bins: int = 64
    depth_min: float = 0.25
    depth_max: float = 8.0
    encoder_channels: tuple[int, int, int, int] = (24, 48, 64, 96)
    feature_channels: int = 32  # F, the backbone feature sampled at the points
    surface_channels: int = 16  # the surface filter's three standalone convs
    # point scattering
    point_sampling: str = "scatter"  # "scatter" (PS) or "grid" (GS, the paper's baseline)
    min_spacing: float = 0.04  # r
    max_points: int = 40000  # P_max
    # P_max where whole images are scattered (no 2D boxes); 0: max_points. Training draws
    # use train_max_points in both modes; the bundle's is chosen on val (scatterdet export
    # --no-box-max-points)
    no_box_max_points: int = 0
    # draws of points (each through the 3D stages, detections merged) where whole images are
    # scattered at inference; training is one draw per sample. Chosen on val (scatterdet
    # export --no-box-passes)
    no_box_passes: int = 1
    grid_spacing: float = 0.16  # GS
    multiview: bool = True  # False: every point sees only the frame it came from
    # the aggregation's occlusion test (runtime.visibility): a frame counts for a point only
    # where its depth is no nearer than the point's by more than this relative slack; 0 = off
    visibility: float = 0.0
    surface_filter: bool = True
    knn_k: int = 16
    edge_channels: tuple[int, ...] = (32, 32)
    surface_tau: float = 0.1  # a point is on the surface when nearer than tau to it
    # normals and viewing directions (runtime/geometry.py) appended to the backbone's input
    point_geometry: bool = False
    # run the backbone and head in the world turned by the scene's canonical yaw
    # (runtime.geometry.canonical_yaw; needs point_geometry)
    canonical_yaw: bool = False
    # sparse U-Net and VoteNet head
    voxel_size: float = 0.04
    unet_channels: tuple[int, ...] = (32, 48, 64, 96)
    num_proposals: int = 1024
    vote_radius: float = 0.3
    vote_nsample: int = 16
    # vote groups spread over the ball instead of the nearest votes (runtime.sampling.ball_query)
    vote_spread: bool = False
    # offsets to the neighbourhood centroids at these radii (metres) appended to the backbone's
    # input (runtime.geometry.centroid_offsets); () = none
    centroid_radii: tuple[float, ...] = ()
    heading_bins: int = 12
    # loss weights of the heading-bin and semantic cross-entropies (VoteNet: 0.1 each)
    heading_cls_weight: float = 0.1
    sem_weight: float = 0.1
    # vote loss averaged per object, then over objects, instead of over all on-object seeds
    # (a bed's thousands of seeds outweigh a chair's hundreds in the per-seed mean, while mAP
    # weighs every class alike)
    vote_object_mean: bool = False
    mean_sizes: tuple[tuple[float, float, float], ...] = DEFAULT_MEAN_SIZES
    # decoding
    nms_iou: float = 0.25
    # centre fusion of the kept boxes (runtime.glue.select_detections); 0 = plain NMS
    fuse_iou: float = 0.0
    # multi-view refinement of the kept boxes from the frames' 2D boxes
    # (runtime.refine.RefineParams fields, network pixels; {} = its defaults); None = none
    refine: dict[str, Any] | None = None
    score_threshold: float = 0.05
    max_detections: int = 128
    # reconstruction (train/shape_decoder.py); shape_code_dim 0 = no reconstruction branch
    shape_code_dim: int = 0
    shape_hidden: int = 128
    shape_layers: int = 4
    shape_frequencies: int = 6
    shape_grid: int = 32  # marching-cubes cells per axis of the unit box in the runtime

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def feature_size(self) -> tuple[int, int]:
        """(width, height) of depth and feature maps."""
        s = self.feature_stride
        return (self.image_size[0] // s, self.image_size[1] // s)

    @property
    def point_channels(self) -> int:
        """Channels of the aggregated point feature: mean and variance of F and the class
        maps, and the fraction of frames that see the point."""
        return 2 * (self.feature_channels + self.num_classes) + 1

    @property
    def backbone_channels(self) -> int:
        """Channels the backbone takes per point: the point feature, then the geometry and the
        centroid offsets (3 per radius)."""
        from runtime.geometry import GEOMETRY_CHANNELS

        return (self.point_channels + (GEOMETRY_CHANNELS if self.point_geometry else 0)
                + 3 * len(self.centroid_radii))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        return cls(**_tuples(cls, data))


@dataclass(frozen=True)
class StageConfig:
    """One training stage: which losses, how long."""

    name: str
    steps: int
    lr: float = 5e-4


@dataclass(frozen=True)
class TrainConfig:
    """A training run: data, schedule, augmentation. Saved as config.json beside checkpoints."""

    data: str = "data/synth"
    out: str = "runs/default"
    seed: int = 0
    keyframes: int = 32  # per training sample (the paper's)
    depth_batch: int = 32  # frames per stage-1 step
    stages: tuple[StageConfig, ...] = (
        StageConfig("depth", 1500),
        StageConfig("surface", 400),
        StageConfig("detect", 2000),
    )
    no_box_fraction: float = 0.2  # samples trained with no 2D boxes at all
    box_jitter: float = 0.1  # fraction of the box size
    box_drop: float = 0.1
    box_spurious: float = 0.05  # spurious boxes per frame (Poisson rate)
    # stage 1: give every frame a random look (brightness, contrast, saturation, white
    # balance, blur, noise; train.data.photometric) so that depth does not hang on one
    # generator's lights and materials
    photometric: bool = False
    train_max_points: int = 20000
    # scatter from the scenes' rendered depth instead of the predicted one in the stages that
    # scatter (the oracle-depth row of the ablation trains and evaluates this way)
    oracle_depth: bool = False
    # world augmentation of every scattered sample: a turn about z uniform in
    # +-world_rotation radians (pi: any yaw, as raw scans have), a shift, and with
    # probability 1/2 a mirror of the y axis (cached draws only: a mirrored camera pose is not
    # rigid, so samples scattered from images are turned, not mirrored)
    world_rotation: float = 3.141592653589793
    world_flip: bool = True
    # stage 3 with the image and point stages frozen: their outputs for ``cache_draws``
    # keyframe / 2D-box draws per scene are computed once and reused (0: the paper's end-to-end
    # stage 3); ``batch_scenes`` samples per optimiser step
    cache_draws: int = 0
    batch_scenes: int = 1
    # the chance that a stage-3 step takes one of its scene's cached draws without 2D boxes
    # (-1: every cached draw equally likely, i.e. no_box_fraction of them); a fine-tune for the
    # no-box mode raises it without rebuilding the bank
    bank_no_box_share: float = -1.0
    # the last bank_predicted_draws of each scene's draws with 2D boxes scatter inside the
    # boxes a bundle's 2D detector found on its frames (a folder of
    # `python -m train.predicted_boxes`), unaugmented: the boxes the images-only mode sees
    bank_predicted_boxes: str = ""
    bank_predicted_draws: int = 0
    bank_dir: str = ""  # where the cached draws live (default: the run's bank/; the recon
    # stage of another run directory may reuse its detector run's bank)
    log_every: int = 20
    checkpoint_every: int = 200
    snapshot_every: int = 0  # keep the weights every N steps for the learning curve (0: never)
    threads: int = 0  # 0: torch's default
    init: str = ""  # weights to start from (e.g. another run's surface.safetensors)
    shape_library: str = ""  # stage "recon": a `scatterdet shape-decoder` run directory
    # > 0: the refinement's class hulls (model.refine["hulls"]) computed from the shape
    # library's training objects at the start of the run, this many points per class
    # (train.shape_library.class_hulls); 0: the refinement projects the boxes' corners
    refine_hulls: int = 0
    # after stage 1, keep the image encoder's BatchNorm statistics: a sample's 32 frames of one
    # room are a far narrower batch than stage 1's frames from many rooms
    freeze_image_bn: bool = True
    # stage "depth" trains only the depth head on the frozen encoder: the feature maps, and so
    # the 3D stages trained on them, stay valid while the depth gets better
    depth_head_only: bool = False
    # > 0: stage "depth" trains the encoder and the depth head with the encoder's BatchNorm
    # statistics kept, plus this weight times the feature maps' drift from the encoder the
    # stage starts from (mean squared difference over the reference's mean square): the depth
    # learns new looks while the features that the 2D head and the 3D stages were trained on
    # stay near where they were
    feature_anchor: float = 0.0
    # > 0: stage 1's depth loss adds this weight times the mean |log predicted - log true|
    # (train.depth.depth_loss), which weighs near pixels as AbsRel does
    depth_log_weight: float = 0.0
    # the plane sweep that refines the image stage's depth over each draw's keyframes before
    # it is scattered (runtime.mvdepth.MultiViewDepthParams fields; {} = its defaults), as
    # the runtime does with the bundle's ``multiview_depth``; None = the monocular depth
    multiview_depth: dict[str, Any] | None = None
    model: ModelConfig = field(default_factory=ModelConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        d = dict(data)
        d["model"] = ModelConfig.from_dict(d.get("model", {}))
        d["stages"] = tuple(StageConfig(**s) for s in d.get("stages", []))
        mvd = d.pop("multiview_depth", None)
        out = cls(**_tuples(cls, d))
        if mvd is not None:
            MultiViewDepthParams.from_mapping(mvd)  # refused here, not mid-run
            out = dataclasses.replace(out, multiview_depth=dict(mvd))
        return out

    def multiview_depth_params(self) -> MultiViewDepthParams | None:
        """:attr:`multiview_depth` parsed, or None."""
        return (None if self.multiview_depth is None
                else MultiViewDepthParams.from_mapping(self.multiview_depth))

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        return cls.from_dict(json.loads(path.read_text()))


def _tuples(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """JSON lists back to the tuples the frozen dataclass declares; unknown keys refused."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    out = {}
    for k, v in data.items():
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        out[k] = v
    return out
