"""The mesh families: real sizes, real intra-class variety, and boxes that are tight."""

from __future__ import annotations

import numpy as np
import pytest

from synth.layout import PlacedObject
from synth.shapes import CLASSES, SHAPE_BUILDERS, make_shape

# Plausible real-world extents (metres) of each class: (min, max) over dx, dy, dz.
SIZE_RANGES = {
    "chair": ((0.35, 0.8), (0.35, 0.8), (0.7, 1.1)),
    "table": ((0.4, 2.1), (0.4, 2.1), (0.35, 0.8)),
    "monitor": ((0.1, 0.3), (0.4, 0.75), (0.3, 0.7)),
    "sofa": ((0.75, 2.1), (1.3, 2.9), (0.7, 1.0)),
    "bed": ((1.9, 2.4), (0.85, 2.1), (0.4, 1.35)),
    "trashbin": ((0.18, 0.5), (0.18, 0.5), (0.25, 0.8)),
    "bathtub": ((0.65, 0.9), (1.35, 1.85), (0.44, 0.8)),
    "bookshelf": ((0.24, 0.45), (0.45, 1.25), (0.7, 2.05)),
    "cabinet": ((0.33, 0.7), (0.38, 1.65), (0.4, 2.05)),
}

# Least number of distinct variants among 60 draws of each family.
MIN_VARIANTS = {
    "chair": 10,
    "table": 8,
    "monitor": 4,
    "sofa": 8,
    "bed": 10,
    "trashbin": 8,
    "bathtub": 3,
    "bookshelf": 10,
    "cabinet": 15,
}


def test_every_class_of_the_contract_has_a_builder():
    from runtime.scene import CLASSES as CONTRACT

    assert CLASSES == CONTRACT
    assert tuple(SHAPE_BUILDERS) == CONTRACT


@pytest.mark.parametrize("label", CLASSES)
def test_family_has_varied_meshes_at_real_world_sizes(label):
    rng = np.random.default_rng(123)
    shapes = [make_shape(label, rng) for _ in range(60)]
    variants = {s.variant for s in shapes}
    assert len(variants) >= MIN_VARIANTS[label], sorted(variants)
    ext = np.array([s.extents for s in shapes])  # (60, 3)
    for axis, (lo, hi) in enumerate(SIZE_RANGES[label]):
        assert ext[:, axis].min() >= lo, (label, axis, ext[:, axis].min())
        assert ext[:, axis].max() <= hi, (label, axis, ext[:, axis].max())
    assert (ext.std(axis=0) > 0.01).all(), ext.std(axis=0)
    faces = {len(s.faces) for s in shapes}
    assert len(faces) >= 3, "topologies should differ, not only scales"


@pytest.mark.parametrize("label", CLASSES)
def test_shape_is_centred_on_its_tight_box_with_valid_faces(label):
    rng = np.random.default_rng(5)
    for _ in range(10):
        s = make_shape(label, rng)
        lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
        np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-9)
        assert abs(lo[2]) < 1e-9
        assert s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
        assert s.face_material.shape == (len(s.faces),)
        assert 0 <= s.face_material.min() and s.face_material.max() < len(s.materials)
        tri = s.vertices[s.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        assert area.min() > 1e-8, "no degenerate triangles"


@pytest.mark.parametrize("label", CLASSES)
def test_annotation_box_is_the_tight_box_of_the_world_mesh(label):
    rng = np.random.default_rng(42)
    for i in range(10):
        shape = make_shape(label, rng)
        pos = np.array([rng.uniform(0, 6), rng.uniform(0, 6), rng.choice([0.0, 0.74])])
        obj = PlacedObject(i + 1, shape, pos, float(rng.uniform(-np.pi, np.pi)))
        x, y, z, dx, dy, dz, yaw = obj.box
        world = obj.world_mesh().vertices
        c, s = np.cos(yaw), np.sin(yaw)
        d = world - np.array([x, y, z])
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        half = np.array([dx, dy, dz]) / 2
        np.testing.assert_allclose(local.max(axis=0), half, atol=1e-5)
        np.testing.assert_allclose(local.min(axis=0), -half, atol=1e-5)
        assert abs(world[:, 2].min() - pos[2]) < 1e-9, "rests on its support"


def test_unknown_class_is_a_value_error():
    with pytest.raises(ValueError, match="unknown class 'lamp'"):
        make_shape("lamp", np.random.default_rng(0))


def test_chairs_cover_legs_pedestal_arms_and_back_shapes():
    rng = np.random.default_rng(0)
    variants = [make_shape("chair", rng).variant.split("/") for _ in range(200)]
    bases, backs, arms = ({v[i] for v in variants} for i in range(3))
    assert bases == {"four_legs", "pedestal", "sled"}
    assert backs == {"solid", "slats", "ladder", "rounded"}
    assert arms == {"arms", "no_arms"}


def test_tables_sofas_beds_bins_cover_their_kinds():
    rng = np.random.default_rng(1)
    kinds = {
        label: {make_shape(label, rng).variant.split("/")[0] for _ in range(150)}
        for label in ("table", "sofa", "trashbin", "bathtub")
    }
    assert {"rect_legs", "round_pedestal", "round_legs", "desk", "coffee"} <= kinds["table"]
    assert kinds["sofa"] == {"straight", "l_shaped"}
    assert kinds["trashbin"] == {"round", "square"}
    assert kinds["bathtub"] == {"built_in", "freestanding"}
    beds = {make_shape("bed", rng).variant.split("/")[1] for _ in range(100)}
    assert beds == {"headboard", "no_headboard"}
    shelves = {make_shape("bookshelf", rng).variant.split("/")[0] for _ in range(100)}
    assert len(shelves) >= 4
