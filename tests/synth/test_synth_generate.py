"""Scenes and datasets: deterministic by seed, and consistent once written and read back."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import trimesh

from runtime.scene import CLASSES, read_scene
from synth import cli
from synth.generate import (
    extend_dataset,
    generate_dataset,
    generate_scene,
    scene_layout,
    scene_seed,
)
from synth.render import visible_boxes


def _arrays(scene):
    return (
        np.stack([f.image for f in scene.frames]),
        np.stack([f.depth for f in scene.frames]),
        scene.poses,
        scene.boxes,
        scene.scene_points,
        scene.instance_masks,
    )


def test_same_seed_gives_identical_arrays(small_scene):
    again = generate_scene(7, frames=8, size=(160, 120), scene_points=20_000)
    for a, b in zip(_arrays(small_scene), _arrays(again)):
        np.testing.assert_array_equal(a, b)
    assert [f.boxes2d for f in small_scene.frames] == [f.boxes2d for f in again.frames]
    assert small_scene.annotations == again.annotations
    np.testing.assert_array_equal(small_scene.frames[0].K, again.frames[0].K)


def test_different_seeds_give_different_scenes(small_scenes):
    sizes = {s.room.size for s in small_scenes}
    assert len(sizes) == len(small_scenes)
    assert not np.array_equal(small_scenes[0].frames[0].image, small_scenes[1].frames[0].image)


def test_layout_does_not_depend_on_image_size_or_frames():
    a = generate_scene(11, frames=2, size=(64, 48), scene_points=10)
    b = generate_scene(11, frames=5, size=(96, 72), scene_points=10)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.poses[0], b.poses[0])
    np.testing.assert_array_equal(a.boxes, np.array([o.box for o in scene_layout(11).objects]))
    np.testing.assert_allclose(a.frames[0].K[0, 0] / 64, b.frames[0].K[0, 0] / 96)


def test_scene_seed_separates_splits_and_indices():
    seeds = {scene_seed(0, split, i) for split in ("train", "val") for i in range(100)}
    assert len(seeds) == 200 and all(0 <= s < 2**63 for s in seeds)
    # pinned: a dataset is regenerated and extended from the seed in its splits.json, so the
    # same (seed, split, index) must give the same scene in every process and every version
    assert scene_seed(0, "train", 3) == 5418397405620618563
    assert scene_seed(0, "val", 0) == 2918264622725855778
    assert scene_seed(1, "train", 3) == 2337072513691244622
    with pytest.raises(ValueError, match="split"):
        scene_seed(0, "test", 0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"frames": 0}, "frames"),
        ({"size": (8, 8)}, "size"),
        ({"scene_points": -1}, "scene_points"),
    ],
)
def test_generate_scene_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        generate_scene(0, **kwargs)


def test_written_scene_reads_back_and_depth_boxes_poses_agree(small_scene, tmp_path):
    """Back-project each frame's depth inside each 2D box: most points fall in that object's
    3D box. This holds poses, intrinsics, depth, 2D boxes and 3D boxes to one another."""
    root = small_scene.write(tmp_path / "synth_000007", "synth_000007")
    scene = read_scene(root)
    assert scene.scene_id == "synth_000007"
    assert len(scene.frames) == len(small_scene.frames)
    objects = {o.id: o for o in scene.objects}
    assert len(objects) == len(small_scene.objects)
    for a, b in zip(scene.objects, small_scene.annotations):
        assert a.id == b.id and a.label == b.label
        np.testing.assert_allclose(a.box, b.box, atol=1e-6)

    fractions = []
    for frame, mask in zip(scene.frames, small_scene.instance_masks):
        depth = frame.depth_m()  # from the uint16 PNG, millimetres
        assert depth is not None and depth.shape == (120, 160)
        K = frame.depth_intrinsics(depth.shape)
        R, t = frame.pose[:3, :3], frame.pose[:3, 3]
        ids, _, _ = visible_boxes(mask, min_pixels=96)  # which object each 2D box is
        assert len(ids) == len(frame.boxes2d or ())
        for oid, b in zip(ids, frame.boxes2d or ()):
            o = objects[int(oid)]
            assert o.label == b.label
            x0, y0, x1, y1 = (int(round(v)) for v in b.bbox)
            v, u = np.mgrid[y0:y1, x0:x1]
            z = depth[y0:y1, x0:x1]
            ok = z > 0
            cam = np.stack(
                [
                    (u[ok] + 0.5 - K[0, 2]) / K[0, 0] * z[ok],
                    (v[ok] + 0.5 - K[1, 2]) / K[1, 1] * z[ok],
                    z[ok],
                ],
                axis=1,
            )
            world = cam @ R.T + t  # (n, 3) world frame
            x, y, zc, dx, dy, dz, yaw = o.box
            d = world - np.array([x, y, zc])
            c, s = np.cos(yaw), np.sin(yaw)
            lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
            half = np.array([dx, dy, dz]) / 2 + 0.05
            inside = (
                (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & (np.abs(d[:, 2]) <= half[2])
            )
            fractions.append(float(inside.mean()))
            # and the object's own pixels land inside it, exactly (up to the mm depth step)
            own = (mask[y0:y1, x0:x1] == oid)[ok]
            assert inside[own].mean() > 0.99
    assert len(fractions) >= 8
    assert np.median(fractions) >= 0.6, fractions
    assert np.mean(np.array(fractions) > 0.3) > 0.8, fractions

    # meshes and surface points round-trip too
    assert set(scene.mesh_paths) == set(objects)
    for oid, path in scene.mesh_paths.items():
        mesh = trimesh.load(path, process=False)
        x, y, z, dx, dy, dz, yaw = objects[oid].box
        d = np.asarray(mesh.vertices) - np.array([x, y, z])
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        np.testing.assert_allclose(np.abs(local).max(axis=0), [dx / 2, dy / 2, dz / 2], atol=1e-5)
    pts = scene.scene_points()
    assert pts is not None and pts.shape == (20_000, 3)
    Lx, Ly, H = small_scene.room.size
    assert pts.min() >= -1e-4 and (pts.max(axis=0) <= np.array([Lx, Ly, H]) + 1e-4).all()


def test_scene_points_cover_objects_and_room(small_scene):
    pts = small_scene.scene_points.astype(np.float64)
    Lx, Ly, H = small_scene.room.size
    on_shell = (
        np.minimum.reduce(
            [pts[:, 0], Lx - pts[:, 0], pts[:, 1], Ly - pts[:, 1], pts[:, 2], H - pts[:, 2]]
        )
        < 1e-4
    )
    assert 0.3 < on_shell.mean() < 0.98
    in_boxes = np.zeros(len(pts), dtype=bool)
    for o in small_scene.objects:
        x, y, z, dx, dy, dz, yaw = o.box
        d = pts - np.array([x, y, z])
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        in_boxes |= (
            (np.abs(lx) <= dx / 2 + 1e-4)
            & (np.abs(ly) <= dy / 2 + 1e-4)
            & (np.abs(d[:, 2]) <= dz / 2 + 1e-4)
        )
    assert in_boxes.mean() > 0.02


def test_generate_dataset_writes_splits_deterministically(tmp_path):
    kw = dict(scenes=3, seed=5, frames=2, size=(64, 48), val_fraction=0.34, progress=False)
    one = generate_dataset(tmp_path / "a", workers=1, **kw)
    two = generate_dataset(tmp_path / "b", workers=2, **kw)
    assert one.train == two.train == ("synth_000000", "synth_000001")
    assert one.val == two.val == ("synth_000002",)
    assert one.scenes == 3 and one.scenes_per_minute > 0
    assert set(one.objects_per_class) == set(CLASSES)
    assert one.objects_per_class == two.objects_per_class
    splits = json.loads((tmp_path / "a" / "splits.json").read_text())
    assert splits["train"] == list(one.train) and splits["val"] == list(one.val)
    for split, ids in (("train", one.train), ("val", one.val)):
        for sid in ids:
            a, b = tmp_path / "a" / split / sid, tmp_path / "b" / split / sid
            assert (a / "annotation.json").read_text() == (b / "annotation.json").read_text()
            assert (a / "pose" / "1.txt").read_text() == (b / "pose" / "1.txt").read_text()
            assert (a / "depth" / "0.png").read_bytes() == (b / "depth" / "0.png").read_bytes()
            scene = read_scene(a)
            assert scene.scene_id == sid and len(scene.frames) == 2
    # rerunning into the same folder replaces the scenes, it does not mix old frames in
    generate_dataset(tmp_path / "a", workers=1, **{**kw, "frames": 1})
    assert sorted(
        p.name for p in (tmp_path / "a" / "train" / "synth_000000" / "pose").iterdir()
    ) == ["0.txt"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scenes": 0}, "scenes"),
        ({"val_fraction": 1.0}, "val_fraction"),
        ({"workers": 0}, "workers"),
        ({"size": (320,)}, "size"),
    ],
)
def test_generate_dataset_rejects_bad_arguments(tmp_path, kwargs, match):
    args = dict(out=tmp_path, scenes=1, seed=0, progress=False)
    with pytest.raises(ValueError, match=match):
        generate_dataset(**{**args, **kwargs})


def test_cli_registers_synth_and_runs(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="scatterdet")
    sub = parser.add_subparsers(dest="command")
    cli.add_parser(sub)
    args = parser.parse_args(
        [
            "synth",
            "--out",
            str(tmp_path / "ds"),
            "--scenes",
            "2",
            "--seed",
            "3",
            "--frames",
            "2",
            "--size",
            "64x48",
            "--workers",
            "1",
            "--val-fraction",
            "0.5",
            "--no-progress",
        ]
    )
    assert args.size == (64, 48) and args.val_fraction == 0.5
    assert args.run(args) == 0
    assert "wrote 2 scenes (1 train, 1 val)" in capsys.readouterr().out
    assert (tmp_path / "ds" / "train" / "synth_000000" / "annotation.json").exists()
    assert (tmp_path / "ds" / "val" / "synth_000001" / "color" / "1.jpg").exists()


@pytest.mark.parametrize("argv", [["--size", "320"], ["--scenes", "0"], ["--val-fraction", "2"]])
def test_cli_rejects_bad_options(argv, tmp_path, capsys):
    parser = cli.configure_parser(argparse.ArgumentParser(prog="synth"))
    base = ["--out", str(tmp_path), "--scenes", "1", "--seed", "0"]
    with pytest.raises(SystemExit):
        parser.parse_args(base + argv)
    assert "error" in capsys.readouterr().err


def test_extend_dataset_adds_the_train_scenes_a_larger_dataset_would_have(tmp_path):
    kw = dict(seed=4, frames=2, size=(64, 48), progress=False, workers=1)
    generate_dataset(tmp_path / "big", scenes=4, val_fraction=0.0, **kw)
    generate_dataset(tmp_path / "small", scenes=3, val_fraction=0.34, **kw)
    # small: train 0-1, val synth_000002; extending adds train scenes 2 and 3 of seed 4
    added = extend_dataset(tmp_path / "small", 2, workers=2, progress=False)
    assert added.train == ("synth_000003", "synth_000004") and added.val == ()
    splits = json.loads((tmp_path / "small" / "splits.json").read_text())
    assert splits["train"] == ["synth_000000", "synth_000001", "synth_000003", "synth_000004"]
    assert splits["val"] == ["synth_000002"]
    assert (splits["seed"], splits["frames"], splits["size"]) == (4, 2, [64, 48])
    for new, same in (("synth_000003", "synth_000002"), ("synth_000004", "synth_000003")):
        a, b = tmp_path / "small" / "train" / new, tmp_path / "big" / "train" / same
        assert (a / "depth" / "1.png").read_bytes() == (b / "depth" / "1.png").read_bytes()
        assert (a / "pose" / "0.txt").read_text() == (b / "pose" / "0.txt").read_text()
        assert read_scene(a).scene_id == new
    # the val scene is untouched
    assert read_scene(tmp_path / "small" / "val" / "synth_000002").scene_id == "synth_000002"


def test_extend_dataset_refuses_what_it_cannot_extend(tmp_path):
    with pytest.raises(ValueError, match="splits.json: no such file"):
        extend_dataset(tmp_path, 1, progress=False)
    (tmp_path / "splits.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        extend_dataset(tmp_path, 1, progress=False)
    (tmp_path / "splits.json").write_text(json.dumps({"generator": "other"}))
    with pytest.raises(ValueError, match="'generator'"):
        extend_dataset(tmp_path, 1, progress=False)
    good = {"generator": "synth", "seed": 0, "frames": 2, "size": [64, 48],
            "train": [], "val": []}
    (tmp_path / "splits.json").write_text(json.dumps({**good, "frames": "2"}))
    with pytest.raises(ValueError, match="'frames' must be an integer"):
        extend_dataset(tmp_path, 1, progress=False)
    (tmp_path / "splits.json").write_text(json.dumps({**good, "train": "synth_000000"}))
    with pytest.raises(ValueError, match="'train' must be a list"):
        extend_dataset(tmp_path, 1, progress=False)
    (tmp_path / "splits.json").write_text(json.dumps(good))
    with pytest.raises(ValueError, match="scenes must be at least 1"):
        extend_dataset(tmp_path, 0, progress=False)


def test_cli_extend_and_its_conflicting_options(tmp_path, capsys):
    parser = cli.configure_parser(argparse.ArgumentParser(prog="synth"))
    out = str(tmp_path / "ds")
    base = ["--out", out, "--workers", "1", "--no-progress"]
    args = parser.parse_args(base + ["--scenes", "1", "--seed", "2", "--frames", "1",
                                     "--size", "64x48", "--val-fraction", "0"])
    assert args.run(args) == 0
    args = parser.parse_args(base + ["--scenes", "1", "--extend"])
    assert args.run(args) == 0
    assert "wrote 1 scenes (1 train, 0 val)" in capsys.readouterr().out
    assert json.loads((tmp_path / "ds" / "splits.json").read_text())["train"] == [
        "synth_000000", "synth_000001"]
    args = parser.parse_args(base + ["--scenes", "1", "--extend", "--seed", "2"])
    with pytest.raises(ValueError, match="drop --seed"):
        args.run(args)
    args = parser.parse_args(base + ["--scenes", "1"])
    with pytest.raises(ValueError, match="--seed is required"):
        args.run(args)
