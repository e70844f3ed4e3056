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


def test_an_out_folder_inside_the_input_folder_is_not_taken_for_a_scene(batch_scenes, tmp_path,
                                                                        monkeypatch, capsys):
    scans = tmp_path / "scans"
    for scene_id in GOOD[:2]:
        shutil.copytree(batch_scenes / scene_id, scans / scene_id)
    monkeypatch.chdir(scans)  # --out given relative to the working folder, inside INPUT
    for run in range(2):
        rc = sdk.cli.main(["batch", str(scans), "--out", "results", "--no-progress"])
        line = _summary_line(capsys.readouterr().out)
        assert rc == 0
        assert ("2 scenes: 2 processed, 0 already done, 0 failed" if run == 0
                else "2 scenes: 0 processed, 2 already done, 0 failed") in line
    assert sorted(p.name for p in (scans / "results" / "scenes").iterdir()) == GOOD[:2]
    assert not (scans / "results" / "errors").exists()
    # nor through a link to it
    (tmp_path / "link").symlink_to(scans / "results")
    info = bundle_info(default_bundle_path())
    store = ResultStore(tmp_path / "link", info, BatchOptions())
    assert [t.scene_id for t in list_scenes(scans, exclude=store.out)] == GOOD[:2]


def _outcome(scene_id, ok=True, labels=("chair",), error=""):
    from sdk.batch import SceneOutcome

    detections = [{"label": label, "score": 0.5, "center": [0.0, 1.0, 0.5],
                   "size": [0.5, 0.5, 0.8], "yaw": 0.1} for label in labels]
    text = json.dumps({"detections": detections, "box_source": "given"}) + "\n"
    return SceneOutcome(scene_id, f"/scans/{scene_id}", ok=ok, result_json=text if ok else "",
                        glb=b"glTF" if ok else b"", detections=len(detections) if ok else 0,
                        box_source="given" if ok else "", error=error,
                        error_type="" if ok else "SceneError")


def _tasks(*ids):
    return [SceneTask(i, f"/scans/{i}") for i in ids]


