"""The engine-independent part of ``scatterdet batch`` (docs/FLEET.md): what a job is (the
scene listing and the options), what a worker does with one scene, and the bundle as bytes.

    tasks = list_scenes("scans/")                     # or a text / Parquet listing of paths
    processor = SceneProcessor(bundle_dir, BatchOptions(glb=True))   # loads the bundle once
    outcome = processor(tasks[0])                     # never raises for a bad scene

A :class:`SceneOutcome` carries the ``scatterdet detect`` JSON (``sdk.io.result_json``) and
the optional GLB as text and bytes, so the engines (``sdk.batch_run`` in this process or a
process pool, ``sdk.batch_ray`` on Ray actors) send results back to the one process that
writes them (``sdk.batch_store``). :func:`read_bundle_files` / :func:`write_bundle_files`
carry a bundle through Ray's object store, so workers need no shared filesystem for the model.
Torch-free; pyarrow is imported only to read a Parquet listing.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import socket
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from runtime.bundle import MANIFEST_NAME, file_sha256, is_plain_file_name, load_bundle
from runtime.scene import SceneWarning
from sdk.detector2d_choice import Detector2DChoice

PARQUET_PATH_COLUMN = "path"
"""Column of a Parquet listing that holds the scene paths (a one-column table may name it
otherwise)."""

FLEET_HINT = "pip install 'scatterdet[fleet]'"
"""What to install for Ray and pyarrow (the ``fleet`` extra)."""

MAX_SCENE_ID_BYTES = 230
"""The longest scene id (its directory name), UTF-8 bytes: its error record's temporary name
``.<id>.json.<pid>.tmp`` must fit the 255 bytes of a file name."""


class SceneTask(NamedTuple):
    """One scene of a job: ``scene_id`` (its directory name, the name of its results) and
    ``path`` (the scene directory, as the workers will open it)."""

    scene_id: str
    path: str


@dataclass(frozen=True)
class BatchOptions:
    """How every scene of a job is detected and what is written for it.

    use_2d_boxes: scatter inside the scenes' 2D boxes (False: whole images); max_frames:
    keyframes per scene (None: the bundle's); glb: also write ``scene.glb``; meshes: decode
    each detection's mesh into that GLB (needs ``glb`` and a bundle with the reconstruction
    branch); detector2d: what finds 2D boxes in scenes without them (plain values: each
    worker builds the detector). A scene's result is reused on a re-run only when it was made
    with equal options.
    """

    use_2d_boxes: bool = True
    max_frames: int | None = None
    meshes: bool = False
    glb: bool = False
    detector2d: Detector2DChoice = Detector2DChoice()

    def __post_init__(self) -> None:
        if not isinstance(self.detector2d, Detector2DChoice):
            raise TypeError(f"detector2d must be a Detector2DChoice, got "
                            f"{type(self.detector2d).__name__}")
        if self.max_frames is not None and (isinstance(self.max_frames, bool)
                                            or int(self.max_frames) < 1):
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")
        if self.meshes and not self.glb:
            raise ValueError("meshes are written into scene.glb: --meshes needs --glb")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class BundleInfo:
    """What the results of a job record about its bundle: the manifest's model name and
    version, and ``sha256`` of its manifest.json (which holds every stage file's sha256, so
    equal checksums mean equal bundles); classes: class names, index = class id."""

    name: str
    version: str
    sha256: str
    classes: tuple[str, ...]

    def to_dict(self) -> dict[str, str]:
        return {"name": self.name, "version": self.version, "sha256": self.sha256}


def bundle_info(bundle: str | Path) -> BundleInfo:
    """Verify a bundle directory (``load_bundle``) and describe it."""
    b = load_bundle(bundle)
    return BundleInfo(name=b.model_name, version=b.model_version,
                      sha256=file_sha256(b.root / MANIFEST_NAME), classes=b.classes)


@dataclass(frozen=True)
class SceneOutcome:
    """What a worker returns for one scene.

    ok: whether it was detected; result_json: the ``scatterdet detect`` JSON when ok;
    glb: ``scene.glb`` bytes when ok and asked for, else empty; detections: how many;
    box_source: where its 2D boxes came from (``DetectionResult.box_source``) when ok;
    error / error_type: the reason and the exception's class when not ok; seconds: the
    worker's time on the scene (reading, detecting, encoding); worker: ``host:pid``;
    peak_rss_mib: that worker process's peak resident memory so far, MiB.
    """

    scene_id: str
    path: str
    ok: bool
    result_json: str = ""
    glb: bytes = b""
    detections: int = 0
    box_source: str = ""
    error: str = ""
    error_type: str = ""
    seconds: float = 0.0
    worker: str = ""
    peak_rss_mib: float = 0.0

    def to_row(self) -> dict[str, Any]:
        """The outcome as a flat row of str / bytes / bool / int / float (a Ray Data row)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> SceneOutcome:
        """Inverse of :meth:`to_row`; numpy scalars (what Ray Data hands back) become Python
        values of each field's type."""
        return cls(**{f.name: _FIELD_TYPES[str(f.type)](row[f.name])
                      for f in dataclasses.fields(cls)})


