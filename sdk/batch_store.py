"""Where ``scatterdet batch`` puts its results, and what makes a scene count as done.

    OUT/scenes/<scene_id>/detections.json   the ``scatterdet detect`` JSON of the scene
                         /scene.glb         with --glb (and its meshes with --meshes)
                         /batch.json        written last: bundle (name, version, sha256),
                                            options, box source, seconds, worker, peak
                                            memory
    OUT/errors/<scene_id>.json              a scene that failed: its path and the reason
    OUT/detections.parquet                  one row per detection of every done scene
    OUT/summary.json                        the counts of the latest run

Only the driver process writes here (workers send their results back), each file through a
temporary name and an atomic rename, so an interrupted job leaves whole files (and at most the
temporary file it was writing, which the next run removes). A scene is done when its
``batch.json`` names the job's bundle checksum and options and its files exist; a re-run skips
those and finishes the rest. Torch-free; pyarrow is imported only to write the
Parquet table (without it the table is left out and the summary says so).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sdk.batch import BatchOptions, BundleInfo, SceneOutcome, SceneTask
from sdk.io import OUTPUT_FILES

RECORD = "batch.json"
TABLE = "detections.parquet"
SUMMARY = "summary.json"

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("scene_id", "string"), ("scene_path", "string"), ("bundle_name", "string"),
    ("bundle_version", "string"), ("bundle_sha256", "string"), ("box_source", "string"),
    ("detection", "int32"),
    ("label", "string"), ("class_id", "int32"), ("score", "float64"),
    ("x", "float64"), ("y", "float64"), ("z", "float64"),
    ("dx", "float64"), ("dy", "float64"), ("dz", "float64"), ("yaw", "float64"),
)
"""Columns of ``detections.parquet`` and their Arrow types: one row per detection, where its
scene's 2D boxes came from (``box_source``: given, bundle, user or none), its index in the
scene's JSON (highest score first), the box centre (x, y, z) and full size
(dx, dy, dz) in the scene's world frame, metres, yaw in radians about +z; the values of the
JSON (rounded to 5 decimals)."""


class ResultStore:
    """The output folder of one job: its bundle and options decide which results count.

    out: the folder (created); bundle: the job's :class:`~sdk.batch.BundleInfo`;
    options: the job's :class:`~sdk.batch.BatchOptions`.
    """

    def __init__(self, out: str | Path, bundle: BundleInfo, options: BatchOptions) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"--out {self.out}: exists and is not a directory")
        self.bundle = bundle
        self.options = options
        self.scenes_dir = self.out / "scenes"
        self.errors_dir = self.out / "errors"

    def scene_dir(self, scene_id: str) -> Path:
        return self.scenes_dir / scene_id

    def error_path(self, scene_id: str) -> Path:
        return self.errors_dir / f"{scene_id}.json"

    @property
    def table_path(self) -> Path:
        return self.out / TABLE

    def result_files(self) -> tuple[str, ...]:
        """The files a done scene has besides its record."""
        glb = (OUTPUT_FILES["glb"],) if self.options.glb else ()
        return (OUTPUT_FILES["json"], *glb)

    def record(self, scene_id: str) -> dict[str, Any] | None:
        """A scene's ``batch.json``, or None when it has none readable."""
        try:
            data = json.loads((self.scene_dir(scene_id) / RECORD).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        return data if isinstance(data, dict) else None

    def is_done(self, task: SceneTask) -> bool:
        """Whether the scene has a result of this job's bundle (same manifest checksum) and
        options, with all its files."""
        rec = self.record(task.scene_id)
        if rec is None or rec.get("bundle", {}).get("sha256") != self.bundle.sha256:
            return False
        if rec.get("options") != self.options.to_dict():
            return False
        folder = self.scene_dir(task.scene_id)
        return all((folder / name).is_file() for name in self.result_files())

    def write(self, outcome: SceneOutcome) -> None:
        """Write a worker's outcome: the scene's files and record, or its error record (and
        then no stale result of that scene is left)."""
        folder = self.scene_dir(outcome.scene_id)
        if not outcome.ok:
            shutil.rmtree(folder, ignore_errors=True)
            _write_atomic(self.error_path(outcome.scene_id), _json_bytes({
                "scene_id": outcome.scene_id, "scene": outcome.path, "error": outcome.error,
                "error_type": outcome.error_type, "bundle": self.bundle.to_dict(),
                "options": self.options.to_dict(), "seconds": round(outcome.seconds, 3),
                "worker": outcome.worker, "finished": _now()}))
            return
        (folder / RECORD).unlink(missing_ok=True)  # the scene is not done until the record
        _write_atomic(folder / OUTPUT_FILES["json"], outcome.result_json.encode("utf-8"))
        glb = folder / OUTPUT_FILES["glb"]
        if self.options.glb:
            _write_atomic(glb, outcome.glb)
        else:
            glb.unlink(missing_ok=True)  # from an earlier run with --glb
        _write_atomic(folder / RECORD, _json_bytes({
            "scene_id": outcome.scene_id, "scene": outcome.path,
            "bundle": self.bundle.to_dict(), "options": self.options.to_dict(),
            "detections": outcome.detections, "box_source": outcome.box_source,
            "seconds": round(outcome.seconds, 3),
            "worker": outcome.worker, "peak_rss_mib": round(outcome.peak_rss_mib, 1),
            "finished": _now()}))
        self.error_path(outcome.scene_id).unlink(missing_ok=True)

    def detection_rows(self, tasks: Sequence[SceneTask]) -> list[dict[str, Any]]:
        """The rows of the table (:data:`TABLE_COLUMNS`) for the done scenes among ``tasks``,
        in task order, read back from their JSON files."""
        rows: list[dict[str, Any]] = []
        class_ids = {name: i for i, name in enumerate(self.bundle.classes)}
        for task in tasks:
            if not self.is_done(task):
                continue
            path = self.scene_dir(task.scene_id) / OUTPUT_FILES["json"]
            data = json.loads(path.read_text(encoding="utf-8"))
            for i, det in enumerate(data["detections"]):
                (x, y, z), (dx, dy, dz) = det["center"], det["size"]
                rows.append({"scene_id": task.scene_id, "scene_path": task.path,
                             "bundle_name": self.bundle.name,
                             "bundle_version": self.bundle.version,
                             "bundle_sha256": self.bundle.sha256,
                             "box_source": data.get("box_source"), "detection": i,
                             "label": det["label"], "class_id": class_ids[det["label"]],
                             "score": det["score"], "x": x, "y": y, "z": z,
                             "dx": dx, "dy": dy, "dz": dz, "yaw": det["yaw"]})
        return rows

    def write_table(self, tasks: Sequence[SceneTask]) -> int | None:
        """Write ``detections.parquet`` over the done scenes among ``tasks``; returns its row
        count, or None when pyarrow is not installed (then no table is written)."""
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            return None
        rows = self.detection_rows(tasks)
        schema = pa.schema([(name, getattr(pa, kind)()) for name, kind in TABLE_COLUMNS])
        table = pa.Table.from_pylist(rows, schema=schema)
        tmp = _tmp_name(self.table_path)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, tmp)
        os.replace(tmp, self.table_path)
        return table.num_rows

    def remove_temporaries(self, tasks: Sequence[SceneTask]) -> int:
        """Remove the temporary files (``.<name>.<pid>.tmp``) that an interrupted run left
        unrenamed, in OUT, OUT/errors and the folders of ``tasks``: the scenes not done (a run
        killed while writing a scene's files leaves that scene not done, its record being
        written last). Returns how many were removed."""
        removed = 0
        for folder in (self.out, self.errors_dir, *(self.scene_dir(t.scene_id) for t in tasks)):
            try:
                entries = list(os.scandir(folder))
            except (FileNotFoundError, NotADirectoryError):
                continue
            for entry in entries:
                if _TEMPORARY.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                    os.unlink(entry.path)
                    removed += 1
        return removed

    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        path = self.out / SUMMARY
        _write_atomic(path, _json_bytes(dict(summary)))
        return path


def _json_bytes(data: Mapping[str, Any]) -> bytes:
    return (json.dumps(data, indent=2, allow_nan=False) + "\n").encode("utf-8")


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


_TEMPORARY = re.compile(r"\..+\.[0-9]+\.tmp")
"""What :func:`_tmp_name` makes."""


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)
