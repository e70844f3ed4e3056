"""Broad rooms, camera paths, furniture and clutter: inside the floor polygon (L-shaped rooms
included), clear of one another and of the camera, and truly varied from scene to scene."""

from __future__ import annotations

import numpy as np
import pytest

from synth.broad.camera import CAMERA_HEIGHT_RANGE, sample_broad_path
from synth.broad.layout import CLUTTER_CLEARANCE
from synth.broad.room import (
    ROOM_SHAPES,
    distance_to_walls,
    make_broad_room,
    points_in_polygon,
    rect_inside,
)
from synth.broad.shapes import grammar
from synth.broad.textures import TEXTURE_FAMILIES
from synth.camera import CAMERA_WALL_MARGIN
from synth.layout import CAMERA_CLEARANCE, point_rect_distance, rects_overlap
from synth.room import WALL_GAP

DENSE = np.linspace(0.0, 1.0, 500)


def _inside_box(points: np.ndarray, box: np.ndarray, shrink: float = 0.0) -> np.ndarray:
    x, y, z, dx, dy, dz, yaw = box
    d = points - np.array([x, y, z])
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (
        (np.abs(lx) < dx / 2 - shrink)
        & (np.abs(ly) < dy / 2 - shrink)
        & (np.abs(d[:, 2]) < dz / 2 - shrink)
    )


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


@pytest.mark.parametrize("shape, corners", [("rectangle", 4), ("l_shaped", 6), ("notched", 8)])
def test_room_outlines_are_counter_clockwise_rectilinear_and_tile_the_floor(shape, corners):
    rng = np.random.default_rng(0)
    for _ in range(10):
        room = make_broad_room(rng, shape=shape)
        poly = room.room.floor_polygon
        assert len(poly) == corners and room.shape == shape
        assert _signed_area(poly) == pytest.approx(room.area, rel=1e-9), "CCW, rects tile it"
        edges = np.diff(np.concatenate([poly, poly[:1]]), axis=0)
        assert (np.abs(edges).min(axis=1) < 1e-9).all(), "axis-aligned walls"
        Lx, Ly, H = room.room.size
        assert poly.min() >= -1e-9 and (poly.max(axis=0) <= [Lx + 1e-9, Ly + 1e-9]).all()
        assert 2.3 <= H <= 3.3
        # the floor rectangles lie inside the polygon, the bounding box's other corners not
        centres = (room.floor_rects[:, :2] + room.floor_rects[:, 2:]) / 2
        assert points_in_polygon(centres, poly).all()
        box = np.array([[Lx - 1e-3, Ly - 1e-3], [1e-3, Ly - 1e-3], [1e-3, 1e-3], [Lx - 1e-3, 1e-3]])
        assert (~points_in_polygon(box, poly)).sum() == (
            0 if shape == "rectangle" else (1 if shape == "l_shaped" else 0)
        )
    with pytest.raises(ValueError, match="room shape"):
        make_broad_room(rng, shape="round")


def test_polygon_helpers_on_an_l():
    poly = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]], dtype=float)
    pts = np.array([[1, 1], [3, 1], [1, 3], [3, 3], [5, 1]], dtype=float)
    np.testing.assert_array_equal(points_in_polygon(pts, poly), [1, 1, 1, 0, 0])
    walls = np.concatenate([poly, np.roll(poly, -1, axis=0)], axis=1)
    np.testing.assert_allclose(
        distance_to_walls(np.array([[1.0, 1.0], [3.0, 3.0], [5.0, 3.0]]), walls),
        [1.0, 1.0, np.sqrt(2)],
    )  # the last one's nearest wall point is the corner (4, 2)


