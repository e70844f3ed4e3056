"""The deployment bundle: one ``manifest.json`` and the four ``.onnx`` stages (DESIGN.md,
"Bundle"), loaded, verified and turned into onnxruntime sessions. Torch-free.

A bundle directory::

    <bundle>/manifest.json
             image_encoder.onnx  point_features.onnx  backbone.onnx  proposal.onnx
             [shape_decoder.onnx]   (optional: the reconstruction branch)
             [backbone_no_box.onnx  proposal_no_box.onnx]   (optional: the no-box detector)
             [backbone_predicted.onnx  proposal_predicted.onnx]   (optional: the
                                     predicted-box detector, for the 2D detector's boxes)
             [detector2d.onnx]      (optional: the 2D detector, for frames without 2D boxes)

A bundle with the reconstruction branch lists the optional stage ``shape_decoder`` (shape code
and unit-frame points -> occupancy logits) and its proposal stage has the extra output
``shape_code``; :attr:`Bundle.has_reconstruction` tells. Bundles without it work as before.
A manifest's optional ``multiview_depth`` section (:data:`MULTIVIEW_DEPTH`) gives the plane
sweep that refines the image stage's depth before it is scattered (``runtime.mvdepth``; no
graph of its own); without it the monocular depth is scattered.

The manifest (written by ``export.bundle.export_bundle``) names the format version, the
producing code and library versions, every stage's file, sha256 and typed inputs / outputs
(dtype, shape with named dynamic axes), the glue parameters, the model and training configs,
metrics and the export parity figures. :func:`load_bundle` refuses a bundle whose manifest is
missing or invalid, whose format version is unknown, that misses a stage or whose file does
not match its checksum, with a :class:`BundleError` saying which.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from runtime.glue import GlueParams, is_finite_number
from runtime.mvdepth import MultiViewDepthParams
from runtime.refine import RefineParams

__all__ = [
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "NO_BOX_STAGES",
    "PREDICTED_BOX_STAGES",
    "OPTIONAL_STAGES",
    "STAGES",
    "Bundle",
    "BundleError",
    "DETECTOR2D",
    "Detector2DParams",
    "SessionSettings",
    "StageSpec",
    "TensorSpec",
    "check_stage_inputs",
    "config_sha256",
    "create_sessions",
    "file_sha256",
    "is_plain_file_name",
    "load_bundle",
    "run_stage",
    "stage_run_options",
    "write_manifest",
]

FORMAT_VERSION = "scatterdet-bundle/1"
"""The manifest format this code writes and reads."""

SUPPORTED_FORMATS: tuple[str, ...] = (FORMAT_VERSION,)

MANIFEST_NAME = "manifest.json"

STAGES: tuple[str, ...] = ("image_encoder", "point_features", "backbone", "proposal")
"""The four learned stages, in pipeline order; each is one ``<stage>.onnx`` of the bundle."""

NO_BOX_STAGES: dict[str, str] = {"backbone": "backbone_no_box", "proposal": "proposal_no_box"}
"""The no-box detector: a second backbone and proposal stage, trained on whole-image
scattering, which the pipeline runs in place of these two when no 2D boxes are used. Same
inputs and outputs as the stages they stand in for; a bundle has both or neither."""

PREDICTED_BOX_STAGES: dict[str, str] = {"backbone": "backbone_predicted",
                                        "proposal": "proposal_predicted"}
"""The predicted-box detector: a third backbone and proposal stage, trained on points
scattered inside the boxes of a 2D detector (its misses, false boxes and wrong labels
included), which the pipeline runs in place of these two on the bundle's own 2D detector's
boxes. Same inputs and outputs as the stages they stand in for; a bundle has both or neither."""

ALTERNATE_DETECTORS: dict[str, dict[str, str]] = {"no-box": NO_BOX_STAGES,
                                                  "predicted-box": PREDICTED_BOX_STAGES}
"""The stage-3 detectors a bundle may carry beside its own, each as {base stage: its own}."""

DETECTOR2D = "detector2d"
"""The bundle's 2D detector (``train.detector2d``): images (F, 3, H, W) and the image
encoder's features in, peak class heatmaps and per-cell boxes out; the runtime runs it on
keyframes that come without 2D boxes, and its boxes feed the box mode. Its decoding
parameters are the manifest's ``detector2d`` section (:class:`Detector2DParams`)."""

OPTIONAL_STAGES: tuple[str, ...] = ("shape_decoder", *NO_BOX_STAGES.values(),
                                    *PREDICTED_BOX_STAGES.values(), DETECTOR2D)
"""Stages a bundle may add: the reconstruction branch's mesh decoder, the no-box and
predicted-box detectors, the 2D detector."""


