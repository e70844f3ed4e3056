"""``sdk.Detector``: posed RGB frames (or a scene directory) in, oriented 3D boxes out.

    from sdk import Detector, load_scene
    detector = Detector()                      # the shipped bundle under models/
    result = detector.detect(load_scene("scans/scene0000_00"))
    for d in result.detections:
        print(d.label, d.score, d.center, d.size, d.yaw)

With a bundle that has the reconstruction branch, ``detect(..., meshes=True)`` also decodes
a complete mesh per detection (``result.meshes``: detection index -> trimesh, world frame).

Torch-free: numpy, onnxruntime and the glue of ``runtime/``. Inputs are validated here with
the scene contract's helpers; anything a caller can get wrong raises ``ValueError`` (a
``SceneError``) naming the frame and the field.
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.boxes import box_corners
from runtime.boxes2d import FrameBoxes
from runtime.bundle import Bundle, BundleError, load_bundle
from runtime.keyframes import select_keyframes
from runtime.mvdepth import MultiViewDepthParams
from runtime.pipeline import OnnxStageRunner, Pipeline, StageRunner
from runtime.preprocess import (
    FrameStream,
    depth_on_color_grid,
    frame_to_network,
    images_to_tensor,
    map_frames,
    scale_boxes,
)
from runtime.reach import ModelReach
from runtime.scene import (
    Box2D,
    Frame,
    Scene,
    SceneError,
    SceneWarning,
    read_color,
    read_scene,
    validate_boxes2d,
    validate_depth,
    validate_image,
    validate_intrinsics,
    validate_pose,
)

DEFAULT_KEYFRAMES = 50  # the paper's evaluation setting

BOX_SOURCES = ("given", "bundle", "user", "none")
"""Where a detection run's 2D boxes came from (``DetectionResult.box_source``): given with the
frames, the bundle's 2D detector, the user's 2D detector (``Detector(detector2d=...)``), or
none (whole images scattered)."""

BOX_SOURCE_TEXT = {
    "given": "inside the 2D boxes given with the scene",
    "bundle": "inside the 2D boxes of the bundle's 2D detector",
    "user": "inside the 2D boxes of your 2D detector",
    "none": "whole images",
}
"""How summaries and pictures name each :data:`BOX_SOURCES` entry."""


BUNDLE_ENV = "SCATTERDET_BUNDLE"
"""Environment variable naming the default bundle directory (overrides the shipped one)."""


SHIPPED_BUNDLE = "scatterdet-synth"
"""Name of the shipped bundle: ``models/<name>`` in the repository, ``sdk/bundles/<name>`` in
an installed wheel (setup.py copies the files its manifest names there)."""


def default_bundle_path() -> Path:
    """The default bundle: ``$SCATTERDET_BUNDLE`` when set, else the shipped one: the package
    data of an installed wheel (``sdk/bundles/scatterdet-synth``) or, in a checkout or an
    editable install, ``models/scatterdet-synth`` beside the packages."""
    env = os.environ.get(BUNDLE_ENV)
    if env:
        return Path(env).expanduser()
    here = Path(__file__).resolve().parent
    packaged = here / "bundles" / SHIPPED_BUNDLE
    if packaged.is_dir():
        return packaged
    return here.parent / "models" / SHIPPED_BUNDLE


@dataclass(frozen=True)
class Detection:
    """One detected object.

    center: (x, y, z) world frame, metres, the box's geometric centre; size: (dx, dy, dz)
    full extents along the box axes; yaw: radians about +z; corners: (8, 3) world frame.
    """

    label: str
    class_id: int
    score: float
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    corners: np.ndarray

    @property
    def box(self) -> np.ndarray:
        """(7,) float64 ``[x, y, z, dx, dy, dz, yaw]``."""
        return np.array([*self.center, *self.size, self.yaw], dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "score": round(self.score, 5),
                "center": [round(v, 5) for v in self.center],
                "size": [round(v, 5) for v in self.size], "yaw": round(self.yaw, 5),
                "corners": np.round(self.corners, 5).tolist()}


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """What :meth:`Detector.detect` returns.

    detections: kept objects, highest score first; points: (P, 3) float32 scattered points,
    world frame; surface_scores: (P,) float32 in (0, 1); keyframes: ids of the frames used;
    frames: those frames (for drawing); skipped: frames left out, with the reason;
    timings: milliseconds per stage and glue step (and "total"), in pipeline order;
    meshes: with ``detect(..., meshes=True)``, detection index -> its reconstructed
    ``trimesh.Trimesh`` (world frame, metres, placed by the box; an index is absent when the
    decoded shape had no surface), else None; shape_codes: (N, D) float32 of the detections
    when the bundle has the reconstruction branch, else None; depth: (F, h, w) float32 metres,
    the predicted depth of each keyframe at the network's feature resolution; frame_motion:
    (4, 4) world -> the frame the 3D stages worked in (the scene's canonical yaw, or identity);
    box_source: where the 2D boxes came from (:data:`BOX_SOURCES`); boxes2d: per keyframe
    the 2D boxes the run used, in pixels of that frame's image (None: the frame had none, or
    whole images were scattered).
    """

    detections: tuple[Detection, ...]
    points: np.ndarray
    surface_scores: np.ndarray
    keyframes: tuple[int, ...]
    frames: tuple[Frame, ...]
    skipped: tuple[str, ...]
    timings: dict[str, float]
    model: dict[str, str]
    used_2d_boxes: bool
    meshes: Mapping[int, Any] | None = None
    shape_codes: np.ndarray | None = None
    depth: np.ndarray | None = None
    frame_motion: np.ndarray | None = None
    box_source: str = "none"
    boxes2d: tuple[tuple[Box2D, ...] | None, ...] | None = None

    @property
    def boxes(self) -> np.ndarray:
        """(N, 7) float64 boxes of all detections."""
        return np.array([d.box for d in self.detections]).reshape(-1, 7)

    @property
    def labels(self) -> np.ndarray:
        return np.array([d.class_id for d in self.detections], dtype=np.int64)

    @property
    def scores(self) -> np.ndarray:
        return np.array([d.score for d in self.detections], dtype=np.float32)

    def to_dict(self, include_points: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": self.model,
            "detections": [d.to_dict() for d in self.detections],
            "keyframes": list(self.keyframes),
            "used_2d_boxes": self.used_2d_boxes,
            "box_source": self.box_source,
            "warnings": list(self.skipped),
            "timings_ms": {k: round(v, 3) for k, v in self.timings.items()},
        }
        if self.box_source in ("bundle", "user") and self.boxes2d is not None:
            out["boxes2d"] = {
                str(k): [{"label": b.label, "bbox": [round(v, 2) for v in b.bbox],
                          "score": round(b.score, 4)} for b in (bs or ())]
                for k, bs in zip(self.keyframes, self.boxes2d)}
        if include_points:
            out["points"] = np.round(self.points, 4).tolist()
            out["surface_scores"] = np.round(self.surface_scores, 4).tolist()
        return out


@dataclass(frozen=True, eq=False)
class NetworkInputs:
    """A scene's keyframes at the network's input, what :meth:`Detector.prepare` returns and
    ``Pipeline.run`` takes.

    images: (F, 3, H, W) float32 RGB in [0, 1] at the bundle's network size; K_net: (F, 3, 3)
    float64 intrinsics of those images, pixels; poses: (F, 4, 4) float64 camera-to-world;
    boxes: per frame (M_f, 4) float network pixels and labels: per frame (M_f,) int64 (a
    frame's None: it was given no 2D boxes), or None (whole images); oracle_depth: (F, h, w)
    float32 metres at feature resolution, or None; frames: the keyframes; skipped: frames left
    out, with the reason.
    """

    images: np.ndarray
    K_net: np.ndarray
    poses: np.ndarray
    boxes: list[np.ndarray | None] | None
    labels: list[np.ndarray | None] | None
    oracle_depth: np.ndarray | None
    frames: tuple[Frame, ...]
    skipped: tuple[str, ...]
    used_2d_boxes: bool


@dataclass(frozen=True, eq=False)
class _KeyframePlan:
    """A validated scene's keyframes, before decoding: :meth:`to_network` brings one to the
    network's input (on the frame pool), :meth:`inputs` assembles the results."""

    frames: tuple[Frame, ...]
    skipped: tuple[str, ...]
    with_boxes: bool
    size: tuple[int, int]
    feature_size: tuple[int, int]
    oracle_depth: bool

    def to_network(self, f: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """One keyframe decoded (when read from a file) and resized to the network's size:
        the (h, w, 3) uint8 image, its (3, 3) intrinsics and the oracle depth or None."""
        small, Kn = frame_to_network(f.color(), f.K, self.size)
        if not self.oracle_depth:
            return small, Kn, None
        d = f.depth_m()
        if d is None:
            raise SceneError(f"frame {f.frame_id}: oracle depth asked for but the frame "
                             "has no depth")
        return small, Kn, depth_on_color_grid(d, f.depth_K, f.K, f.image_size,
                                              self.feature_size)

    def inputs(self, prepared: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
               images: np.ndarray | None = None) -> NetworkInputs:
        """The network inputs from every keyframe's :meth:`to_network`; ``images``: their
        tensor when already made (a ``FrameStream``'s)."""
        size = self.size
        boxes: list[np.ndarray | None] = []
        labels: list[np.ndarray | None] = []
        for f in self.frames if self.with_boxes else ():
            if f.boxes2d is None:  # not given (no boxes2d file): no points, no part in the fit
                boxes.append(None)
                labels.append(None)
                continue
            sx, sy = size[0] / f.image_size[0], size[1] / f.image_size[1]
            boxes.append(scale_boxes(np.array([b.bbox for b in f.boxes2d]).reshape(-1, 4),
                                     sx, sy))
            labels.append(np.array([b.class_id for b in f.boxes2d], dtype=np.int64))
        if images is None:
            images = images_to_tensor(np.stack([p[0] for p in prepared]))
        return NetworkInputs(
            images=images, K_net=np.stack([p[1] for p in prepared]),
            poses=np.stack([f.pose for f in self.frames]),
            boxes=boxes if self.with_boxes else None, labels=labels if self.with_boxes else None,
            oracle_depth=(np.stack([p[2] for p in prepared if p[2] is not None])
                          if self.oracle_depth else None),
            frames=self.frames, skipped=self.skipped, used_2d_boxes=self.with_boxes)


def _as_frame(item: Any, index: int) -> Frame | None:
    """A caller's frame (a Frame or a mapping with image, K, pose[, boxes2d, depth]) as a
    validated Frame; None (with a warning) when its pose holds NaN or inf."""
    where = f"frame {index}"
    if isinstance(item, Frame):
        return item
    if not isinstance(item, Mapping):
        raise SceneError(f"{where}: expected a Frame or a mapping with image, K and pose, got "
                         f"{type(item).__name__}")
    for key in ("image", "K", "pose"):
        if key not in item:
            raise SceneError(f"{where}: missing '{key}'")
    image = item["image"]
    if isinstance(image, (str, Path)):
        image = read_color(Path(image))
    image = validate_image(image, f"{where}.image")
    size = (int(image.shape[1]), int(image.shape[0]))
    K = validate_intrinsics(item["K"], f"{where}.K")
    pose = validate_pose(item["pose"], f"{where}.pose")
    if pose is None:
        warnings.warn(f"{where}.pose holds NaN or inf; frame skipped", SceneWarning,
                      stacklevel=3)
        return None
    boxes = item.get("boxes2d")
    b2 = None if boxes is None else validate_boxes2d(boxes, size, f"{where}.boxes2d")
    depth = item.get("depth")
    d = None if depth is None else validate_depth(depth, f"{where}.depth")
    return Frame(frame_id=int(item.get("frame_id", index)), K=K, pose=pose, image_size=size,
                 image=image, depth=d, boxes2d=b2)


def load_scene(path: str | Path) -> Scene:
    """Read a scene directory of the contract (``shared/FORMAT.md``)."""
    return read_scene(path)


class Detector:
    """Multi-view 3D detection with an ONNX bundle.

    bundle: a bundle directory (default: the shipped one); providers: onnxruntime execution
    providers (default CPU; "cuda" / "tensorrt" when available, CPU last); threads: intra-op
    threads per session (default: onnxruntime's); cpu_mem_arena: onnxruntime's CPU arena
    allocator (off: every tensor goes back to the C heap when freed; ``scatterdet serve``
    turns it off, ``service.inference.SERVICE_CPU_MEM_ARENA``); arena_shrinkage: hand the
    arena's free memory back after every stage run (slower: each run faults its tensors in
    again); intra_op_spinning: onnxruntime's intra-op threads busy-wait after a run; all three
    default to the bundle's setting (``SessionSettings``).

    detector2d: what finds 2D boxes in frames that come without them. "bundle" (the
    default): the bundle's own 2D detector where it has one (else whole images); None or
    "none": none, whole images are scattered; a path to an ONNX 2D detector (the YOLO family's
    ``(1, 4 + C, N)`` export or torchvision-style ``boxes / labels / scores``), a callable
    (RGB image -> list of ``{label, bbox, score}``) or an adapter of ``sdk.detector2d``.
    detector2d_classes: the user detector's label -> class-name map (a mapping, a JSON file
    or string, or "coco"; default: the COCO names, or the ONNX file's ``names``);
    detector2d_threshold: the least score of the user detector's boxes (default 0.3).
    2D boxes given with the frames always win.

    multiview_depth: refine the image stage's depth by the bundle's plane sweep over each
    keyframe's posed neighbours before scattering (``runtime.mvdepth``; the default, where the
    bundle has one); False scatters the monocular depth. ``threads`` also bounds the sweep's
    threads.
    """

    def __init__(self, bundle: str | Path | Bundle | None = None, *,
                 providers: Sequence[str] | None = None, threads: int | None = None,
                 cpu_mem_arena: bool | None = None,
                 arena_shrinkage: bool | None = None,
                 intra_op_spinning: bool | None = None,
                 detector2d: Any = "bundle",
                 detector2d_classes: Any = None,
                 detector2d_threshold: float | None = None,
                 multiview_depth: bool = True) -> None:
        if bundle is None:
            bundle = default_bundle_path()
            if not bundle.is_dir():
                raise BundleError(
                    f"no default bundle at {bundle}: pass Detector(bundle_dir) or set "
                    f"{BUNDLE_ENV} to a bundle directory (`scatterdet export` writes one)")
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        chosen = {"cpu_mem_arena": cpu_mem_arena, "arena_shrinkage": arena_shrinkage,
                  "intra_op_spinning": intra_op_spinning}
        for name, value in chosen.items():
            if value is not None and not isinstance(value, bool):
                raise TypeError(f"{name} must be True, False or None, got {value!r}")
        settings = dataclasses.replace(self.bundle.session_settings,
                                       **{k: v for k, v in chosen.items() if v is not None})
        self.session_settings = settings
        if not isinstance(multiview_depth, bool):
            raise TypeError(f"multiview_depth must be True or False, got {multiview_depth!r}")
        self.pipeline = Pipeline(self.bundle, OnnxStageRunner(
            self.bundle, providers=providers, threads=threads, settings=settings))
        if not multiview_depth:
            self.pipeline = self.pipeline.with_multiview_depth(None)
        if threads is not None:
            self.pipeline.sweep_threads = threads
        self.classes = self.bundle.classes
        self.model_info = {"name": self.bundle.model_name, "version": self.bundle.model_version}
        self.keyframes = self.bundle.keyframes or DEFAULT_KEYFRAMES
        self.default_score_threshold = self.bundle.default_score_threshold
        self.default_score_threshold_no_boxes = self.bundle.default_score_threshold_no_boxes
        self.default_score_threshold_detector2d = (
            self.bundle.default_score_threshold_detector2d)
        self.user_detector2d = _user_detector2d(detector2d, detector2d_classes,
                                                detector2d_threshold)
        self.bundle_detector2d = (isinstance(detector2d, str) and detector2d == "bundle"
                                  and self.pipeline.has_detector2d)

    @classmethod
    def from_runner(cls, runner: StageRunner, glue: Any, classes: Sequence[str],
                    model_info: Mapping[str, str] | None = None,
                    shape_grid: int | None = None, *, no_box_detector: bool = False,
                    multiview_depth: MultiViewDepthParams | None = None) -> Detector:
        """A Detector over any StageRunner (e.g. eager PyTorch for evaluation and benchmarks);
        shape_grid: marching-cubes cells per axis when the runner has the reconstruction
        branch; no_box_detector: the runner has the no-box detector's stages;
        multiview_depth: the plane sweep on the depth (see ``Pipeline.with_params``)."""
        self = cls.__new__(cls)
        self.bundle = None  # type: ignore[assignment]
        self.pipeline = Pipeline.with_params(glue, len(classes), runner, shape_grid,
                                             no_box_detector=no_box_detector,
                                             multiview_depth=multiview_depth)
        self.classes = tuple(classes)
        self.model_info = dict(model_info or {"name": "scatterdet", "version": "torch"})
        self.keyframes = DEFAULT_KEYFRAMES
        self.default_score_threshold = None
        self.default_score_threshold_no_boxes = None
        self.default_score_threshold_detector2d = None
        self.user_detector2d = None
        self.bundle_detector2d = self.pipeline.has_detector2d
        return self

    @property
    def detector2d_source(self) -> str:
        """What finds 2D boxes in frames without them: "user", "bundle" or "none"."""
        if self.user_detector2d is not None:
            return "user"
        return "bundle" if self.bundle_detector2d else "none"

    @property
    def candidate_threshold(self) -> float:
        """The lowest score the pipeline keeps before NMS (the bundle's glue); evaluation
        scores every such candidate, which AP needs."""
        return float(self.pipeline.glue.score_threshold)

    @property
    def has_reconstruction(self) -> bool:
        """Whether ``detect(..., meshes=True)`` can decode meshes (the bundle has the
        reconstruction branch: a ``shape_decoder`` stage and the proposals' shape codes)."""
        return self.pipeline.has_reconstruction

    def prepare(
        self,
        scene: Scene | str | Path | Sequence[Any],
        *,
        use_2d_boxes: bool = True,
        max_frames: int | None = None,
        oracle_depth: bool = False,
    ) -> NetworkInputs:
        """Validate a scene, select its keyframes and bring them to the network's input: what
        :meth:`detect` runs the pipeline on (arguments as there)."""
        plan = self._plan(scene, use_2d_boxes=use_2d_boxes, max_frames=max_frames,
                          oracle_depth=oracle_depth)
        return plan.inputs(map_frames(plan.to_network, plan.frames))

    def _plan(self, scene: Scene | str | Path | Sequence[Any], *, use_2d_boxes: bool,
              max_frames: int | None, oracle_depth: bool) -> _KeyframePlan:
        """Validate a scene and select its keyframes: :meth:`prepare` but the decoding."""
        skipped: list[str] = []
        if isinstance(scene, (str, Path)):
            scene = read_scene(scene)
        if isinstance(scene, Scene):
            frames = list(scene.frames)
            skipped = [s.reason for s in scene.skipped]
        else:
            if isinstance(scene, (bytes, np.ndarray)) or not isinstance(scene, Sequence):
                raise SceneError("detect() takes a Scene, a scene directory or a sequence of "
                                 "frames")
            frames = []
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", SceneWarning)
                for i, item in enumerate(scene):
                    f = _as_frame(item, i)
                    if f is not None:
                        frames.append(f)
            skipped = [str(w.message) for w in caught if issubclass(w.category, SceneWarning)]
        if not frames:
            raise SceneError("no valid frame to detect in"
                             + (f" ({len(skipped)} skipped)" if skipped else ""))
        reach = ModelReach.of(self.bundle)  # refused here by frame, not deep in the voxels
        for f in frames:
            why = None if reach is None else reach.problem(f.K, f.image_size, f.pose)
            if why is not None:
                raise SceneError(f"frame {f.frame_id}: {why}")
        n_max = self.keyframes if max_frames is None else int(max_frames)
        if n_max < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        poses = np.stack([f.pose for f in frames])
        with_boxes = use_2d_boxes and any(f.boxes2d is not None for f in frames)
        has_boxes = np.array([bool(f.boxes2d) for f in frames]) if with_boxes else \
            np.zeros(len(frames), bool)
        keys = select_keyframes(poses, has_boxes, n_max)
        return _KeyframePlan(frames=tuple(frames[int(i)] for i in keys),
                             skipped=tuple(skipped), with_boxes=bool(with_boxes),
                             size=tuple(self.pipeline.glue.image_size),  # type: ignore[arg-type]
                             feature_size=self.pipeline.glue.feature_size,
                             oracle_depth=oracle_depth)

    def detect(
        self,
        scene: Scene | str | Path | Sequence[Any],
        *,
        use_2d_boxes: bool = True,
        max_frames: int | None = None,
        score_threshold: float | None = None,
        oracle_depth: bool = False,
        seed: int = 0,
        meshes: bool = False,
        refine: bool = True,
    ) -> DetectionResult:
        """Detect objects.

        scene: a Scene, a scene directory, or a sequence of frames (Frame, or mappings with
            ``image`` ((H, W, 3) uint8 RGB array or a file path), ``K`` (3x3 or 4x4),
            ``pose`` (4x4 camera-to-world) and optional ``boxes2d`` (list of
            {"label", "bbox", "score"}) and ``depth``).
        use_2d_boxes: scatter inside the frames' 2D boxes (when they have any); False
            scatters whole images. max_frames: keyframes used (default 50).
        score_threshold: keep detections scoring at least this; default: the bundle's
            ``default_score_threshold`` (chosen on val), or where no 2D boxes are used its
            ``default_score_threshold_no_boxes`` (chosen on val in that mode, whose scores run
            lower) when the manifest has one; else the candidate threshold.
        oracle_depth: scatter from the frames' depth instead of the predicted depth.
        meshes: also decode each detection's mesh (``result.meshes``); a BundleError (a
            ValueError) when the bundle has no reconstruction branch.
        refine: fit the detections to the frames' 2D boxes and rescore them, where the bundle
            has the multi-view refinement (its manifest's ``refine``; used only with 2D
            boxes); False: the boxes as the detection head decoded them.
        """
        if meshes and not self.has_reconstruction:
            raise BundleError("meshes=True needs a bundle with the reconstruction branch (a "
                              "shape_decoder stage); this one has none: export a checkpoint "
                              "trained with the recon stage (`scatterdet train --steps "
                              "recon=N`)")
        t0 = time.perf_counter()
        plan = self._plan(scene, use_2d_boxes=use_2d_boxes, max_frames=max_frames,
                          oracle_depth=oracle_depth)
        source = "given" if plan.with_boxes else "none"
        extra_ms: dict[str, float] = {}
        if use_2d_boxes and not plan.with_boxes and self.detector2d_source != "none":
            source = self.detector2d_source
            if source == "user":
                t_user = time.perf_counter()
                plan = self._user_boxes(plan)
                extra_ms["detector2d"] = (time.perf_counter() - t_user) * 1e3
        prep_ms = (time.perf_counter() - t0) * 1e3 - sum(extra_ms.values())
        pipe = self.pipeline
        if not refine and pipe.glue.refine is not None:
            pipe = pipe.with_glue(dataclasses.replace(pipe.glue, refine=None))
        if score_threshold is None:
            score_threshold = self._default_threshold(source)
        encoded = None
        if pipe.overlap:
            # the image encoder runs on the first keyframes while the frame pool decodes the
            # next
            stream = FrameStream(plan.to_network, plan.frames, plan.size)
            encoded = pipe.encode(stream)
            net = plan.inputs(stream.results, images=stream.images)
        else:
            net = plan.inputs(map_frames(plan.to_network, plan.frames))
            prep_ms = (time.perf_counter() - t0) * 1e3 - sum(extra_ms.values())
        boxes, labels = net.boxes, net.labels
        used: tuple[tuple[Box2D, ...] | None, ...] | None = (
            tuple(f.boxes2d for f in net.frames) if plan.with_boxes else None)
        if source == "bundle":
            if encoded is None:
                encoded = pipe.encode([net.images])
            found, extra_ms["detector2d"] = pipe.detect_boxes2d(net.images, encoded)
            boxes = [fb.boxes for fb in found]
            labels = [fb.labels for fb in found]
            used = tuple(self._image_boxes(fb, f, plan.size) for fb, f in zip(found, net.frames))
        res = pipe.run(net.images, net.K_net, net.poses, boxes, labels,
                       rng=np.random.default_rng(seed), oracle_depth=net.oracle_depth,
                       score_threshold=score_threshold, encoded=encoded,
                       predicted_boxes=source == "bundle")
        det = res.detections
        corners = box_corners(det.boxes) if len(det.boxes) else np.zeros((0, 8, 3))
        detections = tuple(
            Detection(label=self.classes[int(lab)], class_id=int(lab), score=float(sc),
                      center=tuple(float(v) for v in b[:3]),  # type: ignore[arg-type]
                      size=tuple(float(v) for v in b[3:6]),  # type: ignore[arg-type]
                      yaw=float(b[6]), corners=c)
            for b, lab, sc, c in zip(det.boxes, det.labels, det.scores, corners))
        timings = {"preprocess": prep_ms, **extra_ms, **res.timings}
        codes = res.shape_codes
        mesh_map: dict[int, Any] | None = None
        if meshes:
            t_mesh = time.perf_counter()
            if codes is None:  # no points were scattered: no detections either
                codes = np.zeros((0, 1), np.float32)
            placed = pipe.meshes(codes, det.boxes)
            mesh_map = {i: m for i, m in enumerate(placed) if m is not None}
            timings["meshes"] = (time.perf_counter() - t_mesh) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return DetectionResult(
            detections=detections, points=res.points, surface_scores=res.surface_score,
            keyframes=tuple(int(f.frame_id) for f in net.frames), frames=net.frames,
            skipped=net.skipped, timings=timings, model=dict(self.model_info),
            used_2d_boxes=source != "none", meshes=mesh_map, shape_codes=codes,
            depth=res.depth, frame_motion=res.frame_motion, box_source=source, boxes2d=used)

    def _default_threshold(self, source: str) -> float | None:
        """The bundle's default score threshold for a run whose boxes came from ``source``."""
        if source == "none" and self.default_score_threshold_no_boxes is not None:
            return self.default_score_threshold_no_boxes
        if source == "bundle" and self.default_score_threshold_detector2d is not None:
            return self.default_score_threshold_detector2d
        return self.default_score_threshold

    def _user_boxes(self, plan: _KeyframePlan) -> _KeyframePlan:
        """The plan's keyframes with the user's 2D detector's boxes (each image decoded once:
        the frame keeps it for the network input)."""
        assert self.user_detector2d is not None
        frames = []
        for f in plan.frames:
            image = f.color()
            found = self.user_detector2d(image)
            frames.append(dataclasses.replace(f, image=image, boxes2d=tuple(found)))
        return dataclasses.replace(plan, frames=tuple(frames), with_boxes=True)

    def _image_boxes(self, found: FrameBoxes, frame: Frame, size: tuple[int, int]
                     ) -> tuple[Box2D, ...]:
        """The bundle detector's boxes of one keyframe (network pixels) in the frame's own
        image pixels."""
        w, h = frame.image_size
        fb = found.scaled(w / size[0], h / size[1])
        out = []
        for b, lab, sc in zip(fb.boxes, fb.labels, fb.scores):
            x0, x1 = float(np.clip(b[0], 0, w)), float(np.clip(b[2], 0, w))
            y0, y1 = float(np.clip(b[1], 0, h)), float(np.clip(b[3], 0, h))
            if x1 > x0 and y1 > y0:
                out.append(Box2D(label=self.classes[int(lab)], bbox=(x0, y0, x1, y1),
                                 score=float(sc)))
        return tuple(out)


def _user_detector2d(spec: Any, classes: Any, threshold: float | None) -> Any:
    """The user's 2D detector adapter of ``Detector(detector2d=...)``; None for "bundle"
    or None."""
    if spec is None or spec is False or (isinstance(spec, str) and spec in ("bundle", "none")):
        if classes is not None:
            raise ValueError("detector2d_classes is given but detector2d names no detector "
                             "of your own (a path to an ONNX file or a callable)")
        return None
    from sdk.detector2d import as_detector2d, load_class_map

    class_map = load_class_map(classes) if isinstance(classes, (str, Path)) else classes
    kwargs = {} if threshold is None else {"score_threshold": float(threshold)}
    return as_detector2d(spec, class_map=class_map, **kwargs)
