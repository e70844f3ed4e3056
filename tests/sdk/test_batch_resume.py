"""``scatterdet batch`` killed with SIGKILL in the middle of a job, then run again: a real
process on the shipped bundle and a folder of small generated scenes (2 frames of 160x120).

After the resume every scene has exactly one result, the scenes done before the kill were not
run again, no JSON or Parquet file under OUT is truncated (every one parses, and no temporary
file of the killed run is left), and the summary, its printed line and the table agree with
the files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCENES = 8
KILL_AFTER = 2  # scenes with a record when the first run is killed
ROOMS = 4  # scenes generated; the others are copies of them under other names
SIZE = (160, 120)  # the shipped bundle's network size


def _batch(scans: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sdk.cli", "batch", str(scans), "--out",
                             str(out), "--no-progress", "--threads", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _records(out: Path) -> dict[str, bytes]:
    """scene id -> its batch.json bytes, for the records that are whole."""
    got = {}
    for path in (out / "scenes").glob("*/batch.json"):
        data = path.read_bytes()
        json.loads(data)  # a record is renamed into place whole, or not there at all
        got[path.parent.name] = data
    return got


@pytest.mark.slow
def test_a_batch_killed_mid_run_resumes_with_every_scene_done_once(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from synth.generate import generate_scene

    scans, out = tmp_path / "scans", tmp_path / "out"
    ids = [f"scene_{i:02d}" for i in range(SCENES)]
    for i, scene_id in enumerate(ids):
        if i < ROOMS:
            generate_scene(400 + i, frames=2, size=SIZE).write(scans / scene_id, scene_id)
        else:
            shutil.copytree(scans / ids[i % ROOMS], scans / scene_id)

    first = _batch(scans, out)
    deadline = time.monotonic() + 120
    try:
        while len(_records(out)) < KILL_AFTER:
            assert first.poll() is None, f"the first run ended early: {first.communicate()}"
            assert time.monotonic() < deadline, "the first run made no progress"
            time.sleep(0.01)
        os.kill(first.pid, signal.SIGKILL)
    finally:
        first.kill()
        first.communicate()
    assert first.returncode == -signal.SIGKILL
    done_before = _records(out)
    assert KILL_AFTER <= len(done_before) < SCENES, "the kill came after the job was done"

    second = _batch(scans, out)
    stdout, stderr = second.communicate(timeout=300)
    assert second.returncode == 0, stderr
    line = next(s for s in stdout.splitlines() if s.startswith("batch ("))
    resumed = SCENES - len(done_before)
    assert (f"{SCENES} scenes: {resumed} processed, {len(done_before)} already done, 0 failed"
            in line), line

    # every scene exactly once, those done before the kill untouched (not run again)
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ids
    assert not (out / "errors").exists() or not any((out / "errors").iterdir())
    records = _records(out)
    assert sorted(records) == ids
    assert all(records[s] == data for s, data in done_before.items())
    pids = {json.loads(records[s])["worker"] for s in ids if s not in done_before}
    assert len(pids) == 1 and not pids & {json.loads(d)["worker"] for d in done_before.values()}

    # nothing truncated, nothing of the killed run's left half-written
    left = [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert not left, f"temporary files left: {left}"
    detections = {}
    for path in out.rglob("*.json"):
        data = json.loads(path.read_text())
        if path.name == "detections.json":
            detections[path.parent.name] = data["detections"]
    assert sorted(detections) == ids
    for scene_id in ids:
        record = json.loads(records[scene_id])
        assert record["scene_id"] == scene_id and record["scene"] == str(scans / scene_id)
        assert record["detections"] == len(detections[scene_id])

    # the summary and the table agree with the files
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["scenes"], summary["processed"], summary["skipped"], summary["failed"]) == (
        SCENES, resumed, len(done_before), 0)
    rows = pq.read_table(out / "detections.parquet").to_pylist()
    assert summary["table_rows"] == len(rows) == sum(len(d) for d in detections.values())
    for scene_id in ids:
        mine = [r for r in rows if r["scene_id"] == scene_id]
        assert [r["detection"] for r in mine] == list(range(len(detections[scene_id])))
        assert [r["label"] for r in mine] == [d["label"] for d in detections[scene_id]]