@dataclass(frozen=True)
class Detector2DParams:
    """How the runtime decodes the ``detector2d`` stage (manifest ``detector2d``):
    score_threshold: the least score of a box handed to the 3D stages (chosen on val);
    max_per_frame: at most this many boxes per keyframe; nms_iou: class-wise NMS over the
    heatmap's peaks (1: none)."""

    score_threshold: float = 0.3
    max_per_frame: int = 16
    nms_iou: float = 0.7

    @classmethod
    def from_manifest(cls, section: Any, where: str) -> Detector2DParams:
        if not isinstance(section, Mapping):
            raise BundleError(f"{where}: a bundle with the {DETECTOR2D!r} stage needs a "
                              f"'{DETECTOR2D}' object of its decoding parameters")
        out = {}
        for f in fields(cls):
            value = section.get(f.name, f.default)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise BundleError(f"{where}: '{DETECTOR2D}.{f.name}' must be a number, got "
                                  f"{value!r}")
            out[f.name] = value
        params = cls(score_threshold=float(out["score_threshold"]),
                     max_per_frame=int(out["max_per_frame"]), nms_iou=float(out["nms_iou"]))
        if not 0.0 <= params.score_threshold <= 1.0:
            raise BundleError(f"{where}: '{DETECTOR2D}.score_threshold' must be in [0, 1], got "
                              f"{params.score_threshold}")
        if not 0.0 < params.nms_iou <= 1.0:
            raise BundleError(f"{where}: '{DETECTOR2D}.nms_iou' must be in (0, 1], got "
                              f"{params.nms_iou}")
        if params.max_per_frame < 1 or params.max_per_frame != out["max_per_frame"]:
            raise BundleError(f"{where}: '{DETECTOR2D}.max_per_frame' must be an int >= 1, got "
                              f"{out['max_per_frame']!r}")
        return params

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

SHAPE_CODE = "shape_code"
"""The proposal output that carries each proposal's shape code in a reconstruction bundle."""

_DTYPES = ("float32", "int64")
_SHA256 = re.compile(r"[0-9a-fA-F]{64}")

# Short provider names accepted by create_sessions, besides onnxruntime's full names.
_PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
}


class BundleError(ValueError):
    """A bundle that cannot be used, or a stage fed the wrong arrays; the message says which
    file, stage or input and what was expected."""


def is_plain_file_name(name: Any) -> TypeGuard[str]:
    """Whether ``name`` names a file inside a folder and nothing more: a non-empty string with
    no folder part (``/`` or ``\\``), not ``.`` or ``..``, no NUL. What the manifest's stage
    files must be, so that a bundle cannot point outside its own directory."""
    return (isinstance(name, str) and name not in ("", ".", "..") and Path(name).name == name
            and not any(c in name for c in "\\\0"))


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_manifest(root: str | Path, manifest: Mapping[str, Any],
                   name: str = MANIFEST_NAME) -> Path:
    """Write ``manifest`` (JSON-able, finite numbers) as ``root/name``, through a temporary file
    so that a reader never sees half of it; one space of indent a level (readable, and a third
    smaller than two). Returns the path."""
    out = Path(root) / name
    tmp = out.with_name(name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(out)
    return out


def config_sha256(config: Mapping[str, Any]) -> str:
    """Hex sha256 of a config dict's canonical JSON (sorted keys, no spaces; tuples as lists).

    The export mirrors it into every ``.onnx`` file's metadata, so a graph can be matched to
    the manifest (and the model config) it was exported with.
    """
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class TensorSpec:
    """One input or output of a stage.

    dtype: numpy dtype name ("float32" or "int64"); shape: one entry per axis, an int for a
    static size or a str naming a dynamic axis ("frames", "points", "voxels_0", ...). Axes
    that share a name must have equal sizes within one stage call.
    """

    name: str
    dtype: str
    shape: tuple[int | str, ...]

    @property
    def rank(self) -> int:
        return len(self.shape)

    @property
    def dynamic_axes(self) -> dict[int, str]:
        """{axis index: axis name} of the dynamic axes."""
        return {i: d for i, d in enumerate(self.shape) if isinstance(d, str)}

    def shape_str(self) -> str:
        return "(" + ", ".join(str(d) for d in self.shape) + ")"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape),
                "dynamic_axes": {str(i): d for i, d in self.dynamic_axes.items()}}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> TensorSpec:
        if not isinstance(data, Mapping):
            raise BundleError(f"{where}: a tensor spec must be an object, got {data!r}")
        name, dtype, shape = data.get("name"), data.get("dtype"), data.get("shape")
        if not isinstance(name, str) or not name:
            raise BundleError(f"{where}: tensor spec without a name: {dict(data)!r}")
        if dtype not in _DTYPES:
            raise BundleError(f"{where}: {name!r} has dtype {dtype!r}, expected one of {_DTYPES}")
        if not isinstance(shape, list) or not all(
                (isinstance(d, int) and not isinstance(d, bool) and d >= 0)
                or (isinstance(d, str) and d) for d in shape):
            raise BundleError(f"{where}: {name!r} has shape {shape!r}, expected a list of ints "
                              "and axis names")
        return cls(name=name, dtype=dtype, shape=tuple(shape))


