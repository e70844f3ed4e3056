"""The glue between the learned stages, chained once and used by training, export parity and
the onnxruntime pipeline alike. Each function takes plain numpy arrays and the bundle's glue
parameters and returns a typed record of exactly the arrays the next learned stage takes.

    depth -> build_point_inputs -> [point_features] -> build_voxel_inputs -> [backbone]
          -> build_proposal_inputs -> [proposal] -> select_detections
"""

from __future__ import annotations

import functools
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields, replace
from typing import Any

import numpy as np

from runtime.boxes import move_boxes, rotation_z
from runtime.geometry import centroid_offsets, frame_yaw, point_geometry, rotate_geometry
from runtime.grid import grid_points
from runtime.nms import fuse_centres, rotated_nms_3d
from runtime.refine import RefineParams, refine_boxes
from runtime.sampling import ball_query, farthest_point_sampling, knn_graph
from runtime.scatter import scatter_points
from runtime.visibility import visible_views
from runtime.voxelize import build_unet_maps, voxelize


@dataclass(frozen=True)
class GlueParams:
    """The glue's parameters; read from the bundle manifest (or a training config).

    Lengths in metres; image_size is the network input (width, height).
    """

    image_size: tuple[int, int]
    feature_stride: int
    point_sampling: str
    min_spacing: float
    max_points: int
    grid_spacing: float
    multiview: bool
    surface_filter: bool
    knn_k: int
    voxel_size: float
    unet_levels: int
    num_proposals: int
    vote_radius: float
    vote_nsample: int
    nms_iou: float
    score_threshold: float
    max_detections: int
    # normals and viewing directions appended to the backbone's point features
    # (runtime/geometry.py); bundles exported before it existed lack the key and mean False
    point_geometry: bool = False
    # run the 3D stages in the world turned by the scene's canonical yaw (needs the geometry)
    canonical_yaw: bool = False
    # centre fusion after the NMS (runtime.nms.fuse_centres) with the candidates overlapping a
    # kept box by more than this 3D IoU, then the NMS again; 0 = none (bundles exported
    # before it existed lack the key)
    fuse_iou: float = 0.0
    # the proposals' vote groups spread over the whole ball (runtime.sampling.ball_query)
    # instead of the vote_nsample nearest votes; bundles exported before it lack the key
    vote_spread: bool = False
    # radii (metres) of the neighbourhood-centroid offsets appended to the backbone's input
    # after the geometry (runtime.geometry.centroid_offsets); () = none (older bundles)
    centroid_radii: tuple[float, ...] = ()
    # the kept boxes fitted to the frames' 2D boxes, then the NMS again
    # (runtime.refine; :func:`refine_detections`); None = none (older bundles lack the key)
    refine: RefineParams | None = None
    # P_max where whole images are scattered (boxes None); 0 = max_points (older bundles lack
    # the key)
    no_box_max_points: int = 0
    # draws of points where whole images are scattered, each through the 3D stages, their
    # detections merged (runtime.nms.merge_passes); 1 = one (older bundles lack the key)
    no_box_passes: int = 1
    # the multi-view aggregation's occlusion test (runtime.visibility.visible_views): a frame
    # counts for a point only where its depth there is no nearer than the point's by more than
    # this relative slack; 0 = every frame the point projects into (older bundles lack the key)
    visibility: float = 0.0

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> GlueParams:
        """From a ModelConfig dict (``unet_levels`` = the number of U-Net channel entries)."""
        names = {f.name for f in fields(cls)}
        vals = {k: v for k, v in cfg.items() if k in names}
        vals["unet_levels"] = len(cfg["unet_channels"])
        vals["image_size"] = tuple(cfg["image_size"])
        optional = {f.name for f in fields(cls) if f.default is not MISSING}
        missing = names - set(vals) - optional
        if missing:
            raise ValueError(f"glue parameters missing from the config: {sorted(missing)}")
        if vals.get("canonical_yaw") and not vals.get("point_geometry"):
            raise ValueError("canonical_yaw needs point_geometry (the normals it is read from)")
        fuse = vals.get("fuse_iou", 0.0)
        if isinstance(fuse, bool) or not isinstance(fuse, (int, float)) or not 0.0 <= fuse < 1.0:
            raise ValueError(f"fuse_iou must be a number in [0, 1), got {fuse!r}")
        radii = vals.get("centroid_radii", ())
        if (not isinstance(radii, (list, tuple)) or any(
                isinstance(r, bool) or not isinstance(r, (int, float)) or not 0 < r < 10
                for r in radii)):
            raise ValueError(f"centroid_radii must be a list of radii in (0, 10) metres, got "
                             f"{radii!r}")
        vals["centroid_radii"] = tuple(float(r) for r in radii)
        if not isinstance(vals.get("vote_spread", False), bool):
            raise ValueError(f"vote_spread must be true or false, got {vals['vote_spread']!r}")
        if vals.get("refine") is not None:
            vals["refine"] = RefineParams.from_mapping(vals["refine"])
        nb = vals.get("no_box_max_points", 0)
        if isinstance(nb, bool) or not isinstance(nb, int) or nb < 0:
            raise ValueError(f"no_box_max_points must be an integer >= 0, got {nb!r}")
        passes = vals.get("no_box_passes", 1)
        if isinstance(passes, bool) or not isinstance(passes, int) or not 1 <= passes <= 16:
            raise ValueError(f"no_box_passes must be an integer in [1, 16], got {passes!r}")
        vis = vals.get("visibility", 0.0)
        if isinstance(vis, bool) or not isinstance(vis, (int, float)) or not 0.0 <= vis <= 10.0:
            raise ValueError(f"visibility must be a number in [0, 10] (0 = off), got {vis!r}")
        vals["visibility"] = float(vis)
        if vals["point_sampling"] not in ("scatter", "grid"):
            raise ValueError(f"point_sampling must be 'scatter' or 'grid', got "
                             f"{vals['point_sampling']!r}")
        size = vals["image_size"]
        if len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                     for v in size):
            raise ValueError(f"image_size must be two positive ints (width, height), got "
                             f"{list(size)!r}")
        _check_plain_types(cls, vals)
        _check_ranges(vals)
        return cls(**vals)

    def point_budget(self, whole_images: bool) -> int:
        """P_max of one run: ``no_box_max_points`` (when set) where whole images are
        scattered, else ``max_points``."""
        return self.no_box_max_points if whole_images and self.no_box_max_points else \
            self.max_points

    def with_point_budget(self, max_points: int) -> GlueParams:
        """The same parameters with one P_max for both modes (the training draws')."""
        return replace(self, max_points=max_points, no_box_max_points=0)

    @property
    def feature_size(self) -> tuple[int, int]:
        s = self.feature_stride
        return (self.image_size[0] // s, self.image_size[1] // s)


def is_finite_number(value: Any) -> bool:
    """Whether a value read from JSON is a finite number: an int (not a bool) or a float
    that is neither NaN nor infinite, and an int within float's range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int of more than 308 digits
        return False


def _check_plain_types(cls: type, vals: Mapping[str, Any]) -> None:
    """ValueError naming the first of ``vals`` whose field of ``cls`` is a bool, int, float
    (finite) or str and whose value is not one (an int passes for a float; a bool for nothing
    else). Fields of other types are checked where they are parsed."""
    hints = _field_types(cls)
    for name, value in vals.items():
        kind = hints.get(name)
        if kind is bool:
            ok = isinstance(value, bool)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind is float:
            ok = is_finite_number(value)
        elif kind is str:
            ok = isinstance(value, str)
        else:
            continue
        if not ok:
            raise ValueError(f"{name} must be {'an' if kind is int else 'a'} "
                             f"{getattr(kind, '__name__', kind)}, got {value!r}")


GLUE_RANGES: dict[str, tuple[float, float, bool]] = {
    **{k: (0.0, 100.0, False) for k in ("min_spacing", "grid_spacing", "voxel_size",
                                        "vote_radius")},  # metres, (0, 100]
    **{k: (1, 2**31 - 1, True) for k in ("feature_stride", "max_points", "knn_k", "unet_levels",
                                         "num_proposals", "vote_nsample", "max_detections")},
    "nms_iou": (0.0, 1.0, False),  # (0, 1]
    "score_threshold": (0.0, 1.0, True),  # [0, 1]
}
"""The glue parameters' ranges: (low, high, low included); high is always included. A
manifest outside them (a voxel size of 0, no proposals) is refused when the bundle loads,
not met as a division by zero in a detect."""


def _check_ranges(vals: Mapping[str, Any]) -> None:
    """ValueError naming the first of ``vals`` outside its :data:`GLUE_RANGES` range (the
    values' types are checked already)."""
    for name, (low, high, closed) in GLUE_RANGES.items():
        if name not in vals:
            continue
        v = vals[name]
        if not ((low <= v if closed else low < v) and v <= high):
            left = "[" if closed else "("
            raise ValueError(f"{name} must lie in {left}{low:g}, {high:g}], got {v!r}")


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    """The resolved annotations of a dataclass (``from __future__ import annotations`` leaves
    strings, which ``get_type_hints`` compiles: once per class here)."""
    return typing.get_type_hints(cls)


@dataclass(frozen=True, eq=False)
class PointInputs:
    """Inputs of the point-feature stage (besides the image maps).

    points: (P, 3) float32 world, metres; frame: (P,) int32 source frame (-1 for grid points);
    knn: (P, K) int64 neighbour indices (self first) for the surface filter's EdgeConv;
    view_mask: (P, F) float32 views each point may use, or None for all;
    geometry: (P, 6) float32 normals and viewing directions (``runtime.geometry``) that the
    backbone takes after the point features, or None when the model has none.
    """

    points: np.ndarray
    frame: np.ndarray
    knn: np.ndarray
    view_mask: np.ndarray | None
    geometry: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class BackboneFrame:
    """Where the 3D stages work: the world turned by the scene's canonical yaw (or the world
    itself). motion: (4, 4) world -> this frame; points: (P, 3) float32 metres in it;
    geometry: (P, 6) float32 normals and viewing directions in it, or None; centroids:
    (P, 3 R) float32 offsets to the neighbourhood centroids at the R ``centroid_radii``
    (``runtime.geometry.centroid_offsets``) in it, or None."""

    motion: np.ndarray
    points: np.ndarray
    geometry: np.ndarray | None
    centroids: np.ndarray | None = None

    @property
    def extra(self) -> np.ndarray | None:
        """What the glue appends to the point stage's features: (P, E) float32 or None."""
        parts = [a for a in (self.geometry, self.centroids) if a is not None]
        if not parts:
            return None
        return np.concatenate(parts, axis=1).astype(np.float32)

    def features(self, point_features: np.ndarray) -> np.ndarray:
        """The backbone's input: the point stage's (P, D) features, then the geometry and the
        centroid offsets."""
        extra = self.extra
        if extra is None:
            return point_features
        return np.concatenate([point_features, extra], axis=1).astype(np.float32)


@dataclass(frozen=True, eq=False)
class VoxelInputs:
    """Inputs of the backbone stage (besides the point features).

    point_to_voxel: (P,) int64; voxel_xyz: (V0, 3) float32 voxel centres, world, metres;
    neighbours: per level (V_l, 27) int64; down: per transition (V_{l+1}, 8) int64;
    up_index: per transition (V_l,) int64 = parent * 8 + child slot.
    """

    point_to_voxel: np.ndarray
    voxel_xyz: np.ndarray
    neighbours: tuple[np.ndarray, ...]
    down: tuple[np.ndarray, ...]
    up_index: tuple[np.ndarray, ...]


@dataclass(frozen=True, eq=False)
class ProposalInputs:
    """center_index: (K,) int64 votes chosen by FPS; group_index: (K, S) int64 ball query."""

    center_index: np.ndarray
    group_index: np.ndarray


@dataclass(frozen=True, eq=False)
class RawDetections:
    """Kept detections. boxes: (N, 7) world; labels: (N,) int64; scores: (N,) float32;
    class_probs: (N, C); proposal: (N,) int64 index of the proposal each came from."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    class_probs: np.ndarray
    proposal: np.ndarray


def feature_boxes(
    boxes: Sequence[np.ndarray | None] | None, params: GlueParams
) -> list[np.ndarray] | None:
    """Network-pixel 2D boxes (M, 4) per frame to feature-map pixels (a frame's None: none)."""
    if boxes is None:
        return None
    s = 1.0 / params.feature_stride
    out = []
    for b in boxes:
        f = (np.zeros((0, 4), np.float32) if b is None
             else np.asarray(b, dtype=np.float32).reshape(-1, 4) * s)
        out.append(f)
    return out


def build_point_inputs(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    poses: np.ndarray,
    boxes: Sequence[np.ndarray] | None,
    params: GlueParams,
    rng: np.random.Generator,
    *,
    geometry: bool = True,
) -> PointInputs:
    """Scatter points (or lay the dense grid) and build the point stage's index inputs.

    depth: (F, h, w) float32 metres at feature resolution; intrinsics: (F, 3, 3) at feature
    resolution; poses: (F, 4, 4) camera-to-world; boxes: per frame (M_f, 4) feature pixels,
    or None to scatter whole images; geometry: see :func:`point_index_inputs`.
    """
    if params.point_sampling == "grid":
        pts = grid_points(depth, intrinsics, poses, params.grid_spacing)
        frame = np.full(len(pts), -1, dtype=np.int32)
    else:
        sp = scatter_points(depth, intrinsics, poses, boxes, params.min_spacing,
                            params.point_budget(boxes is None), rng)
        pts, frame = sp.points, sp.frame
    return point_index_inputs(pts, frame, poses, params, geometry=geometry, depth=depth,
                              intrinsics=intrinsics)


def point_index_inputs(
    points: np.ndarray, frame: np.ndarray, poses: np.ndarray, params: GlueParams, *,
    geometry: bool = True, depth: np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
) -> PointInputs:
    """The point stage's index inputs for given points: the KNN graph (zeros without the
    surface filter or point geometry), the view mask (for the no-multi-view ablation the
    one-view mask, with ``params.visibility`` the frames that see each point,
    :func:`runtime.visibility.visible_views`), and the point geometry when the model takes it.

    points: (P, 3) float world, metres; frame: (P,) int32 source frame, -1 for points that
    come from no frame (grid points); poses: (F, 4, 4) camera-to-world; geometry: False
    leaves ``PointInputs.geometry`` None whatever the model takes, for a caller that computes
    it later with :func:`point_geometry_of` (the pipeline, beside the point stage); depth
    (F, h, w) metres and intrinsics (F, 3, 3) at its resolution: the frames' depth, which the
    occlusion test needs (``params.visibility`` > 0).
    """
    pts = np.asarray(points)
    num_frames = len(poses)
    need_knn = (params.surface_filter or params.point_geometry) and len(pts)
    knn = (knn_graph(pts, params.knn_k) if need_knn
           else np.zeros((len(pts), params.knn_k), dtype=np.int64))
    geom = point_geometry_of(pts, frame, poses, knn, params) if geometry else None
    view_mask = None
    if not params.multiview:
        if (np.asarray(frame) < 0).any():
            raise ValueError("the no-multi-view ablation needs scattered points (each from a "
                             "frame), got grid points")
        view_mask = np.zeros((len(pts), num_frames), dtype=np.float32)
        view_mask[np.arange(len(pts)), frame] = 1.0
    elif params.visibility > 0:
        if depth is None or intrinsics is None:
            raise ValueError("the occlusion test (visibility > 0) needs the frames' depth and "
                             "intrinsics")
        view_mask = visible_views(pts, frame, depth, intrinsics, poses, params.visibility)
    return PointInputs(points=pts.astype(np.float32), frame=np.asarray(frame, np.int32),
                       knn=knn, view_mask=view_mask, geometry=geom)


def point_geometry_of(points: np.ndarray, frame: np.ndarray, poses: np.ndarray,
                      knn: np.ndarray, params: GlueParams) -> np.ndarray | None:
    """The backbone's point geometry (``runtime.geometry.point_geometry``: (P, 6) float32
    normals and viewing directions, world) when the model takes it, else None. Arguments as
    :func:`point_index_inputs`, with its ``knn`` graph."""
    if not params.point_geometry:
        return None
    return point_geometry(points, frame, poses, knn)


def backbone_frame(points: np.ndarray, geometry: np.ndarray | None,
                   params: GlueParams) -> BackboneFrame:
    """Points (P, 3) and their geometry (P, 6) or None, world frame, in the frame the 3D
    stages work in: with ``canonical_yaw`` the world turned by minus the scene's dominant
    horizontal direction (``runtime.geometry.frame_yaw``, the canonical yaw on a 1 degree
    grid), so that the same room gives the same voxels and the same boxes whatever the yaw of
    its world frame; else the world."""
    if not params.canonical_yaw or geometry is None:
        pts = np.asarray(points, np.float32)
        return BackboneFrame(motion=np.eye(4), points=pts, geometry=geometry,
                             centroids=_centroids(pts, params))
    motion = rotation_z(-frame_yaw(geometry))
    pts = (np.asarray(points, np.float64) @ motion[:3, :3].T).astype(np.float32)
    return BackboneFrame(motion=motion, points=pts,
                         geometry=rotate_geometry(geometry, motion[:3, :3]),
                         centroids=_centroids(pts, params))


def _centroids(points: np.ndarray, params: GlueParams) -> np.ndarray | None:
    if not params.centroid_radii:
        return None
    return centroid_offsets(points, params.centroid_radii)


def detections_to_world(det: RawDetections, frame: BackboneFrame) -> RawDetections:
    """Detections made in a :class:`BackboneFrame`, with their boxes back in the world."""
    if np.array_equal(frame.motion, np.eye(4)):
        return det
    return replace(det, boxes=move_boxes(det.boxes, np.linalg.inv(frame.motion)))


def refine_detections(det: RawDetections, boxes: Sequence[np.ndarray | None],
                      labels: Sequence[np.ndarray | None], K: np.ndarray, poses: np.ndarray,
                      params: GlueParams, score_threshold: float | None = None
                      ) -> RawDetections:
    """World detections fitted to the frames' 2D boxes and rescored by their multi-view
    support (:func:`runtime.refine.refine_boxes` with ``params.refine``), then the class-aware
    NMS again at ``params.nms_iou`` (duplicates of one object meet once they are fitted to the
    same 2D boxes); in the order of the new scores. A ``score_threshold`` above the candidate
    threshold ``params.score_threshold`` drops the detections whose new score is below it; at
    the candidate threshold every candidate stays, however low its support made it (the tail
    of the precision-recall curve that AP needs).

    boxes / labels: per frame (M_f, 4) network pixels / (M_f,) class ids; a frame's None: its
    2D boxes are not known (a frame given no boxes2d file), and it takes no part, where an
    empty array says that the frame saw no object; K: (F, 3, 3) network pixels; poses:
    (F, 4, 4) camera-to-world. Without ``params.refine`` or detections, ``det`` itself.
    """
    if params.refine is None or not len(det.boxes):
        return det
    thr = params.score_threshold if score_threshold is None else float(score_threshold)
    if thr > params.score_threshold:
        # the support is at most 1, so a detection below a display threshold stays below it;
        # and, scored lower than every detection shown, it can suppress none of them
        det = _subset(det, np.flatnonzero(det.scores >= thr))
        if not len(det.boxes):
            return det
    known = [j for j, (b, lab) in enumerate(zip(boxes, labels))
             if b is not None and lab is not None]
    fb = [np.asarray(boxes[j]).reshape(-1, 4) for j in known]
    fl = [np.asarray(labels[j]).reshape(-1) for j in known]
    Kf = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(poses), 3, 3))[known]
    fitted, _, support = refine_boxes(det.boxes, det.labels, fb, fl, Kf,
                                      np.asarray(poses)[known], params.image_size,
                                      params.refine)
    scores = det.scores
    if params.refine.rescore > 0:
        scores = (scores * support ** params.refine.rescore).astype(np.float32)
    order = np.argsort(-scores, kind="stable")
    keep = order[rotated_nms_3d(fitted[order], scores[order], det.labels[order],
                                params.nms_iou)]
    if thr > params.score_threshold:  # a display threshold; the candidates all stay (for AP)
        keep = keep[scores[keep] >= thr]
    return RawDetections(boxes=fitted[keep], labels=det.labels[keep], scores=scores[keep],
                         class_probs=det.class_probs[keep], proposal=det.proposal[keep])


def _subset(det: RawDetections, index: np.ndarray) -> RawDetections:
    return RawDetections(boxes=det.boxes[index], labels=det.labels[index],
                         scores=det.scores[index], class_probs=det.class_probs[index],
                         proposal=det.proposal[index])


def build_voxel_inputs(points: np.ndarray, params: GlueParams) -> VoxelInputs:
    """Voxelise points (P, 3) and build the U-Net's index maps for every level."""
    vox = voxelize(points, params.voxel_size)
    maps = build_unet_maps(vox.coords, params.unet_levels)
    xyz = ((vox.coords.astype(np.float64) + 0.5) * params.voxel_size).astype(np.float32)
    return VoxelInputs(
        point_to_voxel=vox.point_to_voxel,
        voxel_xyz=xyz,
        neighbours=tuple(lv.neighbours for lv in maps.levels),
        down=tuple(t.down for t in maps.transitions),
        up_index=tuple(t.up_parent * 8 + t.up_offset for t in maps.transitions),
    )


def build_proposal_inputs(vote_xyz: np.ndarray, params: GlueParams) -> ProposalInputs:
    """FPS of ``num_proposals`` votes (N, 3) and a ball query of votes around each."""
    centers = farthest_point_sampling(vote_xyz, params.num_proposals)
    groups = ball_query(vote_xyz, vote_xyz[centers], params.vote_radius, params.vote_nsample,
                        spread=params.vote_spread)
    return ProposalInputs(center_index=centers, group_index=groups)


def select_detections(
    center: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    objectness: np.ndarray,
    class_probs: np.ndarray,
    params: GlueParams,
    score_threshold: float | None = None,
) -> RawDetections:
    """Score, threshold and class-aware rotated 3D NMS of the decoded proposals, keeping at
    most ``max_detections`` (the NMS stops there: nothing after it could be kept).

    center, size: (K, 3); yaw: (K,); objectness: (K,); class_probs: (K, C).
    score = objectness x the probability of the best class.

    With ``params.fuse_iou`` > 0 each kept box's centre becomes the score-weighted mean of the
    candidates overlapping it (:func:`runtime.nms.fuse_centres`) and the NMS runs again on the
    fused boxes, which removes the duplicates that now coincide. The candidates are those at
    ``params.score_threshold`` (or the lower ``score_threshold`` asked for), and the asked
    threshold filters the result, so a higher display threshold only drops detections; it
    never moves one.
    """
    thr = params.score_threshold if score_threshold is None else float(score_threshold)
    fuse = params.fuse_iou > 0
    base = min(thr, params.score_threshold) if fuse else thr
    labels = class_probs.argmax(axis=1).astype(np.int64)
    scores = (objectness * class_probs.max(axis=1)).astype(np.float32)
    boxes = np.concatenate([center, size, yaw[:, None]], axis=1).astype(np.float64)
    keep = np.flatnonzero(scores >= base)
    order = keep[np.argsort(-scores[keep], kind="stable")]
    pos = rotated_nms_3d(boxes[order], scores[order], labels[order], params.nms_iou,
                         max_keep=params.max_detections)  # positions in order
    kept = order[pos]
    if fuse and kept.size:
        boxes[kept] = fuse_centres(boxes[order], scores[order], labels[order], pos,
                                   params.fuse_iou)
        kept = kept[rotated_nms_3d(boxes[kept], scores[kept], labels[kept], params.nms_iou)]
        kept = kept[scores[kept] >= thr]
    return RawDetections(boxes=boxes[kept], labels=labels[kept], scores=scores[kept],
                         class_probs=class_probs[kept], proposal=kept.astype(np.int64))
