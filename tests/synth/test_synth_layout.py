"""Furnishing: objects inside the room, on the floor or a table, never interpenetrating."""

from __future__ import annotations

import numpy as np
import pytest

from synth.generate import scene_layout
from synth.layout import (
    CAMERA_CLEARANCE,
    FOOTPRINT_MARGIN,
    MAX_OBJECTS,
    MIN_OBJECTS,
    draw_classes,
    point_rect_distance,
    rect_corners,
    rects_overlap,
)
from synth.room import ROOM_KINDS, make_room
from synth.shapes import CLASSES

SEEDS = range(40)


@pytest.fixture(scope="module")
def layouts():
    return [scene_layout(s) for s in SEEDS]


def test_rects_overlap_separating_axis_cases():
    a = np.array([0.0, 0.0, 1.0, 0.5, 0.0])
    assert rects_overlap(a, np.array([1.5, 0.0, 0.6, 0.5, 0.0]))
    assert not rects_overlap(a, np.array([2.2, 0.0, 1.0, 0.5, 0.0]))
    # 0.2 apart along x: apart with a 0.1 margin, too close with 0.3
    b = np.array([2.2, 0.0, 1.0, 0.5, 0.0])
    assert not rects_overlap(a, b, margin=0.1)
    assert rects_overlap(a, b, margin=0.3)
    # a diamond whose corner pokes into the rectangle's side; its AABB would also overlap
    d = np.array([0.0, 1.2, 0.5, 0.5, np.pi / 4])
    assert rects_overlap(a, d)
    # rotated so that only the AABBs overlap: SAT must say apart
    e = np.array([1.55, 1.05, 0.5, 0.1, np.pi / 4])
    corners = rect_corners(e)
    inside = (np.abs(corners[:, 0]) <= 1.0) & (np.abs(corners[:, 1]) <= 0.5)
    assert not inside.any()
    assert not rects_overlap(a, e)


def test_point_rect_distance_is_zero_inside_and_euclidean_outside():
    r = np.array([1.0, 1.0, 0.5, 0.25, np.pi / 2])  # 0.5 m along world y, 0.25 along x
    pts = np.array([[1.0, 1.0], [1.0, 1.7], [1.5, 1.0], [1.55, 1.8]])
    np.testing.assert_allclose(
        point_rect_distance(pts, r), [0.0, 0.2, 0.25, np.hypot(0.3, 0.3)], atol=1e-12
    )


def test_objects_lie_inside_the_room_on_the_floor_or_a_table(layouts):
    for lay in layouts:
        Lx, Ly, H = lay.room.size
        assert MIN_OBJECTS <= len(lay.objects) <= MAX_OBJECTS
        assert [o.id for o in lay.objects] == list(range(1, len(lay.objects) + 1))
        tables = {o.id: o for o in lay.objects if o.label == "table"}
        for o in lay.objects:
            v = o.world_vertices()
            assert v[:, 0].min() > 0 and v[:, 0].max() < Lx, (lay.room.size, o.label)
            assert v[:, 1].min() > 0 and v[:, 1].max() < Ly, (lay.room.size, o.label)
            assert v[:, 2].max() < H
            if o.label == "monitor":
                t = tables[o.support]
                assert abs(v[:, 2].min() - t.world_vertices()[:, 2].max()) < 1e-9
            else:
                assert o.support is None
                assert abs(v[:, 2].min()) < 1e-9


def test_footprints_do_not_overlap_except_monitors_on_their_table(layouts):
    n_monitors = 0
    for lay in layouts:
        objs = lay.objects
        for i, a in enumerate(objs):
            for b in objs[i + 1 :]:
                pair = {a.label, b.label}
                if "monitor" in pair:
                    if a.label == b.label == "monitor" and a.support == b.support:
                        assert not rects_overlap(a.rect, b.rect), "monitors overlap"
                    continue
                assert not rects_overlap(a.rect, b.rect, FOOTPRINT_MARGIN - 1e-9), (a.id, b.id)
        for m in (o for o in objs if o.label == "monitor"):
            n_monitors += 1
            table = next(o for o in objs if o.id == m.support)
            corners = rect_corners(m.rect)
            tx, ty, thx, thy, tyaw = table.rect
            c, s = np.cos(tyaw), np.sin(tyaw)
            d = corners - np.array([tx, ty])
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
            assert (np.abs(local) <= np.array([thx, thy]) + 1e-9).all()
            # the monitor does not collide with anything but its table
            for o in objs:
                if o.id not in (m.id, table.id) and o.label != "monitor":
                    assert not rects_overlap(m.rect, o.rect)
    assert n_monitors > 0, "some layouts should hold monitors"


def test_meshes_do_not_interpenetrate(layouts):
    """Stronger than footprints: no vertex of one object lies inside another's box."""
    for lay in layouts[:15]:
        for a in lay.objects:
            for b in lay.objects:
                if a.id == b.id or a.support == b.id or b.support == a.id:
                    continue
                x, y, z, dx, dy, dz, yaw = b.box
                d = a.world_vertices() - np.array([x, y, z])
                c, s = np.cos(yaw), np.sin(yaw)
                lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
                inside = (np.abs(lx) < dx / 2) & (np.abs(ly) < dy / 2) & (np.abs(d[:, 2]) < dz / 2)
                assert not inside.any(), (a.label, b.label)


def test_camera_path_keeps_clear_of_every_object(layouts):
    s = np.linspace(0, 1, 1000)
    for lay in layouts:
        xy = lay.trajectory.positions(s)[:, :2]
        for o in lay.objects:
            if o.support is None:
                assert point_rect_distance(xy, o.rect).min() >= CAMERA_CLEARANCE - 0.02


def test_all_nine_classes_are_drawn_and_counts_stay_in_range():
    rng = np.random.default_rng(0)
    seen: set[str] = set()
    for _ in range(200):
        kind = ROOM_KINDS[int(rng.integers(len(ROOM_KINDS)))]
        labels = draw_classes(rng, kind, float(rng.uniform(10, 56)))
        assert MIN_OBJECTS <= len(labels) <= MAX_OBJECTS
        if "monitor" in labels:
            assert "table" in labels and labels[-1] == "monitor"
        seen.update(labels)
    assert seen == set(CLASSES)


def test_layouts_hold_every_class(layouts):
    labels = {o.label for lay in layouts for o in lay.objects}
    assert labels == set(CLASSES)


def test_unknown_room_kind_is_a_value_error():
    with pytest.raises(ValueError, match="unknown room kind"):
        make_room(np.random.default_rng(0), kind="garage")
