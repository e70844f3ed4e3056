"""Broad scenes: deterministic by seed, in the contract, clutter never annotated, and the
style carried through datasets, --extend and the CLI."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import trimesh

from runtime.scene import CLASSES, read_scene
from synth import cli
from synth.assemble import STYLES, min_visible_pixels
from synth.broad.scene import broad_layout
from synth.generate import extend_dataset, generate_dataset, generate_scene, scene_seed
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


def test_same_seed_gives_identical_broad_scenes(broad_scene):
    again = generate_scene(3, frames=8, size=(160, 120), scene_points=20_000, style="broad")
    for a, b in zip(_arrays(broad_scene), _arrays(again)):
        np.testing.assert_array_equal(a, b)
    assert [f.boxes2d for f in broad_scene.frames] == [f.boxes2d for f in again.frames]
    assert broad_scene.annotations == again.annotations
    assert [c.shape.variant for c in broad_scene.clutter] == [
        c.shape.variant for c in again.clutter
    ]


def test_broad_seeds_differ_from_each_other_and_from_classic(broad_scene):
    other = generate_scene(4, frames=2, size=(160, 120), scene_points=10, style="broad")
    classic = generate_scene(3, frames=2, size=(160, 120), scene_points=10)
    assert not np.array_equal(broad_scene.frames[0].image, other.frames[0].image)
    assert not np.array_equal(broad_scene.frames[0].image, classic.frames[0].image)
    assert broad_scene.room.size != classic.room.size


def test_broad_layout_does_not_depend_on_image_size_or_frames():
    a = generate_scene(11, frames=2, size=(64, 48), scene_points=10, style="broad")
    b = generate_scene(11, frames=5, size=(96, 72), scene_points=10, style="broad")
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.poses[0], b.poses[0])
    np.testing.assert_array_equal(a.boxes, np.array([o.box for o in broad_layout(11).objects]))
    np.testing.assert_allclose(a.frames[0].K[0, 0] / 64, b.frames[0].K[0, 0] / 96)


def test_unknown_style_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="style must be one of classic, broad"):
        generate_scene(0, frames=1, size=(32, 24), style="fancy")
    with pytest.raises(ValueError, match="style"):
        generate_dataset(tmp_path, scenes=1, seed=0, style="fancy", progress=False)


def test_clutter_is_rendered_and_in_depth_but_never_annotated(broad_scene):
    ids = {o.id for o in broad_scene.objects}
    annotated = {a.id for a in broad_scene.annotations}
    assert annotated and annotated <= ids and min(ids) >= 1
    assert {a.label for a in broad_scene.annotations} <= set(CLASSES)
    assert broad_scene.clutter and all(c.id <= -2 for c in broad_scene.clutter)
    assert all(c.label == "clutter" for c in broad_scene.clutter)
    assert set(broad_scene.meshes()) == annotated, "clutter and unseen objects get no mesh"
    labels = {o.id: o.label for o in broad_scene.objects}
    clutter_pixels = 0
    for f, mask in zip(broad_scene.frames, broad_scene.instance_masks):
        seen = mask <= -2
        clutter_pixels += int(seen.sum())
        assert (f.depth[seen] > 0.05).all(), "clutter has depth"
        # the boxes are exactly those of the visible objects of the classes: clutter adds
        # none, and a box is the extent of the object's own (unoccluded) pixels
        obj_ids, boxes, _ = visible_boxes(mask, min_pixels=96)
        assert [b.label for b in f.boxes2d] == [labels[int(k)] for k in obj_ids]
        np.testing.assert_allclose(np.array([b.bbox for b in f.boxes2d]).reshape(-1, 4), boxes)
    assert clutter_pixels > 0, "clutter is seen"


def test_written_broad_scene_reads_back_with_consistent_depth_and_boxes(broad_scene, tmp_path):
    root = broad_scene.write(tmp_path / "synth_000003", "synth_000003")
    scene = read_scene(root)
    assert len(scene.frames) == len(broad_scene.frames)
    assert [o.label for o in scene.objects] == [o.label for o in broad_scene.annotations]
    objects = {o.id: o for o in scene.objects}
    n_checked = 0
    for frame, mask in zip(scene.frames, broad_scene.instance_masks):
        depth = frame.depth_m()
        assert depth is not None and depth.shape == (120, 160)
        K, R, t = frame.K, frame.pose[:3, :3], frame.pose[:3, 3]
        ids, _, _ = visible_boxes(mask, min_pixels=96)
        assert len(ids) == len(frame.boxes2d or ())
        for oid in ids:
            v, u = np.nonzero(mask == oid)
            z = depth[v, u]
            cam = np.stack(
                [(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], axis=1
            )
            d = cam @ R.T + t - objects[int(oid)].center
            x, y, zc, dx, dy, dz, yaw = objects[int(oid)].box
            c, s = np.cos(yaw), np.sin(yaw)
            local = np.abs(
                np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            )
            inside = (local <= np.array([dx, dy, dz]) / 2 + 0.01).all(axis=1)
            assert inside.mean() > 0.99, "an object's own pixels back-project into its box"
            n_checked += 1
    assert n_checked >= 8
    for oid, path in scene.mesh_paths.items():  # the box is the mesh's tight box
        mesh = trimesh.load(path, process=False)
        x, y, z, dx, dy, dz, yaw = objects[oid].box
        d = np.asarray(mesh.vertices) - np.array([x, y, z])
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        np.testing.assert_allclose(np.abs(local).max(axis=0), [dx / 2, dy / 2, dz / 2], atol=1e-5)


def test_broad_images_are_exposed_textured_and_noisy(broad_scene):
    imgs = np.stack([f.image for f in broad_scene.frames]).astype(np.float64)
    assert imgs.shape[1:] == (120, 160, 3)
    assert 40 < imgs.mean() < 215, "auto-exposure keeps frames neither black nor white"
    assert imgs.std() > 15
    assert np.median(np.abs(np.diff(imgs, axis=2))) > 0.5, "sensor noise and texture"


def test_broad_dataset_records_its_style_and_extend_keeps_it(tmp_path):
    kw = dict(seed=4, frames=2, size=(64, 48), progress=False, workers=1, style="broad")
    summary = generate_dataset(tmp_path / "big", scenes=3, val_fraction=0.0, **kw)
    assert summary.style == "broad"
    generate_dataset(tmp_path / "small", scenes=2, val_fraction=0.0, **kw)
    assert json.loads((tmp_path / "small" / "splits.json").read_text())["style"] == "broad"
    added = extend_dataset(tmp_path / "small", 1, progress=False, workers=1)
    assert added.style == "broad" and added.train == ("synth_000002",)
    a, b = (
        tmp_path / "small" / "train" / "synth_000002",
        tmp_path / "big" / "train" / "synth_000002",
    )
    assert (a / "depth" / "1.png").read_bytes() == (b / "depth" / "1.png").read_bytes()
    assert (a / "annotation.json").read_text() == (b / "annotation.json").read_text()
    assert json.loads((tmp_path / "small" / "splits.json").read_text())["style"] == "broad"


def test_extend_treats_a_dataset_without_style_as_classic_and_rejects_unknown(tmp_path):
    generate_dataset(
        tmp_path / "old",
        scenes=1,
        seed=2,
        frames=1,
        size=(64, 48),
        val_fraction=0.0,
        workers=1,
        progress=False,
    )
    meta = json.loads((tmp_path / "old" / "splits.json").read_text())
    assert meta.pop("style") == "classic"
    (tmp_path / "old" / "splits.json").write_text(json.dumps(meta))  # as written before styles
    assert extend_dataset(tmp_path / "old", 1, workers=1, progress=False).style == "classic"
    meta["style"] = "fancy"
    (tmp_path / "old" / "splits.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="'style' must be one of"):
        extend_dataset(tmp_path / "old", 1, workers=1, progress=False)


def test_cli_style_option(tmp_path, capsys):
    assert cli.STYLES == STYLES
    parser = cli.configure_parser(argparse.ArgumentParser(prog="synth"))
    out = str(tmp_path / "ds")
    base = ["--out", out, "--workers", "1", "--no-progress"]
    args = parser.parse_args(
        base
        + [
            "--scenes",
            "1",
            "--seed",
            "1",
            "--frames",
            "1",
            "--size",
            "64x48",
            "--val-fraction",
            "0",
            "--style",
            "broad",
        ]
    )
    assert args.run(args) == 0
    assert "style broad" in capsys.readouterr().out
    assert json.loads((tmp_path / "ds" / "splits.json").read_text())["style"] == "broad"
    args = parser.parse_args(base + ["--scenes", "1", "--extend", "--style", "broad"])
    with pytest.raises(ValueError, match="drop --style"):
        args.run(args)
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--scenes", "1", "--seed", "0", "--style", "fancy"])
    args = parser.parse_args(base + ["--scenes", "1", "--seed", "0"])
    assert args.style is None  # generate_dataset's own default (classic) applies


def test_a_broad_scene_annotates_exactly_the_objects_some_frame_sees():
    # probe 6's first scene (seed 6, scene 0) has a bookshelf that none of its 50 frames shows;
    # a real scan's annotation has only what was scanned, and a detector cannot find the rest
    scene = generate_scene(scene_seed(6, "train", 0), frames=50, size=(160, 120),
                           scene_points=10, style="broad")
    seen = set()
    for mask in scene.instance_masks:
        seen |= {int(k) for k in visible_boxes(mask, min_visible_pixels((160, 120)))[0]}
    placed = {o.id for o in scene.objects}
    assert placed - seen, "the scene keeps an object out of every frame"
    assert {a.id for a in scene.annotations} == seen & placed
    assert set(scene.meshes()) == seen & placed
    boxed = {b.label for f in scene.frames for b in f.boxes2d or ()}
    assert {a.label for a in scene.annotations} == boxed
