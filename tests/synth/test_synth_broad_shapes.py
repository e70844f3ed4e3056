"""The broad grammars: real sizes, valid meshes, boxes that are tight, materials from the
broad bank, and variety within each grammar."""

from __future__ import annotations

import numpy as np
import pytest

from synth.broad import clutter as cl
from synth.broad.materials import redress
from synth.broad.shapes import BROAD_GRAMMARS, grammar, make_broad_shape
from synth.broad.textures import TEXTURE_FAMILIES
from synth.layout import PlacedObject
from synth.shapes import CLASSES, make_shape

# Plausible real-world extents (metres) of each class in the broad style: (min, max) over
# dx, dy, dz, after the per-axis stretch.
SIZE_RANGES = {
    "chair": ((0.35, 0.95), (0.35, 1.0), (0.65, 1.45)),
    "table": ((0.28, 2.2), (0.38, 2.2), (0.35, 0.95)),
    "monitor": ((0.1, 0.5), (0.25, 0.95), (0.28, 0.8)),
    "sofa": ((0.7, 2.0), (1.25, 3.35), (0.6, 1.0)),
    "bed": ((1.75, 2.6), (0.8, 3.2), (0.4, 2.3)),
    "trashbin": ((0.18, 0.5), (0.18, 1.0), (0.24, 0.97)),
    "bathtub": ((0.6, 1.25), (1.0, 2.0), (0.42, 0.9)),
    "bookshelf": ((0.22, 0.65), (0.3, 1.8), (0.6, 2.3)),
    "cabinet": ((0.3, 0.75), (0.28, 2.2), (0.4, 2.1)),
}


def test_every_class_has_several_broad_grammars():
    assert tuple(BROAD_GRAMMARS) == CLASSES
    for label, builders in BROAD_GRAMMARS.items():
        assert len(builders) >= 3, label


@pytest.mark.parametrize("label", CLASSES)
def test_broad_grammars_give_valid_meshes_at_real_sizes(label):
    rng = np.random.default_rng(7)
    for build in BROAD_GRAMMARS[label]:
        shapes = [build(rng) for _ in range(25)]
        for s in shapes:
            assert s.label == label and grammar(s) == shapes[0].variant.split("/")[0]
            lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
            np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-9)
            assert abs(lo[2]) < 1e-9
            assert s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
            assert 0 <= s.face_material.min() and s.face_material.max() < len(s.materials)
            tri = s.vertices[s.faces]
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            assert area.min() > 1e-8, (build.__name__, "degenerate triangle")
            assert all(0 <= m.texture < len(TEXTURE_FAMILIES) for m in s.materials)
        ext = np.array([s.extents for s in shapes])
        for axis, (a, b) in enumerate(SIZE_RANGES[label]):
            assert a <= ext[:, axis].min() and ext[:, axis].max() <= b, (
                build.__name__,
                axis,
                ext[:, axis],
            )
        assert (ext.std(axis=0) > 0.003).any(), build.__name__


@pytest.mark.parametrize("label", CLASSES)
def test_broad_box_is_the_tight_box_of_the_world_mesh(label):
    rng = np.random.default_rng(11)
    for i in range(12):
        shape = make_broad_shape(label, rng)
        pos = np.array([rng.uniform(0, 6), rng.uniform(0, 6), 0.0])
        obj = PlacedObject(i + 1, shape, pos, float(rng.uniform(-np.pi, np.pi)))
        x, y, z, dx, dy, dz, yaw = obj.box
        d = obj.world_mesh().vertices - np.array([x, y, z])
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        np.testing.assert_allclose(local.max(axis=0), [dx / 2, dy / 2, dz / 2], atol=1e-6)
        np.testing.assert_allclose(local.min(axis=0), [-dx / 2, -dy / 2, -dz / 2], atol=1e-6)


def test_make_broad_shape_mixes_broad_and_redressed_classic_grammars():
    rng = np.random.default_rng(0)
    chairs = [make_broad_shape("chair", rng) for _ in range(150)]
    names = {grammar(s) for s in chairs}
    assert {"cantilever", "armchair", "folding", "shell", "task", "counter"} <= names
    assert names & {"four_legs", "pedestal", "sled"}, "classic families too"
    with pytest.raises(ValueError, match="unknown class 'lamp'"):
        make_broad_shape("lamp", rng)


def test_redress_moves_a_classic_shape_onto_the_broad_bank_keeping_shared_slots():
    rng = np.random.default_rng(2)
    for label in CLASSES:
        shape = make_shape(label, rng)
        new = redress(shape, rng)
        np.testing.assert_array_equal(new.vertices, shape.vertices)
        assert len(new.materials) == len(shape.materials)
        for i, a in enumerate(shape.materials):
            for j, b in enumerate(shape.materials):
                if a is b:
                    assert new.materials[i] is new.materials[j]
            if a.color == a.color2:  # untextured colours (a mattress, a bin liner) stay
                assert new.materials[i].color == a.color


def test_clutter_builders_keep_the_shape_conventions_and_wall_depth():
    rng = np.random.default_rng(4)
    shapes = [f(rng) for f, _ in cl.FLOOR_CLUTTER for _ in range(5)]
    shapes += [cl.wall_piece(rng, office=True) for _ in range(30)]
    shapes += [
        cl.rug(rng, 3.0),
        cl.top_item(rng),
        cl.pendant(rng, 0.6),
        cl.curtains(rng, 1.5, 2.3),
        cl.radiator(rng, 1.0, 0.6),
        cl.door_leaf(rng, 0.85, 2.05, 0.04),
        cl.column(rng, 2.6),
    ]
    for c in shapes:
        s = c.shape
        assert s.label == cl.CLUTTER_LABEL
        lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
        np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-9)
        assert abs(lo[2]) < 1e-9
    walls = [
        c
        for c in shapes
        if c.shape.variant.split("/")[0]
        in ("picture", "poster", "mirror", "clock", "whiteboard", "switch")
    ]
    assert len(walls) == 30
    assert max(c.shape.extents[0] for c in walls) <= cl.WALL_DEPTH + 1e-9
    lamp = cl.floor_lamp(rng)
    assert lamp.bulb is not None and 1.0 < lamp.bulb[2] < lamp.shape.extents[2]
    pend = cl.pendant(rng, 0.5)
    assert pend.bulb is not None and pend.bulb[2] < 0, "under the shade"
    assert pend.shape.extents[2] == pytest.approx(0.5, abs=1e-6)
