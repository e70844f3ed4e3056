"""`scatterdet batch --engine ray` on a real local Ray (``ray.init(num_cpus=2)``, started once
for this module): two detector actors over a Parquet listing of generated scenes with one
corrupted scene; each good scene's detections equal ``Detector.detect``'s, the bad one is an
error record, the Parquet table has one row per detection, and a re-run after deleting one
result processes exactly that scene. Needs the ``fleet`` extra (scripts/setup.sh installs it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
pq = pytest.importorskip("pyarrow.parquet")

import pyarrow as pa  # noqa: E402

import sdk.cli  # noqa: E402
from sdk.batch import BatchOptions, bundle_info, list_scenes  # noqa: E402
from sdk.batch_ray import ray_engine  # noqa: E402
from sdk.batch_run import run_batch  # noqa: E402
from sdk.batch_store import ResultStore  # noqa: E402
from sdk.detector import default_bundle_path  # noqa: E402

BAD = "scene_broken_image"
GOOD = [f"scene_{i:02d}" for i in range(4)]


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def listing(batch_scenes, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("listing") / "scenes.parquet"
    pq.write_table(pa.table({"path": [str(batch_scenes / s) for s in [*GOOD, BAD]]}), path)
    return path


@pytest.fixture(scope="module")
def ray_job(local_ray, listing, tmp_path_factory):
    """The first run of the job: (out folder, summary)."""
    out = tmp_path_factory.mktemp("ray_out")
    store = ResultStore(out, bundle_info(default_bundle_path()), BatchOptions())
    engine = ray_engine(default_bundle_path(), store.options, workers=2, threads=1)
    summary = run_batch(list_scenes(listing), store, engine, engine_name="ray", progress=False)
    return out, summary


def test_ray_batch_detections_equal_detector_detect(ray_job, batch_reference, same_detections):
    out, summary = ray_job
    assert (summary.scenes, summary.processed, summary.failed) == (5, 4, 1)
    for scene_id in GOOD:
        data = json.loads((out / "scenes" / scene_id / "detections.json").read_text())
        same_detections(data["detections"], batch_reference[scene_id])
        record = json.loads((out / "scenes" / scene_id / "batch.json").read_text())
        assert record["peak_rss_mib"] > 0 and record["worker"]


def test_ray_batch_records_the_corrupted_scene(ray_job, batch_scenes):
    out, summary = ray_job
    assert [s for s, _ in summary.failures] == [BAD]
    error = json.loads((out / "errors" / f"{BAD}.json").read_text())
    assert error["scene"] == str(batch_scenes / BAD) and error["error_type"] == "SceneError"
    assert "color/0.jpg: cannot read image header" in error["error"]


def test_ray_batch_table_has_one_row_per_detection(ray_job, batch_reference):
    out, summary = ray_job
    info = bundle_info(default_bundle_path())
    rows = pq.read_table(out / "detections.parquet").to_pylist()
    assert summary.table_rows == len(rows) == sum(len(batch_reference[s]) for s in GOOD)
    for scene_id in GOOD:
        mine = [r for r in rows if r["scene_id"] == scene_id]
        assert [r["label"] for r in mine] == [d["label"] for d in batch_reference[scene_id]]
        assert [r["score"] for r in mine] == pytest.approx(
            [d["score"] for d in batch_reference[scene_id]], abs=2e-5)
    assert {(r["bundle_name"], r["bundle_version"]) for r in rows} == {(info.name, info.version)}


def test_ray_batch_rerun_processes_exactly_the_deleted_scene(ray_job, listing, capsys):
    out, _ = ray_job
    before = {s: (out / "scenes" / s / "batch.json").read_text() for s in GOOD}
    (out / "scenes" / GOOD[2] / "detections.json").unlink()
    rc = sdk.cli.main(["batch", str(listing), "--out", str(out), "--engine", "ray",
                       "--workers", "2", "--no-progress"])
    assert rc == 1  # the corrupted scene is tried again and fails again
    line = next(s for s in capsys.readouterr().out.splitlines() if s.startswith("batch (ray)"))
    assert "5 scenes: 1 processed, 3 already done, 1 failed" in line
    after = {s: (out / "scenes" / s / "batch.json").read_text() for s in GOOD}
    assert [s for s in GOOD if after[s] != before[s]] == [GOOD[2]]
