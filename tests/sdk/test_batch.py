"""`scatterdet batch` with the local engine: the scene listing, the results of a folder with
a corrupted scene in it (each good scene's detections equal ``Detector.detect``'s, the bad
one an error record, the Parquet table), the resume, the process pool and a worker that never
answers. The bundle is the shipped one (tests/test_torch_free.py: this engine leaves Ray
unimported)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import sdk.cli
from sdk.batch import BatchOptions, SceneTask, bundle_info, list_scenes
from sdk.batch_run import local_engine, run_batch
from sdk.batch_store import TABLE_COLUMNS, ResultStore
from sdk.detector import default_bundle_path

BAD = "scene_broken_image"
GOOD = [f"scene_{i:02d}" for i in range(4)]


def _summary_line(text: str) -> str:
    return next(line for line in text.splitlines() if line.startswith("batch ("))


def test_list_scenes_reads_a_folder_a_text_listing_and_a_parquet_listing(batch_scenes, tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    from_dir = list_scenes(batch_scenes)
    assert [t.scene_id for t in from_dir] == [*GOOD, BAD]  # sorted by name
    assert all(Path(t.path).parent == batch_scenes for t in from_dir)

    listing = tmp_path / "scenes.txt"
    rel = Path("..") / batch_scenes.name / "scene_01"  # relative to the listing's folder
    listing.write_text(f"# two scenes\n{batch_scenes / 'scene_03'}\n\n  {rel}  \n")
    from_text = list_scenes(listing)
    assert [t.scene_id for t in from_text] == ["scene_03", "scene_01"]
    assert Path(from_text[1].path).resolve() == (batch_scenes / "scene_01").resolve()

    table = tmp_path / "scenes.parquet"
    pq.write_table(pa.table({"site": ["a", "b"],
                             "path": [str(batch_scenes / "scene_02"), str(batch_scenes / BAD)]}),
                   table)
    assert list_scenes(table) == [SceneTask("scene_02", str(batch_scenes / "scene_02")),
                                  SceneTask(BAD, str(batch_scenes / BAD))]


def test_list_scenes_rejects_bad_listings(batch_scenes, tmp_path):
    twice = tmp_path / "twice.txt"
    twice.write_text(f"{batch_scenes / 'scene_00'}\n{tmp_path / 'other' / 'scene_00'}\n")
    with pytest.raises(ValueError, match="two scenes are named 'scene_00'"):
        list_scenes(twice)
    with pytest.raises(ValueError, match="is a scene itself"):
        list_scenes(batch_scenes / "scene_00")
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="lists no scene paths"):
        list_scenes(empty)
    with pytest.raises(ValueError, match="no such directory"):
        list_scenes(tmp_path / "missing")


def test_local_batch_detects_records_the_bad_scene_writes_the_table_and_resumes(
        batch_scenes, batch_reference, same_detections, tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "out"
    rc = sdk.cli.main(["batch", str(batch_scenes), "--out", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert rc == 1  # the exit status is the number of failed scenes
    assert "5 scenes: 4 processed, 0 already done, 1 failed" in _summary_line(printed)
    assert f"failed: {BAD}: " in printed

    info = bundle_info(default_bundle_path())
    for scene_id in GOOD:
        folder = out / "scenes" / scene_id
        data = json.loads((folder / "detections.json").read_text())
        same_detections(data["detections"], batch_reference[scene_id])
        record = json.loads((folder / "batch.json").read_text())
        assert record["bundle"] == info.to_dict() and record["detections"] == len(
            data["detections"])
        assert not (folder / "scene.glb").exists()  # only with --glb
    assert not (out / "scenes" / BAD).exists()
    error = json.loads((out / "errors" / f"{BAD}.json").read_text())
    assert error["scene"] == str(batch_scenes / BAD) and error["error_type"] == "SceneError"
    assert "color/0.jpg: cannot read image header" in error["error"]

    table = pq.read_table(out / "detections.parquet")
    assert table.column_names == [name for name, _ in TABLE_COLUMNS]
    rows = table.to_pylist()
    assert len(rows) == sum(len(batch_reference[s]) for s in GOOD) > 0
    # one row per detection: a scene with none above the bundle's threshold has no rows
    assert {r["scene_id"] for r in rows} == {s for s in GOOD if len(batch_reference[s])}
    assert {(r["bundle_name"], r["bundle_version"], r["bundle_sha256"]) for r in rows} == {
        (info.name, info.version, info.sha256)}
    first_id = next(s for s in GOOD if len(batch_reference[s]))
    first = [r for r in rows if r["scene_id"] == first_id]
    same_detections([{"label": r["label"], "score": r["score"], "center": [r["x"], r["y"], r["z"]],
                      "size": [r["dx"], r["dy"], r["dz"]], "yaw": r["yaw"]} for r in first],
                    batch_reference[first_id])
    assert [r["detection"] for r in first] == list(range(len(first)))
    assert all(info.classes[r["class_id"]] == r["label"] for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 1 and summary["failures"][0]["scene_id"] == BAD

    # resume: one result gone -> exactly that scene runs again (and the bad one is retried)
    (out / "scenes" / GOOD[1] / "detections.json").unlink()
    rc = sdk.cli.main(["batch", str(batch_scenes), "--out", str(out), "--no-progress"])
    assert rc == 1
    assert "5 scenes: 1 processed, 3 already done, 1 failed" in _summary_line(
        capsys.readouterr().out)
    data = json.loads((out / "scenes" / GOOD[1] / "detections.json").read_text())
    same_detections(data["detections"], batch_reference[GOOD[1]])
    assert pq.read_table(out / "detections.parquet").num_rows == len(rows)


def test_a_result_counts_as_done_only_for_the_same_bundle_and_options(tmp_path):
    info = bundle_info(default_bundle_path())
    task = SceneTask("s", "/nowhere/s")
    from sdk.batch import SceneOutcome

    done = SceneOutcome("s", "/nowhere/s", ok=True, result_json='{"detections": []}\n')
    ResultStore(tmp_path, info, BatchOptions()).write(done)
    assert ResultStore(tmp_path, info, BatchOptions()).is_done(task)
    assert not ResultStore(tmp_path, info, BatchOptions(use_2d_boxes=False)).is_done(task)
    assert not ResultStore(tmp_path, info, BatchOptions(glb=True)).is_done(task)
    other = type(info)(info.name, info.version, "0" * 64, info.classes)
    assert not ResultStore(tmp_path, other, BatchOptions()).is_done(task)


@pytest.mark.parametrize("damage, reason", [
    (lambda s: (s / "pose" / "2.txt").write_text("1 0 0\n0 1\n"), "pose/2.txt: not a"),
    (lambda s: (s / "intrinsic" / "intrinsic_color.txt").unlink(),
     "intrinsic_color.txt: missing"),
    (lambda s: shutil.rmtree(s / "color"), "no colour frames"),
])
def test_each_kind_of_bad_scene_becomes_an_error_naming_the_file(batch_scenes, tmp_path, damage,
                                                                 reason):
    scene = shutil.copytree(batch_scenes / "scene_00", tmp_path / "bad")
    damage(scene)
    engine = local_engine(default_bundle_path(), BatchOptions())
    (outcome,) = list(engine([SceneTask("bad", str(scene))]))
    assert not outcome.ok and outcome.error_type == "SceneError"
    assert reason in outcome.error


def test_a_scene_no_worker_answers_for_gets_an_error_record(tmp_path):
    store = ResultStore(tmp_path, bundle_info(default_bundle_path()), BatchOptions())
    tasks = [SceneTask("a", "/nowhere/a"), SceneTask("b", "/nowhere/b")]
    summary = run_batch(tasks, store, lambda todo: iter(()), progress=False)
    assert (summary.processed, summary.failed, summary.exit_code) == (0, 2, 2)
    error = json.loads((tmp_path / "errors" / "a.json").read_text())
    assert error["error_type"] == "LostScene" and "worker process died" in error["error"]


@pytest.mark.slow
def test_process_pool_gives_the_same_detections_and_writes_glb(batch_scenes, batch_reference,
                                                               same_detections, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    store = ResultStore(tmp_path, bundle_info(default_bundle_path()), BatchOptions(glb=True))
    tasks = [t for t in list_scenes(batch_scenes) if t.scene_id in GOOD[:3]]
    engine = local_engine(default_bundle_path(), store.options, workers=2, threads=1)
    summary = run_batch(tasks, store, engine, progress=False)
    assert (summary.processed, summary.failed) == (3, 0)
    for t in tasks:
        folder = tmp_path / "scenes" / t.scene_id
        data = json.loads((folder / "detections.json").read_text())
        same_detections(data["detections"], batch_reference[t.scene_id])
        glb = trimesh.load(folder / "scene.glb")
        assert len(glb.geometry) == 1 + len(data["detections"])  # points + one box each


def test_local_batch_with_a_detector2d_records_each_scenes_box_source(
        scene_without_boxes2d, chair_detector2d, tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    from synth.generate import generate_scene

    scenes = tmp_path / "scenes"
    shutil.copytree(scene_without_boxes2d, scenes / "a_no_boxes")
    generate_scene(8, frames=4, size=(160, 120)).write(scenes / "b_boxes", "b_boxes")
    out = tmp_path / "out"
    flags = ["--detector2d", str(chair_detector2d.path), "--detector2d-threshold", "0.5"]
    rc = sdk.cli.main(["batch", str(scenes), "--out", str(out), "--no-progress", *flags])
    line = _summary_line(capsys.readouterr().out)
    assert rc == 0 and "2 processed" in line and "2D boxes: given 1, user 1;" in line
    expected = {"a_no_boxes": "user", "b_boxes": "given"}
    for scene_id, source in expected.items():
        folder = out / "scenes" / scene_id
        data = json.loads((folder / "detections.json").read_text())
        assert data["box_source"] == source
        assert ("boxes2d" in data) == (source == "user")
        record = json.loads((folder / "batch.json").read_text())
        assert record["box_source"] == source
        assert record["options"]["detector2d"] == {
            "detector": str(chair_detector2d.path.resolve()), "classes": None, "threshold": 0.5}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["box_sources"] == {"given": 1, "user": 1}
    rows = pq.read_table(out / "detections.parquet").to_pylist()
    assert all(r["box_source"] == expected[r["scene_id"]] for r in rows)

    # another 2D detector is another job: nothing counts as done, the scene without boxes
    # is scattered whole
    rc = sdk.cli.main(["batch", str(scenes), "--out", str(out), "--no-progress",
                       "--detector2d", "none"])
    assert rc == 0 and "2D boxes: given 1, none 1;" in _summary_line(capsys.readouterr().out)
    data = json.loads((out / "scenes" / "a_no_boxes" / "detections.json").read_text())
    assert data["box_source"] == "none"


@pytest.mark.parametrize("argv, says", [
    (["--detector2d", "/nowhere/d.onnx"], "--detector2d /nowhere/d.onnx: no such file"),
    (["--detector2d-classes", "coco"], "--detector2d-classes configures a 2D detector"),
    (["--detector2d", "{not_onnx}"], "--detector2d: detector2d model"),
])
def test_batch_refuses_bad_detector2d_flags_before_any_scene_runs(tmp_path, capsys, argv, says):
    not_onnx = tmp_path / "d.onnx"
    not_onnx.write_text("not a model")
    argv = [a.replace("{not_onnx}", str(not_onnx)) for a in argv]
    (tmp_path / "scenes" / "s").mkdir(parents=True)
    rc = sdk.cli.main(["batch", str(tmp_path / "scenes"), "--out", str(tmp_path / "out"),
                       "--no-progress", *argv])
    assert rc == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "out" / "errors").exists()