def test_a_failed_rewrite_removes_the_earlier_result_of_the_scene(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    info = bundle_info(default_bundle_path())
    earlier = ResultStore(tmp_path, info, BatchOptions(glb=True))
    run_batch(_tasks("a", "b"), earlier, lambda todo: iter([_outcome("a"), _outcome("b")]),
              progress=False)
    assert (tmp_path / "scenes" / "a" / "scene.glb").is_file()
    assert pq.read_table(tmp_path / "detections.parquet").num_rows == 2

    # other options: a job of its own; "a" fails this time, "b" is rewritten
    store = ResultStore(tmp_path, info, BatchOptions())
    summary = run_batch(_tasks("a", "b"), store, lambda todo: iter(
        [_outcome("a", ok=False, error="color/0.jpg: cannot decode"),
         _outcome("b", labels=("sofa", "bed"))]), progress=False)
    assert (summary.processed, summary.skipped, summary.failed) == (1, 0, 1)
    # no result of another job is left beside the error record, nor counted in the table
    assert not (tmp_path / "scenes" / "a").exists()
    error = json.loads((tmp_path / "errors" / "a.json").read_text())
    assert error["error"] == "color/0.jpg: cannot decode" and error["options"]["glb"] is False
    rows = pq.read_table(tmp_path / "detections.parquet").to_pylist()
    assert sorted((r["scene_id"], r["label"]) for r in rows) == [("b", "bed"), ("b", "sofa")]
    assert not (tmp_path / "scenes" / "b" / "scene.glb").exists()  # only with --glb
    assert not earlier.is_done(_tasks("a")[0]) and not earlier.is_done(_tasks("b")[0])
    # the earlier job's options again: both run again, the error record goes
    summary = run_batch(_tasks("a", "b"), earlier, lambda todo: iter(
        [_outcome(t.scene_id) for t in todo]), progress=False)
    assert (summary.processed, summary.skipped, summary.failed) == (2, 0, 0)
    assert not (tmp_path / "errors" / "a.json").exists()


def test_a_write_that_fails_midway_leaves_the_scene_not_done_and_whole(tmp_path, monkeypatch):
    import sdk.batch_store

    store = ResultStore(tmp_path, bundle_info(default_bundle_path()), BatchOptions(glb=True))
    run_batch(_tasks("a"), store, lambda todo: iter([_outcome("a")]), progress=False)
    write = sdk.batch_store._write_atomic

    def full_disk(path, data):
        if path.name == "scene.glb":
            raise OSError(28, "No space left on device")
        write(path, data)

    monkeypatch.setattr(sdk.batch_store, "_write_atomic", full_disk)
    rewrite = ResultStore(tmp_path, store.bundle, BatchOptions(glb=True, max_frames=4))
    with pytest.raises(OSError, match="No space left"):
        run_batch(_tasks("a"), rewrite, lambda todo: iter([_outcome("a", labels=("bed",))]),
                  progress=False)
    folder = tmp_path / "scenes" / "a"
    assert not (folder / "batch.json").exists()  # neither job's result counts
    assert not store.is_done(_tasks("a")[0]) and not rewrite.is_done(_tasks("a")[0])
    assert json.loads((folder / "detections.json").read_text())["detections"][0]["label"] == "bed"
    monkeypatch.setattr(sdk.batch_store, "_write_atomic", write)
    summary = run_batch(_tasks("a"), rewrite, lambda todo: iter([_outcome("a", labels=("bed",))]),
                        progress=False)
    assert summary.processed == 1 and rewrite.is_done(_tasks("a")[0])
    assert sorted(p.name for p in folder.iterdir()) == ["batch.json", "detections.json",
                                                         "scene.glb"]


def test_a_retried_task_answered_twice_is_written_and_counted_once(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    store = ResultStore(tmp_path, bundle_info(default_bundle_path()), BatchOptions())
    answers = [_outcome("a", labels=("chair",)), _outcome("b", ok=False, error="bad pose"),
               _outcome("a", labels=("sofa", "bed")),  # a retry of "a" that ran again
               _outcome("b", ok=False, error="bad pose"), _outcome("c")]
    summary = run_batch(_tasks("a", "b", "c"), store, lambda todo: iter(answers),
                        progress=False)
    assert (summary.scenes, summary.processed, summary.failed) == (3, 2, 1)
    assert summary.failures == (("b", "bad pose"),) and summary.exit_code == 1
    assert summary.box_sources == {"given": 2}
    data = json.loads((tmp_path / "scenes" / "a" / "detections.json").read_text())
    assert [d["label"] for d in data["detections"]] == ["chair"]  # the first answer stands
    rows = pq.read_table(tmp_path / "detections.parquet").to_pylist()
    assert sorted((r["scene_id"], r["label"]) for r in rows) == [("a", "chair"), ("c", "chair")]


def test_a_run_removes_the_temporary_files_a_killed_run_left(tmp_path):
    store = ResultStore(tmp_path, bundle_info(default_bundle_path()), BatchOptions())
    run_batch(_tasks("a", "b"), store, lambda todo: iter([_outcome("a")]), progress=False)
    left = [tmp_path / ".detections.parquet.4242.tmp", tmp_path / "errors" / ".b.json.17.tmp",
            tmp_path / "scenes" / "b" / ".detections.json.17.tmp"]
    kept = [tmp_path / "notes.tmp", tmp_path / "scenes" / "a" / ".batch.json.99.tmp"]
    for path in left + kept:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text('{"trunc')
    summary = run_batch(_tasks("a", "b"), store, lambda todo: iter([_outcome("b")]),
                        progress=False)
    assert (summary.processed, summary.skipped) == (1, 1)
    assert not any(p.exists() for p in left)
    assert all(p.exists() for p in kept)  # not ours, or in a scene that is done