@dataclass(frozen=True)
class StageSpec:
    """A stage of the bundle: its file, checksum and typed inputs / outputs (in graph order)."""

    name: str
    file: str
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.outputs)

    def to_dict(self) -> dict[str, Any]:
        return {"file": self.file, "sha256": self.sha256,
                "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}

    @classmethod
    def from_dict(cls, name: str, data: Any) -> StageSpec:
        where = f"manifest stage {name!r}"
        if not isinstance(data, Mapping):
            raise BundleError(f"{where} must be an object, got {type(data).__name__}")
        file, sha = data.get("file"), data.get("sha256")
        if not is_plain_file_name(file):
            raise BundleError(f"{where}: 'file' must be a plain file name, got {file!r}")
        if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            raise BundleError(f"{where}: 'sha256' must be 64 hex digits, got {sha!r}")
        ins, outs = data.get("inputs"), data.get("outputs")
        if not isinstance(ins, list) or not ins or not isinstance(outs, list) or not outs:
            raise BundleError(f"{where}: 'inputs' and 'outputs' must be non-empty lists")
        return cls(
            name=name, file=file, sha256=sha.lower(),
            inputs=tuple(TensorSpec.from_dict(t, f"{where} input") for t in ins),
            outputs=tuple(TensorSpec.from_dict(t, f"{where} output") for t in outs),
        )


@dataclass(frozen=True)
class SessionSettings:
    """How onnxruntime runs a bundle's sessions: the manifest's ``inference.session`` object,
    chosen by measurement when the bundle is exported; a manifest without it (or without a
    key) gets the defaults here. ``to_dict`` is what the export writes.

    cpu_mem_arena: onnxruntime's CPU arena allocator (``SessionOptions.enable_cpu_mem_arena``);
    mem_pattern: planning each run's memory from the shapes of the previous runs
    (``enable_mem_pattern``); arena_shrinkage: hand the arena's free chunks back after every
    run (run option ``memory.enable_memory_arena_shrinkage``; only with the arena on);
    intra_op_spinning: the intra-op threads busy-wait for work after a run (session config
    ``session.intra_op.allow_spinning``; onnxruntime's default is on). Every stage has its own
    session and thread pool, so with spinning on a stage's idle threads keep a core busy
    while the glue and the next stage run. Off by measurement: ``scripts/detect_ab.py spinning``
    (two detectors alternating on the benchmark's 50-frame scene, 11 rounds, 2 threads, nothing
    else running) gave ``Detector.detect`` p50 576 ms with spinning and 533 ms without (558 /
    526 in a second run); beside a training job 1,257 against 951 ms. A manifest without the
    key (bundles exported before it) gets this default.

    The defaults were chosen by measurement (issue 13). A fresh ``scatterdet serve`` of the
    shipped bundle under 6 bursts of 4 clients x 4 requests of 30 frames (different scenes and
    offsets) held 253 MiB after its warm-up, 756 after the first burst and 771 after the sixth
    with onnxruntime's defaults (the arena keeps every size it ever needed), 228 / 480 / 485
    with the shrinkage. Over 3 bursts of 4 x 2: defaults 254 -> 665 -> 767 MiB, shrinkage
    230 -> 403 -> 405, without the arena
    216 -> 470 -> 512 (and without memory patterns too 218 -> 362 -> 398, 460 at its
    highest). But the shrinkage makes every run fault its large tensors in again: on the
    same recorded inputs the point stage took 200 ms in a plain session and 443-481 ms with
    it (backbone 125 vs 190 ms, encoder 155 vs 195 ms). So the bundle's default is no
    shrinkage (a library caller, one detection after another, keeps the arena's high-water
    mark and runs fastest). ``scatterdet serve``, where concurrent requests of different
    sizes would otherwise grow the arenas burst after burst, runs without the arena
    (``service.inference.SERVICE_CPU_MEM_ARENA``, where the measurement is; with the
    shrinkage instead, a run's outputs still held arena chunks when it shrank and some bursts
    left a 384 MiB region behind). ``Detector(cpu_mem_arena=..., arena_shrinkage=...)``
    chooses per detector. Bundles exported before this choice say ``arena_shrinkage: true``.
    """

    cpu_mem_arena: bool = True
    mem_pattern: bool = True
    arena_shrinkage: bool = False
    intra_op_spinning: bool = False

    @classmethod
    def from_manifest(cls, section: Any, where: str = "manifest") -> SessionSettings:
        """From the manifest's ``inference.session`` object (None: all defaults); a
        BundleError names an unknown key or a value that is not a bool."""
        if section is None:
            return cls()
        if not isinstance(section, Mapping):
            raise BundleError(f"{where}: 'inference.session' must be an object, got "
                              f"{type(section).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(section) - known)
        if unknown:
            raise BundleError(f"{where}: unknown session setting(s) {unknown}; known: "
                              f"{sorted(known)}")
        for key, value in section.items():
            if not isinstance(value, bool):
                raise BundleError(f"{where}: session setting {key!r} must be true or false, "
                                  f"got {value!r}")
        return cls(**section)

    def to_dict(self) -> dict[str, bool]:
        return {f.name: bool(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True, eq=False)
class Bundle:
    """A verified bundle.

    root: the bundle directory; manifest: the parsed manifest.json; glue: the glue parameters
    (from the manifest's model config); classes: class names, index = class id;
    stages: the four :class:`StageSpec` in pipeline order, then the optional ones present.
    """

    root: Path
    manifest: dict[str, Any]
    glue: GlueParams
    classes: tuple[str, ...]
    stages: Mapping[str, StageSpec]

    @property
    def format_version(self) -> str:
        return str(self.manifest["format_version"])

    @property
    def model_config(self) -> dict[str, Any]:
        return dict(self.manifest["model_config"])

    @property
    def config_sha256(self) -> str:
        return str(self.manifest["config_sha256"])

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def model_name(self) -> str:
        return str(self.manifest.get("model", {}).get("name", "scatterdet"))

    @property
    def model_version(self) -> str:
        return str(self.manifest.get("model", {}).get("version", ""))

    @property
    def keyframes(self) -> int | None:
        """Keyframes per scene the bundle was meant to run with (manifest "inference"), or
        None when the manifest does not say."""
        k = self.manifest.get("inference", {}).get("keyframes")
        return None if k is None else int(k)

    @property
    def default_score_threshold(self) -> float | None:
        """The score a detection needs to be shown by default (manifest "decode", chosen on
        the val split by best F1 at IoU 0.25), or None when the manifest does not say."""
        return self._decode_value("default_score_threshold")

    @property
    def default_score_threshold_no_boxes(self) -> float | None:
        """:attr:`default_score_threshold` for runs without 2D boxes (whole images scattered:
        manifest "decode", chosen the same way in that mode), or None when the manifest does
        not say."""
        return self._decode_value("default_score_threshold_no_boxes")

    @property
    def default_score_threshold_detector2d(self) -> float | None:
        """:attr:`default_score_threshold` for runs on the bundle's own 2D boxes (manifest
        "decode", chosen on val in that mode), or None when the manifest does not say."""
        return self._decode_value("default_score_threshold_detector2d")

    def _decode_value(self, key: str) -> float | None:
        t = self.manifest.get("decode", {}).get(key)
        return None if t is None else float(t)

    @property
    def session_settings(self) -> SessionSettings:
        """How to run the sessions (manifest ``inference.session``; defaults where absent)."""
        return SessionSettings.from_manifest(self.manifest.get("inference", {}).get("session"),
                                             str(self.root / MANIFEST_NAME))

    @property
    def has_reconstruction(self) -> bool:
        """True when the bundle has the reconstruction branch: the ``shape_decoder`` stage and
        the proposal stage's ``shape_code`` output."""
        return ("shape_decoder" in self.stages
                and SHAPE_CODE in self.stages["proposal"].output_names)

    @property
    def shape_grid(self) -> int:
        """The model's marching-cubes cells per axis of the unit box (model config
        ``shape_grid``)."""
        return int(self.manifest["model_config"].get("shape_grid", 32))

    @property
    def mesh_grid(self) -> int:
        """Marching-cubes cells per axis the runtime meshes with: the manifest's
        ``inference.mesh_grid``, else ``runtime.meshing.DEFAULT_MESH_GRID`` (at most
        :attr:`shape_grid`)."""
        from runtime.meshing import DEFAULT_MESH_GRID

        value = self.manifest.get("inference", {}).get("mesh_grid")
        if value is None:
            return min(self.shape_grid, DEFAULT_MESH_GRID)
        return int(value)

    @property
    def has_no_box_detector(self) -> bool:
        """True when the bundle has the no-box detector (:data:`NO_BOX_STAGES`)."""
        return all(s in self.stages for s in NO_BOX_STAGES.values())

    @property
    def has_predicted_box_detector(self) -> bool:
        """True when the bundle has the predicted-box detector (:data:`PREDICTED_BOX_STAGES`)."""
        return all(s in self.stages for s in PREDICTED_BOX_STAGES.values())

    @property
    def has_detector2d(self) -> bool:
        """True when the bundle has the 2D detector (:data:`DETECTOR2D`)."""
        return DETECTOR2D in self.stages

    @property
    def detector2d_params(self) -> Detector2DParams:
        """The 2D detector's decoding (manifest ``detector2d``); BundleError without one."""
        if not self.has_detector2d:
            raise BundleError(f"bundle {str(self.root)!r} has no {DETECTOR2D!r} stage")
        return Detector2DParams.from_manifest(self.manifest.get(DETECTOR2D),
                                              str(self.root / MANIFEST_NAME))

    @property
    def multiview_depth_params(self) -> MultiViewDepthParams | None:
        """The plane sweep that refines the image stage's depth over each keyframe's posed
        neighbours (manifest ``multiview_depth``, ``runtime.mvdepth``); None without one
        (the monocular depth is scattered)."""
        return _multiview_depth_of(self.manifest, self.root / MANIFEST_NAME)

    def stage_path(self, stage: str) -> Path:
        return self.root / self.stages[stage].file


MULTIVIEW_DEPTH = "multiview_depth"
"""The manifest section of the plane sweep's parameters (:class:`MultiViewDepthParams`)."""


def _multiview_depth_of(manifest: Mapping[str, Any], where: Path) -> MultiViewDepthParams | None:
    section = manifest.get(MULTIVIEW_DEPTH)
    if section is None:
        return None
    try:
        return MultiViewDepthParams.from_mapping(section, MULTIVIEW_DEPTH)
    except ValueError as exc:
        raise BundleError(f"{where}: {exc}") from None


def load_bundle(path: str | Path) -> Bundle:
    """Read and verify a bundle directory (or its manifest.json).

    Checks, in order: the manifest exists and is a JSON object; its format version is one this
    code reads; every stage of :data:`STAGES` is listed, its file a plain name inside the
    bundle (:func:`is_plain_file_name`), its sha256 64 hex digits, and the file exists with
    that sha256; the model config parses into :class:`GlueParams` (each parameter of its
    type), its hash matches the manifest's ``config_sha256`` and the manifest's ``glue``
    section agrees with it; the sections the properties read have their types.
    Raises :class:`BundleError` naming what failed.
    """
    root = Path(path)
    if root.is_file() and root.name == MANIFEST_NAME:
        root = root.parent
    if not root.is_dir():
        raise BundleError(f"bundle directory {str(root)!r} does not exist")
    mpath = root / MANIFEST_NAME
    if not mpath.is_file():
        raise BundleError(f"bundle {str(root)!r} has no {MANIFEST_NAME}")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except OSError as e:
        raise BundleError(f"{mpath}: cannot read ({e})") from e
    except (UnicodeDecodeError, ValueError, RecursionError) as e:  # JSONDecodeError among them
        raise BundleError(f"{mpath}: not valid JSON ({e})") from e
    if not isinstance(manifest, dict):
        raise BundleError(f"{mpath}: the manifest must be a JSON object, got "
                          f"{type(manifest).__name__}")
    version = manifest.get("format_version")
    if version not in SUPPORTED_FORMATS:
        raise BundleError(f"{mpath}: unknown bundle format version {version!r}; this runtime "
                          f"reads {list(SUPPORTED_FORMATS)}")

    stages_raw = manifest.get("stages")
    if not isinstance(stages_raw, Mapping):
        raise BundleError(f"{mpath}: 'stages' must be an object naming {list(STAGES)}")
    missing = [s for s in STAGES if s not in stages_raw]
    if missing:
        raise BundleError(f"{mpath}: bundle misses stage(s) {missing}")
    present = (*STAGES, *(s for s in OPTIONAL_STAGES if s in stages_raw))
    try:
        stages = {s: StageSpec.from_dict(s, stages_raw[s]) for s in present}
    except BundleError as e:
        raise BundleError(f"{mpath}: {e}") from None
    for spec in stages.values():
        fpath = root / spec.file
        if not fpath.is_file():
            raise BundleError(f"{mpath}: stage {spec.name!r}: file {spec.file!r} is missing "
                              f"from {str(root)!r}")
        digest = file_sha256(fpath)
        if digest != spec.sha256:
            raise BundleError(f"{mpath}: stage {spec.name!r}: checksum mismatch for "
                              f"{spec.file!r}: manifest says sha256 {spec.sha256}, file has "
                              f"{digest}")

    for what, alternate in ALTERNATE_DETECTORS.items():
        _check_alternate_stages(stages, alternate, what, mpath)
    if DETECTOR2D in stages:
        Detector2DParams.from_manifest(manifest.get(DETECTOR2D), str(mpath))

    cfg = manifest.get("model_config")
    if not isinstance(cfg, dict):
        raise BundleError(f"{mpath}: 'model_config' must be an object")
    try:
        cfg_sha = config_sha256(cfg)
    except ValueError as e:  # NaN or inf, which strict JSON has no words for
        raise BundleError(f"{mpath}: 'model_config' holds a number that is not finite ({e})"
                          ) from None
    if manifest.get("config_sha256") != cfg_sha:
        raise BundleError(f"{mpath}: 'config_sha256' does not match the model_config it "
                          "describes (was the manifest edited?)")
    try:
        glue = GlueParams.from_config(cfg)
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{mpath}: model_config does not give the glue parameters: {e}") from e
    _check_glue_section(manifest.get("glue"), glue, mpath)
    inference = manifest.get("inference", {})
    if not isinstance(inference, Mapping):
        raise BundleError(f"{mpath}: 'inference' must be an object")
    SessionSettings.from_manifest(inference.get("session"), str(mpath))
    mesh_grid = inference.get("mesh_grid")
    if mesh_grid is not None and not _is_int(mesh_grid, 2):
        raise BundleError(f"{mpath}: 'inference.mesh_grid' must be an int >= 2, got "
                          f"{mesh_grid!r}")
    classes = cfg.get("classes")
    if not isinstance(classes, list) or not classes or not all(isinstance(c, str)
                                                               for c in classes):
        raise BundleError(f"{mpath}: model_config 'classes' must be a non-empty list of names")
    _check_described_sections(manifest, mpath)
    return Bundle(root=root, manifest=manifest, glue=glue, classes=tuple(classes), stages=stages)


_DECODE_THRESHOLDS = ("default_score_threshold", "default_score_threshold_no_boxes",
                      "default_score_threshold_detector2d")


def _check_described_sections(manifest: Mapping[str, Any], where: Path) -> None:
    """What :class:`Bundle`'s properties read besides the checked sections: ``model`` (name
    and version), ``inference.keyframes``, the ``decode`` thresholds and ``model_config``'s
    ``shape_grid``; each may be absent, and is refused here when it has the wrong type (the
    properties would raise later, far from the manifest)."""
    model = manifest.get("model", {})
    if not isinstance(model, Mapping) or any(
            not isinstance(model.get(k, ""), str) for k in ("name", "version")):
        raise BundleError(f"{where}: 'model' must be an object whose 'name' and 'version' are "
                          f"strings, got {model!r}")
    keyframes = manifest.get("inference", {}).get("keyframes")
    if keyframes is not None and not _is_int(keyframes, 1):
        raise BundleError(f"{where}: 'inference.keyframes' must be an int >= 1, got "
                          f"{keyframes!r}")
    decode = manifest.get("decode", {})
    if not isinstance(decode, Mapping):
        raise BundleError(f"{where}: 'decode' must be an object, got {type(decode).__name__}")
    for key in _DECODE_THRESHOLDS:
        t = decode.get(key)
        if t is not None and not is_finite_number(t):
            raise BundleError(f"{where}: 'decode.{key}' must be a number, got {t!r}")
    _multiview_depth_of(manifest, where)
    grid = manifest["model_config"].get("shape_grid")
    if grid is not None and not _is_int(grid, 2):
        raise BundleError(f"{where}: model_config 'shape_grid' must be an int >= 2, got "
                          f"{grid!r}")


def _is_int(value: Any, least: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int) and value >= least


def _check_alternate_stages(stages: Mapping[str, StageSpec], alternate: Mapping[str, str],
                            what: str, where: Path) -> None:
    """An alternate stage-3 detector's stages (``alternate``: base stage -> its own) come
    together, each with the interface of the stage it stands in for (the pipeline feeds them
    the same arrays)."""
    have = [s for s in alternate.values() if s in stages]
    if not have:
        return
    if len(have) != len(alternate):
        lacking = [s for s in alternate.values() if s not in stages]
        raise BundleError(f"{where}: the {what} detector needs the stages "
                          f"{list(alternate.values())}; {lacking} missing")
    for base, alt in alternate.items():
        a, b = stages[base], stages[alt]
        if (a.inputs, a.outputs) != (b.inputs, b.outputs):
            raise BundleError(f"{where}: stage {alt!r} must have the inputs and outputs of "
                              f"{base!r} (the {what} detector runs it in its place)")


def _check_glue_section(section: Any, glue: GlueParams, where: Path) -> None:
    """The manifest's ``glue`` section (the GlueParams fields) must agree with model_config."""
    if not isinstance(section, Mapping):
        raise BundleError(f"{where}: 'glue' must be an object of the glue parameters")
    for f in fields(GlueParams):
        want = getattr(glue, f.name)
        # a field added after a bundle was written is absent from its glue section; the
        # model_config then lacks it too and GlueParams took the field's default
        got = section.get(f.name, f.default if f.default is not MISSING else None)
        if isinstance(want, tuple):
            got = tuple(got) if isinstance(got, list) else got
        if isinstance(want, RefineParams) and isinstance(got, Mapping):
            # the refinement's own defaults fill the keys an older bundle lacks
            try:
                got_params = RefineParams.from_mapping(got, "glue.refine")
            except ValueError as exc:
                raise BundleError(f"{where}: {exc}") from None
            differ = [r.name for r in fields(RefineParams)
                      if getattr(got_params, r.name) != getattr(want, r.name)]
            if differ:
                raise BundleError(f"{where}: the refinement's {', '.join(differ)} in 'glue' "
                                  "differ from model_config's")
            continue
        if isinstance(want, RefineParams):
            want = dataclasses.asdict(want)
        if got != want:
            raise BundleError(f"{where}: glue parameter {f.name!r} is {got!r} in 'glue' but "
                              f"{want!r} in model_config")


# --------------------------------------------------------------------------------------------
# Sessions


def resolve_providers(providers: Sequence[str] | None, *, fallback: bool = False) -> list[str]:
    """The execution providers to build sessions with, CPU always last.

    providers: onnxruntime names ("CUDAExecutionProvider", ...) or the aliases "cpu", "cuda",
    "tensorrt" / "trt", in order of preference; None means CPU only. A provider this
    onnxruntime build lacks raises a BundleError, or with ``fallback`` is dropped with a
    RuntimeWarning (the session then runs on what is left, CPU at worst).
    """
    import onnxruntime as ort

    asked = ["CPUExecutionProvider"] if not providers else [
        _PROVIDER_ALIASES.get(p.lower(), p) for p in providers]
    available = ort.get_available_providers()
    out: list[str] = []
    for p in asked:
        if p not in available:
            msg = (f"execution provider {p!r} is not available in this onnxruntime build "
                   f"(available: {available})")
            if not fallback:
                raise BundleError(msg)
            warnings.warn(msg + "; falling back", RuntimeWarning, stacklevel=3)
            continue
        if p not in out:
            out.append(p)
    if "CPUExecutionProvider" in out:
        out.remove("CPUExecutionProvider")
    out.append("CPUExecutionProvider")
    return out


def create_sessions(
    bundle: Bundle,
    providers: Sequence[str] | None = None,
    threads: int | None = None,
    *,
    fallback: bool = False,
    cpu_mem_arena: bool | None = None,
    settings: SessionSettings | None = None,
) -> dict[str, Any]:
    """One onnxruntime InferenceSession per stage, built once; keys are :data:`STAGES`, then
    the optional stages the bundle has.

    providers: see :func:`resolve_providers` (default CPU only; CUDA / TensorRT when asked,
    with CPU last; an unavailable one raises unless ``fallback``). threads: intra-op threads
    per session (None: onnxruntime's default, one per physical core). Graph optimisation is
    ORT_ENABLE_ALL. Each graph must load, its ``config_sha256`` metadata match the
    manifest's, and its inputs and outputs be the manifest's (names, dtypes, ranks, fixed
    sizes); BundleError naming the stage and file otherwise.
    settings: the memory settings (default the bundle's :attr:`Bundle.session_settings`);
    cpu_mem_arena overrides theirs, e.g. False so that memory a stage frees goes back to the
    allocator (the benchmark's peak-memory runs). Run the sessions with
    :func:`stage_run_options` for the arena shrinkage.
    """
    import onnxruntime as ort

    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                or threads < 1):
        raise BundleError(f"threads must be an int >= 1 or None, got {threads!r}")
    chosen = resolve_providers(providers, fallback=fallback)
    base = bundle.session_settings if settings is None else settings
    if cpu_mem_arena is not None:
        base = dataclasses.replace(base, cpu_mem_arena=bool(cpu_mem_arena))
    sessions: dict[str, Any] = {}
    for stage in bundle.stages:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            opts.intra_op_num_threads = threads
        opts.enable_cpu_mem_arena = base.cpu_mem_arena
        opts.enable_mem_pattern = base.mem_pattern
        opts.add_session_config_entry("session.intra_op.allow_spinning",
                                      "1" if base.intra_op_spinning else "0")
        file = bundle.stages[stage].file
        try:
            sess = ort.InferenceSession(str(bundle.stage_path(stage)), sess_options=opts,
                                        providers=chosen)
        except Exception as e:  # onnxruntime's InvalidProtobuf, Fail, ... share no base class
            raise BundleError(f"stage {stage!r}: onnxruntime cannot load {file!r} "
                              f"({type(e).__name__}: {e})") from None
        meta = sess.get_modelmeta().custom_metadata_map
        if meta.get("config_sha256") != bundle.config_sha256:
            raise BundleError(f"stage {stage!r}: {file!r} was exported "
                              f"with config {meta.get('config_sha256')!r}, the manifest has "
                              f"{bundle.config_sha256!r}")
        _check_graph_interface(bundle.stages[stage], sess)
        sessions[stage] = sess
    return sessions


_ORT_DTYPES = {"tensor(float)": "float32", "tensor(int64)": "int64"}


def _check_graph_interface(spec: StageSpec, session: Any) -> None:
    """The stage's graph takes exactly the manifest's inputs and gives its outputs, each of the
    manifest's dtype and rank, and of its size on every axis the graph fixes (what
    :func:`check_stage_inputs` holds the arrays to, so that onnxruntime never sees others)."""
    names = [a.name for a in session.get_inputs()]
    if set(names) != set(spec.input_names):
        raise BundleError(f"stage {spec.name!r}: graph inputs {names} of {spec.file!r} differ "
                          f"from the manifest's {list(spec.input_names)}")
    outputs = {a.name: a for a in session.get_outputs()}
    lacking = [n for n in spec.output_names if n not in outputs]
    if lacking:
        raise BundleError(f"stage {spec.name!r}: {spec.file!r} has no output(s) {lacking} "
                          f"(its outputs: {list(outputs)})")
    graph = {a.name: a for a in session.get_inputs()} | outputs
    for t in (*spec.inputs, *spec.outputs):
        arg = graph[t.name]
        dtype, dims = _ORT_DTYPES.get(arg.type, arg.type), list(arg.shape)
        if dtype != t.dtype or len(dims) != t.rank or any(
                isinstance(g, int) and g != d for g, d in zip(dims, t.shape)):
            raise BundleError(f"stage {spec.name!r}: {t.name!r} is {dtype} of shape "
                              f"{tuple(dims)} in {spec.file!r} but {t.dtype} of shape "
                              f"{t.shape_str()} in the manifest")


def stage_run_options(session: Any, settings: SessionSettings) -> Any:
    """The onnxruntime RunOptions to run ``session`` with under ``settings``: with
    ``arena_shrinkage`` (and the session's CPU arena on), the arena hands its free chunks back
    at the end of every run; else None (onnxruntime's defaults)."""
    if not settings.arena_shrinkage or not session.get_session_options().enable_cpu_mem_arena:
        return None
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


def check_stage_inputs(spec: StageSpec, arrays: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Check a stage's input arrays against its spec; return them C-contiguous.

    Every input must be present (no extra ones), have the spec's dtype (no silent casts) and
    rank, its static sizes, and one size per dynamic axis name across all inputs.
    Raises BundleError naming the stage, the input and expected vs got.
    """
    names = set(spec.input_names)
    missing = [n for n in spec.input_names if n not in arrays]
    extra = sorted(set(arrays) - names)
    if missing or extra:
        raise BundleError(f"stage {spec.name!r}: inputs missing {missing}, unexpected {extra}; "
                          f"expected {list(spec.input_names)}")
    out: dict[str, np.ndarray] = {}
    axes: dict[str, tuple[int, str]] = {}
    for t in spec.inputs:
        a = np.asarray(arrays[t.name])
        bad = a.dtype != np.dtype(t.dtype) or a.ndim != t.rank or any(
            isinstance(d, int) and a.shape[i] != d for i, d in enumerate(t.shape))
        if bad:
            raise BundleError(f"stage {spec.name!r}: input {t.name!r} expected {t.dtype} of "
                              f"shape {t.shape_str()}, got {a.dtype} of shape {a.shape}")
        for i, d in t.dynamic_axes.items():
            if d in axes and axes[d][0] != a.shape[i]:
                size, other = axes[d]
                raise BundleError(f"stage {spec.name!r}: input {t.name!r} axis {i} ({d}) is "
                                  f"{a.shape[i]} but {other!r} gives {d} = {size}")
            axes.setdefault(d, (a.shape[i], t.name))
        out[t.name] = np.ascontiguousarray(a)
    return out


def run_stage(session: Any, spec: StageSpec, run_options: Any = None,
              **arrays: Any) -> dict[str, np.ndarray]:
    """Run one stage's session on checked inputs (with ``run_options``, an onnxruntime
    RunOptions or None); returns {output name: array} in spec order."""
    feed = check_stage_inputs(spec, arrays)
    outs = session.run(list(spec.output_names), feed, run_options)
    return dict(zip(spec.output_names, outs))
