"""The inference pipeline: the four learned stages chained through the glue, timed. Torch-free.

    images -> [image_encoder] -> depth [-> mvdepth.multiview_depth] (or oracle depth)
           -> glue.build_point_inputs
           -> preprocess.stack_class_maps -> [point_features] -> glue.build_voxel_inputs
              (the point geometry, the 3D frame and the voxels run beside [point_features])
           -> [backbone] -> glue.build_proposal_inputs -> [proposal] -> glue.select_detections
    (reconstruction bundles) kept detections' shape codes -> [shape_decoder] on the unit grid
           -> meshing.mesh_from_logits -> meshing.place_mesh (see :meth:`Pipeline.meshes`)

The learned stages run behind a :class:`StageRunner`: four callables taking the stage's
named input arrays and returning its named output arrays (names as in the bundle manifest).
:class:`OnnxStageRunner` runs the bundle's onnxruntime sessions; ``export.torch_runner``
provides the eager-PyTorch twin for parity and benchmarks (torch stays out of ``runtime/``).
The chaining mirrors ``train.model.ScatterDet.forward_sample``: the same glue, called the same
way, so that training, export parity and deployment agree.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from runtime.boxes2d import FrameBoxes, decode_boxes2d
from runtime.bundle import (
    NO_BOX_STAGES,
    PREDICTED_BOX_STAGES,
    SHAPE_CODE,
    Bundle,
    BundleError,
    Detector2DParams,
    SessionSettings,
    create_sessions,
    run_stage,
    stage_run_options,
)
from runtime.glue import (
    BackboneFrame,
    GlueParams,
    PointInputs,
    RawDetections,
    VoxelInputs,
    backbone_frame,
    build_point_inputs,
    build_proposal_inputs,
    build_voxel_inputs,
    detections_to_world,
    feature_boxes,
    point_geometry_of,
    point_index_inputs,
    refine_detections,
    select_detections,
)
from runtime.meshing import decode_grid, mesh_from_logits, place_mesh
from runtime.mvdepth import MultiViewDepthParams, multiview_depth
from runtime.nms import merge_passes
from runtime.parallel import shared_thread_pool
from runtime.preprocess import stack_class_maps
from runtime.scene import scale_intrinsics

__all__ = [
    "EncodedFrames",
    "OnnxStageRunner",
    "Pipeline",
    "PipelineResult",
    "RecordingRunner",
    "StageDispatch",
    "StageRunner",
    "StepHook",
    "OVERLAPPED_STEPS",
    "join_chunks",
]

Arrays = dict[str, np.ndarray]

OVERLAPPED_STEPS = ("point_geometry", "backbone_frame", "build_voxel_inputs")
"""Glue steps that :meth:`Pipeline.run` runs beside the point_features stage (they need the
points, not their features): their timings are their own durations in the worker thread and
not on the request's critical path; ``overlap_wait`` is what the run waited for them after the
stage returned."""

OVERLAP_WORKERS = 4
"""Threads of the shared pool that runs the :data:`OVERLAPPED_STEPS` (one per request that
runs at the same time, up to this)."""

StepHook = Callable[[str], AbstractContextManager[Any]]
"""``hook(step_name)`` returns a context manager entered around one stage or glue step (its
timing included), e.g. a memory probe of the benchmark."""


class StageRunner(Protocol):
    """The four learned stages as callables: named input arrays in, named output arrays out.

    Input and output names, dtypes and shapes are the bundle manifest's (see
    ``export.wrappers``): e.g. ``image_encoder(images=...) -> {"depth", "features",
    "surface_features"}``.
    """

    def image_encoder(self, **inputs: np.ndarray) -> Arrays: ...

    def point_features(self, **inputs: np.ndarray) -> Arrays: ...

    def backbone(self, **inputs: np.ndarray) -> Arrays: ...

    def proposal(self, **inputs: np.ndarray) -> Arrays: ...


def join_chunks(parts: Sequence[Mapping[str, np.ndarray]]) -> Arrays:
    """Stage arrays of consecutive chunks of frames (each (n_i, ...)) joined along the frames."""
    if len(parts) == 1:
        return dict(parts[0])
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


class StageDispatch:
    """The four StageRunner methods, each forwarding to ``_run(stage, inputs)``: a runner
    subclasses this and implements ``_run`` once."""

    _last_stage = ""

    def _run(self, stage: str, inputs: Mapping[str, np.ndarray]) -> Arrays:
        raise NotImplementedError

    def _continues_encoding(self, stage: str) -> bool:
        """Whether this call (noted as the last) is a further chunk of one run's frames: image
        encoder runs in a row are the chunks :meth:`Pipeline.encode` makes of a run's frames."""
        chunk = stage == "image_encoder" and self._last_stage == stage
        self._last_stage = stage
        return chunk

    def image_encoder(self, **inputs: np.ndarray) -> Arrays:
        return self._run("image_encoder", inputs)

    def point_features(self, **inputs: np.ndarray) -> Arrays:
        return self._run("point_features", inputs)

    def backbone(self, **inputs: np.ndarray) -> Arrays:
        return self._run("backbone", inputs)

    def proposal(self, **inputs: np.ndarray) -> Arrays:
        return self._run("proposal", inputs)

    def shape_decoder(self, **inputs: np.ndarray) -> Arrays:
        return self._run("shape_decoder", inputs)

    def backbone_no_box(self, **inputs: np.ndarray) -> Arrays:
        return self._run("backbone_no_box", inputs)

    def proposal_no_box(self, **inputs: np.ndarray) -> Arrays:
        return self._run("proposal_no_box", inputs)

    def backbone_predicted(self, **inputs: np.ndarray) -> Arrays:
        return self._run("backbone_predicted", inputs)

    def proposal_predicted(self, **inputs: np.ndarray) -> Arrays:
        return self._run("proposal_predicted", inputs)

    def detector2d(self, **inputs: np.ndarray) -> Arrays:
        return self._run("detector2d", inputs)