_FIELD_TYPES: dict[str, Any] = {"str": str, "bytes": bytes, "bool": bool, "int": int,
                                "float": float}


def check_pool(workers: int | None, threads: int | None) -> None:
    """Validate an engine's pool: ``workers`` processes or actors (None: the engine's
    default) of ``threads`` onnxruntime threads each (None: onnxruntime's default)."""
    for flag, value in (("--workers", workers), ("--threads", threads)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                                  or value < 1):
            raise ValueError(f"{flag} must be an integer >= 1, got {value!r}")


def worker_name() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, MiB (``getrusage``)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / (1 << 20) if sys.platform == "darwin" else kib / 1024.0  # macOS says bytes


class SceneProcessor:
    """A worker's detector: the bundle loaded once, then one scene per call.

    bundle: a bundle directory; options: the job's :class:`BatchOptions`; threads:
    onnxruntime intra-op threads per session (None: onnxruntime's default).
    """

    def __init__(self, bundle: str | Path, options: BatchOptions,
                 threads: int | None = None) -> None:
        from sdk.detector import Detector

        self.detector = Detector(bundle, threads=threads, **options.detector2d.detector_kwargs())
        self.options = options
        if options.meshes and not self.detector.has_reconstruction:
            raise ValueError("--meshes needs a bundle with the reconstruction branch; "
                             f"{bundle} has none")

    def __call__(self, task: SceneTask) -> SceneOutcome:
        """Detect one scene. Any exception (a bad scene: unreadable image, broken pose file,
        missing intrinsics, ...) becomes an outcome with ``ok=False`` and the reason."""
        from sdk.io import result_json, scene_glb_bytes

        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():  # skipped frames are listed in the JSON instead
                warnings.simplefilter("ignore", SceneWarning)
                result = self.detector.detect(task.path, use_2d_boxes=self.options.use_2d_boxes,
                                              max_frames=self.options.max_frames,
                                              meshes=self.options.meshes)
            text = result_json(result, where=task.path)
            glb = scene_glb_bytes(result) if self.options.glb else b""
        except Exception as exc:  # one bad scene must not end the job
            return SceneOutcome(scene_id=task.scene_id, path=task.path, ok=False,
                                error=str(exc) or repr(exc), error_type=type(exc).__name__,
                                seconds=time.perf_counter() - t0, worker=worker_name(),
                                peak_rss_mib=peak_rss_mib())
        return SceneOutcome(scene_id=task.scene_id, path=task.path, ok=True, result_json=text,
                            glb=glb, detections=len(result.detections),
                            box_source=result.box_source,
                            seconds=time.perf_counter() - t0, worker=worker_name(),
                            peak_rss_mib=peak_rss_mib())


# --------------------------------------------------------------------------------------------
# The scene listing