def test_rect_inside_catches_the_reflex_corner_of_an_l():
    room = make_broad_room(np.random.default_rng(1), shape="l_shaped")
    poly = room.room.floor_polygon
    # the reflex vertex: the one whose neighbours turn clockwise
    prev, nxt = np.roll(poly, 1, axis=0), np.roll(poly, -1, axis=0)
    a, b = poly - prev, nxt - poly
    turn = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    reflex = poly[int(np.argmin(turn))]
    inward = room.room.floor_polygon.mean(axis=0) - reflex
    centre = reflex + 0.1 * inward / np.linalg.norm(inward)
    assert points_in_polygon(centre[None], poly)[0]
    assert not rect_inside(np.array([*centre, 0.4, 0.4, 0.3]), room, WALL_GAP)
    far = reflex + 1.2 * inward / np.linalg.norm(inward)
    assert rect_inside(np.array([*far, 0.3, 0.3, 0.3]), room, WALL_GAP)


def test_camera_stays_inside_every_room_at_height_and_smooth(broad_layouts):
    for lay in broad_layouts:
        T = lay.trajectory.poses(np.linspace(0, 1, 50))
        p = lay.trajectory.positions(DENSE)
        poly, walls = lay.room.room.floor_polygon, lay.room.walls
        assert points_in_polygon(p[:, :2], poly).all()
        assert distance_to_walls(p[:, :2], walls).min() >= CAMERA_WALL_MARGIN - 1e-6
        lo, hi = CAMERA_HEIGHT_RANGE
        assert lo <= p[:, 2].min() and p[:, 2].max() <= hi
        R = T[:, :3, :3]
        np.testing.assert_allclose(
            np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (50, 1, 1)), atol=1e-9
        )
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        fwd = R[:, :, 2]
        turn = np.arccos(np.clip(np.einsum("ij,ij->i", fwd[1:], fwd[:-1]), -1, 1))
        assert turn.max() < 0.35, turn.max()
        assert (fwd[:, 2] < 0.05).all(), "level or looking down"


def test_l_shaped_rooms_keep_camera_and_furniture_inside_the_polygon(broad_layouts):
    ls = [lay for lay in broad_layouts if lay.room.shape == "l_shaped"]
    assert len(ls) >= 3
    for lay in ls:
        poly, walls = lay.room.room.floor_polygon, lay.room.walls
        p = lay.trajectory.positions(DENSE)[:, :2]
        assert points_in_polygon(p, poly).all()
        for o in lay.objects:
            v = o.world_vertices()
            assert points_in_polygon(v[:, :2], poly).all(), o.label
            assert distance_to_walls(v[:, :2], walls).min() >= WALL_GAP - 1e-6, o.label


def test_objects_and_clutter_stay_in_the_room_and_below_the_ceiling(broad_layouts):
    for lay in broad_layouts:
        poly, walls = lay.room.room.floor_polygon, lay.room.walls
        H = lay.room.room.size[2]
        for o in (*lay.objects, *lay.clutter):
            v = o.world_vertices()
            outside = ~points_in_polygon(v[:, :2], poly) & (
                distance_to_walls(v[:, :2], walls) > 1e-4
            )
            assert not outside.any(), (o.label, o.shape.variant)
            assert v[:, 2].min() >= -1e-9 and v[:, 2].max() <= H + 1e-6, o.shape.variant


def test_nothing_interpenetrates_and_the_camera_is_never_inside_anything(broad_layouts):
    for lay in broad_layouts:
        p = lay.trajectory.positions(DENSE)
        for o in lay.objects:
            assert point_rect_distance(p[:, :2], o.rect).min() >= CAMERA_CLEARANCE - 0.02
            for q in lay.objects:
                if q.id != o.id and o.support != q.id and q.support != o.id:
                    assert not _inside_box(o.world_vertices(), q.box).any(), (o.label, q.label)
        for c in lay.clutter:
            assert not _inside_box(p, c.box).any(), c.shape.variant
            kind = c.shape.variant.split("/")[0]
            if (
                c.support is None
                and not kind.startswith(("rug", "pendant"))
                and c.position[2] < 0.01
            ):
                assert point_rect_distance(p[:, :2], c.rect).min() >= CLUTTER_CLEARANCE - 0.02
            if kind.startswith("rug"):
                continue  # furniture stands on rugs
            for o in lay.objects:
                if c.support != o.id:
                    assert not _inside_box(c.world_vertices(), o.box, 0.005).any(), (kind, o.label)
                    assert not _inside_box(o.world_vertices(), c.box, 0.005).any(), (kind, o.label)