class OnnxStageRunner(StageDispatch):
    """The bundle's onnxruntime sessions as a :class:`StageRunner`; every call's inputs are
    checked against the manifest (``runtime.bundle.run_stage``). settings: the sessions'
    memory settings (default the bundle's); they decide the run options (arena shrinkage)
    and, when ``sessions`` is None, how the sessions are built."""

    def __init__(self, bundle: Bundle, sessions: Mapping[str, Any] | None = None, *,
                 providers: Sequence[str] | None = None, threads: int | None = None,
                 settings: SessionSettings | None = None) -> None:
        self.bundle = bundle
        settings = bundle.session_settings if settings is None else settings
        self.sessions = dict(sessions) if sessions is not None else create_sessions(
            bundle, providers, threads, settings=settings)
        self.run_options = {stage: stage_run_options(sess, settings)
                            for stage, sess in self.sessions.items()}

    def _run(self, stage: str, inputs: Mapping[str, np.ndarray]) -> Arrays:
        return run_stage(self.sessions[stage], self.bundle.stages[stage],
                         self.run_options[stage], **inputs)


class RecordingRunner(StageDispatch):
    """Wraps a runner and keeps the last inputs and outputs of every stage (copies), e.g. to
    replay a real scene's stage inputs through another backend. Image encoder runs in a row
    are the chunks of one run's frames (:meth:`Pipeline.encode`): they are kept joined, as
    one run on all those frames would have taken and given them."""

    def __init__(self, inner: StageRunner) -> None:
        self.inner = inner
        self.inputs: dict[str, Arrays] = {}
        self.outputs: dict[str, Arrays] = {}

    def _run(self, stage: str, inputs: Mapping[str, np.ndarray]) -> Arrays:
        fn: Callable[..., Arrays] = getattr(self.inner, stage)
        chunk = self._continues_encoding(stage)
        got = {k: np.array(v, copy=True) for k, v in inputs.items()}
        out = fn(**inputs)
        gave = {k: np.array(v, copy=True) for k, v in out.items()}
        if chunk:
            got = join_chunks([self.inputs[stage], got])
            gave = join_chunks([self.outputs[stage], gave])
        self.inputs[stage], self.outputs[stage] = got, gave
        return out


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """One run of the pipeline.

    detections: kept boxes (N, 7) world ``[x, y, z, dx, dy, dz, yaw]``, labels, scores;
    points: (P, 3) float32 scattered points, world, metres; point_frame: (P,) int32 source
    frame (-1 for grid points); surface_score: (P,) float32 in (0, 1); depth: (F, h, w)
    float32 metres at feature resolution, the image encoder's prediction (refined by the
    plane sweep where the pipeline has one: the depth that was scattered); timings: wall-clock
    milliseconds of every stage and glue step, in pipeline order (the
    :data:`OVERLAPPED_STEPS` ran beside point_features, and ``overlap_wait`` is the wait for
    them after it), plus "total";
    shape_codes: (N, D) float32 shape code of each kept detection (reconstruction bundles),
    else None; frame_motion: (4, 4) world -> the frame the 3D stages worked in
    (``runtime.glue.backbone_frame``; the identity without the canonical yaw).
    """

    detections: RawDetections
    points: np.ndarray
    point_frame: np.ndarray
    surface_score: np.ndarray
    depth: np.ndarray
    timings: dict[str, float]
    shape_codes: np.ndarray | None = None
    frame_motion: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass(frozen=True, eq=False)