def list_scenes(source: str | Path, exclude: str | Path | None = None) -> list[SceneTask]:
    """The scenes of a job, in listing order.

    source: a directory whose sub-directories are scenes (sorted by name; hidden ones and
    ``exclude``, e.g. the job's output folder, left out), a Parquet file with a
    ``path`` column (or a single column) of scene paths, or a text file of one path per line
    (blank lines and ``#`` comments skipped). Relative paths in a listing are taken from the
    listing's folder. Each scene's id is its directory name; two scenes of one name are an
    error (their results would collide), and so are a path holding NUL, a name that is not
    UTF-8 and one longer than :data:`MAX_SCENE_ID_BYTES` (no result file could carry it).
    Raises ValueError naming the source and the entry.
    """
    src = Path(source)
    try:
        src.stat()
    except (OSError, ValueError) as exc:  # missing, a name too long, a NUL in it
        raise ValueError(f"{src}: no such directory or listing file ({exc})") from None
    if src.is_dir():
        if (src / "color").is_dir():
            raise ValueError(f"{src}: is a scene itself (it has color/); give the folder of "
                             "scenes above it, or a listing file")
        skip = Path(exclude).resolve() if exclude is not None else None
        paths = [str(p) for p in sorted(src.iterdir())
                 if p.is_dir() and not p.name.startswith(".") and p.resolve() != skip]
        if not paths:
            raise ValueError(f"{src}: holds no scene directories")
    elif src.is_file():
        raw = _parquet_paths(src) if src.suffix.lower() == ".parquet" else _text_paths(src)
        if not raw:
            raise ValueError(f"{src}: lists no scene paths")
        paths = [str(p if Path(p).is_absolute() else src.parent / p) for p in raw]
    else:
        raise ValueError(f"{src}: no such directory or listing file")
    return _tasks(paths, src)


def _text_paths(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the listing ({exc})") from None
    return [s for s in (line.strip() for line in lines) if s and not s.startswith("#")]


def _parquet_paths(path: Path) -> list[str]:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError(f"{path}: reading a Parquet listing needs pyarrow ({FLEET_HINT})"
                         ) from None
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises its own ArrowInvalid / OSError kinds
        raise ValueError(f"{path}: cannot read Parquet ({exc})") from None
    names = table.column_names
    if PARQUET_PATH_COLUMN in names:
        column = PARQUET_PATH_COLUMN
    elif len(names) == 1:
        column = names[0]
    else:
        raise ValueError(f"{path}: no {PARQUET_PATH_COLUMN!r} column of scene paths (columns: "
                         f"{names})")
    values = table.column(column).to_pylist()
    bad = [i for i, v in enumerate(values) if not isinstance(v, str) or not v.strip()]
    if bad:
        raise ValueError(f"{path}: row {bad[0]} of column {column!r} is not a path: "
                         f"{values[bad[0]]!r}")
    return [v.strip() for v in values]


def _tasks(paths: Sequence[str], where: Path) -> list[SceneTask]:
    tasks: list[SceneTask] = []
    seen: dict[str, str] = {}
    for p in paths:
        if "\0" in p:
            raise ValueError(f"{where}: {p!r} holds a NUL character, which no path can")
        scene_id = Path(p).name
        if scene_id in ("", ".", ".."):
            raise ValueError(f"{where}: {p!r} does not name a scene directory")
        try:
            size = len(scene_id.encode("utf-8"))
        except UnicodeEncodeError:  # a directory name that is not UTF-8 (surrogate escapes)
            raise ValueError(f"{where}: the scene name {scene_id!r} is not UTF-8, which the "
                             "results table stores names in") from None
        if size > MAX_SCENE_ID_BYTES:
            raise ValueError(f"{where}: the scene name {scene_id[:40]!r}... is {size} bytes "
                             f"long; its result files need names of at most "
                             f"{MAX_SCENE_ID_BYTES}")
        if scene_id in seen:
            raise ValueError(f"{where}: two scenes are named {scene_id!r} ({seen[scene_id]} and "
                             f"{p}); their results would land in one folder")
        seen[scene_id] = p
        tasks.append(SceneTask(scene_id, p))
    return tasks


# --------------------------------------------------------------------------------------------
# The bundle as bytes


def read_bundle_files(bundle: str | Path) -> dict[str, bytes]:
    """The files of a verified bundle, ``{file name: bytes}``: manifest.json and every stage
    file the manifest names (what :func:`write_bundle_files` lays out again)."""
    b = load_bundle(bundle)
    names = [MANIFEST_NAME, *(spec.file for spec in b.stages.values())]
    return {name: (b.root / name).read_bytes() for name in names}


def write_bundle_files(files: Mapping[str, bytes], directory: str | Path) -> Path:
    """Write :func:`read_bundle_files`' files into ``directory`` (created); returns it.
    ``load_bundle`` on it verifies every stage file against the manifest again."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        if not is_plain_file_name(name):
            raise ValueError(f"bundle file name {name!r} is not a plain file name")
        (out / name).write_bytes(data)
    return out