def test_floor_clutter_footprints_do_not_overlap_one_another(broad_layouts):
    n = 0
    for lay in broad_layouts:
        floor = [
            c
            for c in lay.clutter
            if c.support is None and c.position[2] < 0.01 and not c.shape.variant.startswith("rug")
        ]
        for i, a in enumerate(floor):
            for b in floor[i + 1 :]:
                assert not rects_overlap(a.rect, b.rect), (a.shape.variant, b.shape.variant)
                n += 1
    assert n >= 50


def test_items_on_tops_rest_on_their_support_clear_of_its_monitors(broad_layouts):
    n = 0
    for lay in broad_layouts:
        by_id = {o.id: o for o in lay.objects}
        for c in lay.clutter:
            if c.support is None:
                continue
            s = by_id[c.support]
            assert s.shape.top is not None
            assert abs(c.world_vertices()[:, 2].min() - s.world_vertices()[:, 2].max()) < 1e-9
            for m in lay.objects:
                if m.support == s.id:
                    assert not rects_overlap(c.rect, m.rect, 0.03 - 1e-9)
            n += 1
    assert n >= 10


def test_broad_scenes_vary_in_every_respect(broad_layouts):
    lays = broad_layouts[:20]
    chairs = [o for lay in lays for o in lay.objects if o.label == "chair"]
    assert len({grammar(o.shape) for o in chairs}) >= 5
    for label, least in (("table", 4), ("sofa", 3), ("bed", 3), ("cabinet", 4)):
        shapes = [o.shape for lay in broad_layouts for o in lay.objects if o.label == label]
        assert len({grammar(s) for s in shapes}) >= least, label
    chair_textures = {m.texture for o in chairs for m in o.shape.materials}
    assert len(chair_textures) >= 8, sorted(TEXTURE_FAMILIES[t] for t in chair_textures)
    assert {lay.room.shape for lay in lays} == set(ROOM_SHAPES)
    heights = [float(lay.trajectory.positions(DENSE)[:, 2].mean()) for lay in lays]
    assert min(heights) < 1.25 and max(heights) > 1.55, heights
    assert len({lay.trajectory.kind for lay in lays}) >= 3
    assert len({len(lay.lighting.intensity) for lay in lays}) >= 3, "number of lights"
    kelvin = np.array([lay.lighting.kelvin[0] for lay in lays])
    assert kelvin.min() < 3300 and kelvin.max() > 4300, "colour temperature"
    ambient = np.array([lay.lighting.ambient.mean() for lay in lays])
    assert ambient.max() > 2 * ambient.min()
    sensors = [lay.sensor for lay in lays]
    assert len({s.jpeg_quality for s in sensors}) >= 5
    assert sum(s.shutter > 0 for s in sensors) >= 3 and sum(s.shutter == 0 for s in sensors) >= 3
    assert np.ptp([s.gamma for s in sensors]) > 0.3 and np.ptp([s.vignette for s in sensors]) > 0.2
    hfov = [lay.hfov_deg for lay in lays]
    assert np.ptp(hfov) > 8
    kinds = {c.shape.variant.split("/")[0] for lay in lays for c in lay.clutter}
    assert {"door", "plant", "boxes", "rug", "picture"} <= kinds, sorted(kinds)
    assert len(kinds) >= 12


def test_a_path_is_found_even_in_the_tightest_room():
    rng = np.random.default_rng(3)
    for _ in range(20):
        room = make_broad_room(rng, kind="bathroom")
        path = sample_broad_path(rng, room)
        p = path.positions(DENSE)
        assert distance_to_walls(p[:, :2], room.walls).min() >= CAMERA_WALL_MARGIN - 1e-6