class EncodedFrames:
    """The image encoder's outputs for a run's frames, computed ahead of
    :meth:`Pipeline.run` (:meth:`Pipeline.encode`, on frames as they were decoded).
    outputs: the stage's arrays for all frames, in order; timings: "image_encoder" (the
    stage's runs) and "frame_stream" (the time between them: waiting for frames, stacking
    the outputs), milliseconds."""

    outputs: Arrays
    timings: dict[str, float]


@dataclass(frozen=True, eq=False)
class _Pass:
    """One draw of points through the 3D stages (:meth:`Pipeline.run`): its point inputs; the
    rest None when it had no points. detections: world frame; shape_codes: (K, D) of every
    proposal (reconstruction bundles)."""

    points: PointInputs
    surface_score: np.ndarray | None = None
    frame: BackboneFrame | None = None
    detections: RawDetections | None = None
    shape_codes: np.ndarray | None = None


def _merge_runs(runs: Sequence[_Pass], glue: GlueParams, threshold: float
                ) -> tuple[RawDetections, np.ndarray | None]:
    """The passes' detections merged (:func:`runtime.nms.merge_passes`, clusters at the NMS's
    IoU), at most ``glue.max_detections`` scoring at least ``threshold``; with the kept
    detections' shape codes when the passes have them. ``proposal`` is each head's index in
    its own pass."""
    dets = [r.detections for r in runs]  # None for a draw that found no points
    cat = [np.concatenate([getattr(d, name) for d in dets if d is not None])
           for name in ("boxes", "labels", "scores", "class_probs", "proposal")]
    boxes, labels, scores, probs, proposal = cat
    source = np.concatenate([np.full(len(d.boxes), i) for i, d in enumerate(dets)
                             if d is not None])
    heads, merged, merged_scores = merge_passes(boxes, scores, labels, source, len(runs),
                                                glue.nms_iou)
    keep = np.flatnonzero(merged_scores >= threshold)[:glue.max_detections]
    rows = heads[keep]
    det = RawDetections(boxes=merged[keep], labels=labels[rows],
                        scores=merged_scores[keep].astype(np.float32), class_probs=probs[rows],
                        proposal=proposal[rows])
    if runs[0].shape_codes is None:
        return det, None
    codes = np.concatenate([r.shape_codes[d.proposal] for r, d in zip(runs, dets)
                            if r.shape_codes is not None and d is not None])
    return det, codes[rows]


def _empty_detections(num_classes: int) -> RawDetections:
    return RawDetections(boxes=np.zeros((0, 7)), labels=np.zeros(0, dtype=np.int64),
                         scores=np.zeros(0, dtype=np.float32),
                         class_probs=np.zeros((0, num_classes), dtype=np.float32),
                         proposal=np.zeros(0, dtype=np.int64))


class Pipeline:
    """Posed frames (+ optional 2D boxes) to 3D detections through a :class:`StageRunner`.

    ``Pipeline(bundle, sessions)`` runs the bundle with onnxruntime (``sessions`` from
    ``create_sessions``, or any StageRunner); :meth:`with_params` builds one from bare glue
    parameters, for a runner that has no bundle (eager PyTorch). ``overlap`` (default True)
    runs the :data:`OVERLAPPED_STEPS` beside the point_features stage, and tells
    ``sdk.Detector.detect`` to run the image encoder on frames as they are decoded
    (:meth:`encode`); False runs every step in turn, as a run with a step hook always does.
    """

    overlap: bool = True
    sweep_threads: int = min(os.cpu_count() or 1, 4)
    """Threads of the plane sweep (:func:`runtime.mvdepth.multiview_depth`)."""

    def __init__(self, bundle: Bundle, runner: StageRunner | Mapping[str, Any]) -> None:
        self.glue: GlueParams = bundle.glue
        self.num_classes = bundle.num_classes
        self.runner: StageRunner = (OnnxStageRunner(bundle, runner)
                                    if isinstance(runner, Mapping) else runner)
        self.shape_grid: int | None = bundle.mesh_grid if bundle.has_reconstruction else None
        self.no_box_detector: bool = bundle.has_no_box_detector
        self.predicted_box_detector: bool = bundle.has_predicted_box_detector
        self.detector2d: Detector2DParams | None = (bundle.detector2d_params
                                                    if bundle.has_detector2d else None)
        self.multiview_depth: MultiViewDepthParams | None = bundle.multiview_depth_params

    @classmethod
    def with_params(cls, glue: GlueParams, num_classes: int, runner: StageRunner,
                    shape_grid: int | None = None, *, no_box_detector: bool = False,
                    predicted_box_detector: bool = False,
                    detector2d: Detector2DParams | None = None,
                    multiview_depth: MultiViewDepthParams | None = None) -> Pipeline:
        """shape_grid: marching-cubes cells per axis when ``runner`` has the reconstruction
        branch (a ``shape_decoder`` stage and the proposal's ``shape_code``), else None;
        no_box_detector: ``runner`` has the no-box detector's stages
        (``runtime.bundle.NO_BOX_STAGES``), run in place of backbone and proposal on whole
        images; predicted_box_detector: ``runner`` has the predicted-box detector's stages
        (``runtime.bundle.PREDICTED_BOX_STAGES``), run in their place on the 2D detector's
        boxes (:meth:`run`'s ``predicted_boxes``); detector2d: ``runner`` has the 2D
        detector's stage, decoded with these parameters (:meth:`detect_boxes2d`);
        multiview_depth: the plane sweep that refines the image stage's depth before it is
        scattered (``runtime.mvdepth``), None: the monocular depth."""
        self = cls.__new__(cls)
        self.glue = glue
        self.num_classes = int(num_classes)
        self.runner = runner
        self.shape_grid = shape_grid
        self.no_box_detector = bool(no_box_detector)
        self.predicted_box_detector = bool(predicted_box_detector)
        self.detector2d = detector2d
        self.multiview_depth = multiview_depth
        return self

    def with_glue(self, glue: GlueParams) -> Pipeline:
        """The same stages, reconstruction, alternate detectors and overlap with other glue
        parameters."""
        out = Pipeline.with_params(glue, self.num_classes, self.runner, self.shape_grid,
                                   no_box_detector=self.no_box_detector,
                                   predicted_box_detector=self.predicted_box_detector,
                                   detector2d=self.detector2d,
                                   multiview_depth=self.multiview_depth)
        out.overlap = self.overlap
        out.sweep_threads = self.sweep_threads
        return out

    def refine_depth(self, depth: np.ndarray, images: np.ndarray, K_net: np.ndarray,
                     poses: np.ndarray) -> np.ndarray:
        """The depth :meth:`run` scatters: the image encoder's (F, h, w) metres refined by
        the plane sweep over the frames' posed neighbours where the pipeline has one
        (:func:`runtime.mvdepth.multiview_depth`), else ``depth`` itself. images: (F, 3, H,
        W) float32 network images; K_net: (F, 3, 3); poses: (F, 4, 4) camera-to-world."""
        if self.multiview_depth is None:
            return depth
        return multiview_depth(depth, images, K_net, poses, self.multiview_depth,
                               self.sweep_threads).depth

    def with_multiview_depth(self, params: MultiViewDepthParams | None) -> Pipeline:
        """The same pipeline with another plane sweep (None: the monocular depth)."""
        out = self.with_glue(self.glue)
        out.multiview_depth = params
        return out

    def _stage_takes(self, stage: str, name: str) -> bool:
        """Whether the runner's bundle (through wrappers such as :class:`RecordingRunner`)
        declares input ``name`` of ``stage``; False for a runner without a bundle (PyTorch's,
        whose optional inputs may be left out)."""
        runner: Any = self.runner
        while runner is not None:
            bundle = getattr(runner, "bundle", None)
            if bundle is not None:
                spec = bundle.stages.get(stage)
                return spec is not None and name in spec.input_names
            runner = getattr(runner, "inner", None)
        return False

    @property
    def has_reconstruction(self) -> bool:
        return self.shape_grid is not None

    @property
    def has_detector2d(self) -> bool:
        return self.detector2d is not None

    def detect_boxes2d(self, images: np.ndarray, encoded: EncodedFrames,
                       score_threshold: float | None = None, max_per_frame: int | None = None
                       ) -> tuple[list[FrameBoxes], float]:
        """The 2D detector on F keyframes the image encoder has encoded.

        images: (F, 3, H, W) float32 RGB in [0, 1] at the network size; encoded: their
        :meth:`encode` outputs; score_threshold: the least score of a box kept (default the
        bundle's); max_per_frame: at most this many per frame (default the bundle's).
        Returns per frame its boxes (network pixels, best first) and the milliseconds it
        took. BundleError without the stage.
        """
        if self.detector2d is None:
            raise BundleError("this bundle has no 2D detector (no 'detector2d' stage): give "
                              "the frames 2D boxes, or Detector(detector2d=...) a detector")
        p = self.detector2d
        thr = p.score_threshold if score_threshold is None else float(score_threshold)
        t0 = time.perf_counter()
        out = self.runner.detector2d(  # type: ignore[attr-defined]
            images=np.ascontiguousarray(images, dtype=np.float32),
            features=encoded.outputs["features"])
        top = p.max_per_frame if max_per_frame is None else int(max_per_frame)
        boxes = decode_boxes2d(out["heatmap"], out["boxes"], thr, top,
                               image_size=self.glue.image_size, iou_threshold=p.nms_iou)
        return boxes, (time.perf_counter() - t0) * 1e3

    def meshes(self, codes: np.ndarray, boxes: np.ndarray) -> list[Any]:
        """World-frame meshes of shape codes placed by their boxes.

        codes: (N, D) float32 (``PipelineResult.shape_codes``); boxes: (N, 7) world
        ``[x, y, z, dx, dy, dz, yaw]``. Returns N ``trimesh.Trimesh`` (metres), None where the
        decoded occupancy has no surface. BundleError when the pipeline has no reconstruction.
        """
        if self.shape_grid is None:
            raise BundleError("meshes are unavailable: this bundle has no reconstruction "
                              "branch (no shape_decoder stage); export a checkpoint trained "
                              "with the recon stage (`scatterdet train --steps recon=N`)")
        c = np.asarray(codes, dtype=np.float32)
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        if c.ndim != 2 or len(c) != len(b):
            raise ValueError(f"codes (N, D) and boxes (N, 7) must agree, got {c.shape} and "
                             f"{b.shape}")
        decoder = self.runner.shape_decoder  # type: ignore[attr-defined]

        def run(code: np.ndarray, points: np.ndarray) -> np.ndarray:
            return decoder(shape_code=code, points=points)["occupancy_logits"]

        grids = decode_grid(run, c, self.shape_grid)
        out: list[Any] = []
        for grid, box in zip(grids, b):
            verts, faces = mesh_from_logits(grid)
            out.append(place_mesh(verts, faces, box) if len(faces) else None)
        return out

    def _check(self, images: np.ndarray, K_net: np.ndarray, poses: np.ndarray,
               boxes: Sequence[np.ndarray | None] | None,
               labels: Sequence[np.ndarray | None] | None,
               oracle_depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w, h = self.glue.image_size
        imgs = np.asarray(images)
        if imgs.ndim != 4 or imgs.shape[1:] != (3, h, w) or imgs.shape[0] < 1:
            raise ValueError(f"images must have shape (F, 3, {h}, {w}) (network size), got "
                             f"{imgs.shape}")
        if imgs.dtype != np.float32:
            raise ValueError(f"images must be float32 RGB in [0, 1], got dtype {imgs.dtype}")
        f = imgs.shape[0]
        K = np.asarray(K_net, dtype=np.float64)
        if K.shape == (3, 3):
            K = np.repeat(K[None], f, axis=0)
        if K.shape != (f, 3, 3):
            raise ValueError(f"K_net must have shape ({f}, 3, 3) or (3, 3), got {K.shape}")
        P = np.asarray(poses, dtype=np.float64)
        if P.shape != (f, 4, 4):
            raise ValueError(f"poses must have shape ({f}, 4, 4), got {P.shape}")
        for name, per_frame in (("boxes", boxes), ("labels", labels)):
            if per_frame is not None and len(per_frame) != f:
                raise ValueError(f"{name} must hold one entry per frame ({f}), got "
                                 f"{len(per_frame)}")
        if oracle_depth is not None:
            fw, fh = self.glue.feature_size
            d = np.asarray(oracle_depth)
            if d.shape != (f, fh, fw):
                raise ValueError(f"oracle_depth must have shape ({f}, {fh}, {fw}), got "
                                 f"{d.shape}")
        return np.ascontiguousarray(imgs), K, P

    def encode(self, chunks: Iterable[np.ndarray]) -> EncodedFrames:
        """The image encoder on frames that arrive in chunks ((n, 3, H, W) float32 as
        :meth:`run` takes its images, e.g. a ``runtime.preprocess.FrameStream``): one stage
        run per chunk as it comes, the outputs joined in order. Outputs are the same bit for
        bit as one run on all frames."""
        t_start = time.perf_counter()
        onnx_ms = 0.0
        outs: list[Arrays] = []
        for chunk in chunks:
            t0 = time.perf_counter()
            outs.append(self.runner.image_encoder(images=chunk))
            onnx_ms += (time.perf_counter() - t0) * 1e3
        if not outs:
            raise ValueError("encode() got no frames")
        joined = join_chunks(outs)
        total = (time.perf_counter() - t_start) * 1e3
        return EncodedFrames(joined, {"frame_stream": total - onnx_ms, "image_encoder": onnx_ms})

    def run(
        self,
        images: np.ndarray,
        K_net: np.ndarray,
        poses: np.ndarray,
        boxes: Sequence[np.ndarray | None] | None = None,
        labels: Sequence[np.ndarray | None] | None = None,
        rng: np.random.Generator | None = None,
        oracle_depth: np.ndarray | None = None,
        *,
        points: np.ndarray | None = None,
        step_hook: StepHook | None = None,
        score_threshold: float | None = None,
        encoded: EncodedFrames | None = None,
        predicted_boxes: bool = False,
    ) -> PipelineResult:
        """Detect objects in F posed frames.

        images: (F, 3, H, W) float32 RGB in [0, 1] at the bundle's network size (W, H);
        K_net: (F, 3, 3) (or one (3, 3)) intrinsics of the network images, pixels;
        poses: (F, 4, 4) camera-to-world; boxes: per frame (M_f, 4) float ``[x0, y0, x1, y1]``
        network pixels, or None for whole images (a frame's None: its boxes are not known, so
        no points from it, and the refinement leaves it out);
        labels: per frame (M_f,) class ids for the PointPainting maps, or None (no class
        maps); rng: the scattering's random sampling (default: seeded 0);
        oracle_depth: (F, h, w) float32 metres at feature resolution to scatter from instead
        of the predicted depth; points: (P, 3) float32 world points, metres, to aggregate
        features at instead of scattering or laying the grid (e.g. a crop of the dense grid,
        which the benchmark measures where the whole grid does not fit); step_hook: see
        :data:`StepHook`; score_threshold: the least score of a detection returned (default
        the glue's candidate threshold; a higher one only drops detections); encoded: the
        image encoder's outputs for ``images`` from :meth:`encode` (the stage is then not
        run again, and its timings are those given); predicted_boxes: ``boxes`` came from the
        bundle's 2D detector (:meth:`detect_boxes2d`), so the predicted-box detector runs in
        place of backbone and proposal where the bundle has one.

        Whole images (``boxes`` None) run the 3D stages on ``glue.no_box_passes`` draws of
        points from ``rng`` and merge their detections (:func:`runtime.nms.merge_passes`); the
        steps' timings are then the sums over the passes, ``merge_passes`` the merge's, and
        points, point_frame, surface_score and frame_motion the first pass's.
        """
        t_start = time.perf_counter()
        imgs, K, P = self._check(images, K_net, poses, boxes, labels, oracle_depth)
        rng = np.random.default_rng(0) if rng is None else rng
        glue = self.glue
        f = imgs.shape[0]
        timings: dict[str, float] = {}

        def timed_in(into: dict[str, float], name: str, fn: Callable[..., Any], *args: Any,
                     **kwargs: Any) -> Any:
            with step_hook(name) if step_hook is not None else contextlib.nullcontext():
                t0 = time.perf_counter()
                out = fn(*args, **kwargs)
                into[name] = (time.perf_counter() - t0) * 1e3
            return out

        timed = functools.partial(timed_in, timings)

        ahead_ms = 0.0 if encoded is None else sum(encoded.timings.values())  # in the total
        if encoded is None:
            enc = timed("image_encoder", self.runner.image_encoder, images=imgs)
        else:
            enc = encoded.outputs
            if len(enc["depth"]) != f:
                raise ValueError(f"encoded holds {len(enc['depth'])} frames, images {f}")
            timings.update(encoded.timings)
        depth = enc["depth"]  # (F, h, w)
        if self.multiview_depth is not None and oracle_depth is None:
            depth = timed("multiview_depth", self.refine_depth, depth, imgs, K, P)
        fh, fw = depth.shape[1:]
        s = 1.0 / glue.feature_stride
        intr = np.stack([scale_intrinsics(k, s, s) for k in K])  # (F, 3, 3) feature pixels
        frame_boxes = None if boxes is None else [
            np.zeros((0, 4), np.float32) if b is None else np.asarray(b, np.float32).reshape(-1, 4)
            for b in boxes]
        fboxes = feature_boxes(frame_boxes, glue)
        scatter_depth = depth if oracle_depth is None else np.asarray(oracle_depth, np.float32)
        # without 2D boxes, the no-box detector where the bundle has one, on the 2D detector's
        # boxes the predicted-box detector (same interface)
        alternate: Mapping[str, str] = {}
        if boxes is None and self.no_box_detector:
            alternate = NO_BOX_STAGES
        elif boxes is not None and predicted_boxes and self.predicted_box_detector:
            alternate = PREDICTED_BOX_STAGES
        run_backbone, run_proposal = (getattr(self.runner, alternate.get(s, s))
                                      for s in ("backbone", "proposal"))
        # whole images: no_box_passes draws of points, their detections merged
        n_passes = glue.no_box_passes if boxes is None and points is None else 1
        refine = glue.refine is not None and boxes is not None and labels is not None
        thr = glue.score_threshold if score_threshold is None else float(score_threshold)
        # the refinement rescores and the merge of passes lowers scores, so they take every
        # candidate and the threshold follows them
        pass_thr = min(thr, glue.score_threshold) if refine or n_passes > 1 else thr
        class_maps: list[np.ndarray] = []  # the first pass's, for every pass

        def one_pass(into: dict[str, float]) -> _Pass:
            step = functools.partial(timed_in, into)
            if points is None:
                pin = step("build_point_inputs", build_point_inputs, scatter_depth, intr, P,
                            fboxes, glue, rng, geometry=False)
            else:
                given = np.asarray(points, dtype=np.float32)
                if given.ndim != 2 or given.shape[1] != 3:
                    raise ValueError(f"points must have shape (P, 3), got {given.shape}")
                pin = step("build_point_inputs", point_index_inputs, given,
                            np.full(len(given), -1, np.int32), P, glue, geometry=False,
                            depth=scatter_depth, intrinsics=intr)
            if not class_maps:
                map_boxes: Sequence[np.ndarray | None] = [None] * f if fboxes is None else fboxes
                map_labels: Sequence[np.ndarray | None] = [None] * f if labels is None else labels
                class_maps.append(step("class_maps", stack_class_maps, map_boxes, map_labels,
                                        (fh, fw), self.num_classes))  # (F, NC, h, w)
            if len(pin.points) == 0:
                return _Pass(pin)

            pf_inputs = {
                "points": pin.points, "features": enc["features"], "class_maps": class_maps[0],
                "surface_features": enc["surface_features"],
                "intrinsics": intr.astype(np.float32),
                "world_to_camera": np.linalg.inv(P).astype(np.float32),
                "knn": pin.knn,
            }
            if pin.view_mask is not None:
                pf_inputs["view_mask"] = pin.view_mask
            elif self._stage_takes("point_features", "view_mask"):
                # glue that keeps every view (e.g. the GS ablation's) on a point stage exported
                # with the occlusion test's mask input: a mask of ones is every view
                pf_inputs["view_mask"] = np.ones((len(pin.points), f), np.float32)

            side: dict[str, float] = {}  # their timings, joined after point_features'

            def frame_and_voxels() -> tuple[BackboneFrame, VoxelInputs]:
                geometry = timed_in(side, "point_geometry", point_geometry_of, pin.points,
                                    pin.frame, P, pin.knn, glue)
                frame = timed_in(side, "backbone_frame", backbone_frame, pin.points, geometry,
                                 glue)
                return frame, timed_in(side, "build_voxel_inputs", build_voxel_inputs,
                                       frame.points, glue)

            if self.overlap and step_hook is None:
                # they need the points, not their features: run them while onnxruntime (which
                # leaves the GIL) computes the features; with a hook every step runs alone, so
                # that what the hook sees (e.g. the memory of a step) is that step's
                job = shared_thread_pool("scatterdet-overlap", OVERLAP_WORKERS).submit(
                    frame_and_voxels)
                pf = step("point_features", self.runner.point_features, **pf_inputs)
                t_wait = time.perf_counter()
                frame, vin = job.result()
                into.update(side)
                into["overlap_wait"] = (time.perf_counter() - t_wait) * 1e3
            else:
                pf = step("point_features", self.runner.point_features, **pf_inputs)
                frame, vin = frame_and_voxels()
                into.update(side)
            bb = step(
                "backbone", run_backbone,
                point_features=frame.features(pf["point_features"]),
                point_to_voxel=vin.point_to_voxel,
                voxel_xyz=vin.voxel_xyz,
                **{f"neighbours_{i}": a for i, a in enumerate(vin.neighbours)},
                **{f"down_{i}": a for i, a in enumerate(vin.down)},
                **{f"up_index_{i}": a for i, a in enumerate(vin.up_index)},
            )
            prin = step("build_proposal_inputs", build_proposal_inputs, bb["vote_xyz"], glue)
            prop = step("proposal", run_proposal, vote_xyz=bb["vote_xyz"],
                         vote_features=bb["vote_features"], center_index=prin.center_index,
                         group_index=prin.group_index)
            det = step("select_detections", select_detections, prop["center"], prop["size"],
                        prop["yaw"], prop["objectness"], prop["class_probs"], glue, pass_thr)
            return _Pass(pin, pf["surface_score"], frame, detections_to_world(det, frame),
                         prop.get(SHAPE_CODE))

        first = one_pass(timings)
        if first.detections is None:  # no points: none in any draw either
            timings["total"] = (time.perf_counter() - t_start) * 1e3 + ahead_ms
            return PipelineResult(
                detections=_empty_detections(self.num_classes), points=first.points.points,
                point_frame=first.points.frame, surface_score=np.zeros(0, np.float32),
                depth=depth, timings=timings)
        runs = [first]
        for _ in range(n_passes - 1):
            into: dict[str, float] = {}
            runs.append(one_pass(into))
            for k, v in into.items():
                timings[k] = timings.get(k, 0.0) + v
        codes: np.ndarray | None = None  # of the kept detections
        if n_passes > 1:
            det, codes = timed("merge_passes", _merge_runs, runs, glue, thr)
        else:
            det = first.detections
        frame = first.frame
        assert frame is not None and first.surface_score is not None
        pin = first.points
        if refine:
            det = timed("refine_detections", refine_detections, det, boxes, labels, K, P,
                        glue, thr)
        if n_passes == 1 and first.shape_codes is not None:
            codes = first.shape_codes[det.proposal]
        timings["total"] = (time.perf_counter() - t_start) * 1e3 + ahead_ms
        return PipelineResult(detections=det, points=pin.points, point_frame=pin.frame,
                              surface_score=first.surface_score, depth=depth, timings=timings,
                              shape_codes=codes, frame_motion=frame.motion)
