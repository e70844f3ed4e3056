"""Ray casting and rendering: the Embree kernel against trimesh, exact depth, boxes, appearance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from synth._raycast import HAS_EMBREEX, RayCaster
from synth.camera import look_rotation, make_intrinsics
from synth.materials import make_texture_bank
from synth.render import (
    CameraModel,
    Lighting,
    build_geometry,
    pixel_rays,
    render_frame,
    visible_boxes,
)
from synth.room import make_room


def _random_rays(rng, n, lo, hi):
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    return o, d


@pytest.mark.skipif(not HAS_EMBREEX, reason="embreex not installed")
def test_trimesh_default_intersector_is_embree():
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    assert isinstance(trimesh.creation.box().ray, RayMeshIntersector)


@pytest.mark.skipif(not HAS_EMBREEX, reason="embreex not installed")
def test_embree_kernel_matches_trimesh_reference(small_scene):
    geom = build_geometry(small_scene.room, small_scene.objects)
    ref = RayCaster(geom.vertices, geom.faces, backend="trimesh")
    rng = np.random.default_rng(0)
    Lx, Ly, H = small_scene.room.size
    o, d = _random_rays(rng, 4000, [0.5, 0.5, 0.2], [Lx - 0.5, Ly - 0.5, H - 0.2])
    tri, t = geom.caster.first_hit(o, d)
    tri_ref, t_ref = ref.first_hit(o, d)
    assert (tri >= 0).all(), "a closed room: every ray hits"
    # Ties (a quad's shared diagonal, touching parts) may pick either triangle, never another
    # distance.
    assert (tri == tri_ref).mean() > 0.98
    np.testing.assert_allclose(t, t_ref, rtol=1e-4, atol=1e-4)
    seg = d * 0.5  # occluded: something within half a direction length
    clear = np.abs(t - 0.5) > 1e-3
    expected = (t < 0.5)[clear]
    np.testing.assert_array_equal(geom.caster.occluded(o, seg)[clear], expected)
    np.testing.assert_array_equal(ref.occluded(o, seg)[clear], expected)


def test_caster_edge_cases():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    for backend in (["embreex"] if HAS_EMBREEX else []) + ["trimesh"]:
        c = RayCaster(box.vertices, box.faces, backend=backend)
        tri, t = c.first_hit(np.zeros((0, 3)), np.zeros((0, 3)))
        assert tri.shape == (0,) and t.shape == (0,)
        o = np.array([[0.0, 0, 0], [5.0, 0, 0]])
        d = np.array([[0.0, 0, 2.0], [1.0, 0, 0]])  # non-unit direction; second ray misses
        tri, t = c.first_hit(o, d)
        assert tri[0] >= 0 and tri[1] == -1
        np.testing.assert_allclose(t[0], 0.5, atol=1e-6)  # in units of |direction|
        assert np.isinf(t[1])
        np.testing.assert_array_equal(
            c.occluded(o, np.array([[0, 0, 0.5], [0, 0, 0.5]])), [False, False]
        )
        np.testing.assert_array_equal(
            c.occluded(o, np.array([[0, 0, 2.0], [-9, 0, 0]])), [True, True]
        )
    with pytest.raises(ValueError, match="backend"):
        RayCaster(box.vertices, box.faces, backend="optix")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        RayCaster(box.vertices, box.faces).first_hit(np.zeros((4, 2)), np.zeros((4, 2)))


def _empty_room_render(yaw, pitch, size=(96, 72), shell_only=False):
    room = make_room(np.random.default_rng(3), kind="mixed")
    if shell_only:  # the six quads alone: floor, ceiling, walls
        room = dataclasses.replace(
            room, faces=room.faces[:12], face_material=room.face_material[:12]
        )
    geom = build_geometry(room, ())
    K = make_intrinsics(size, 60.0)
    pose = np.eye(4)
    pose[:3, :3] = look_rotation(np.array([yaw]), np.array([pitch]), np.array([0.0]))[0]
    Lx, Ly, H = room.size
    pose[:3, 3] = [Lx / 2, Ly / 2, 1.5]
    lighting = Lighting(room.lights, np.ones(len(room.lights)), noise_sigma=0.0)
    view = render_frame(
        geom,
        make_texture_bank(np.random.default_rng(0)),
        lighting,
        CameraModel.create(K, size),
        pose,
        np.random.default_rng(0),
    )
    return room, K, pose, view


@pytest.mark.parametrize("yaw, pitch", [(0.3, -0.35), (2.0, -0.1), (-2.5, -0.6)])
def test_depth_back_projects_onto_the_room_planes(yaw, pitch):
    room, K, pose, view = _empty_room_render(yaw, pitch, shell_only=True)
    Lx, Ly, H = room.size
    h, w = view.depth.shape
    rays = pixel_rays(K, (w, h))  # (P, 3), z = 1
    pts = (rays * view.depth.reshape(-1, 1)) @ pose[:3, :3].T + pose[:3, 3]
    planes = np.stack(
        [pts[:, 0], Lx - pts[:, 0], pts[:, 1], Ly - pts[:, 1], pts[:, 2], H - pts[:, 2]], axis=1
    )
    assert (view.depth > 0).all()
    assert planes.min() > -1e-4, "inside the room"
    np.testing.assert_allclose(np.abs(planes).min(axis=1), 0.0, atol=2e-5)
    assert (view.instance == 0).all(), "only the room is visible"


def test_depth_of_a_wall_seen_head_on():
    room, K, pose, view = _empty_room_render(yaw=0.0, pitch=0.0)
    Lx = room.size[0]
    h, w = view.depth.shape
    # the centre pixels look along +x at the wall x = Lx (a fitting may stand 2 cm off it)
    centre = view.depth[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1]
    assert np.all(np.abs(centre - (Lx - pose[0, 3])) < 0.025)


def test_visible_boxes_are_pixel_edges_and_drop_tiny_objects():
    inst = np.zeros((40, 60), dtype=np.int16)
    inst[5:15, 10:30] = 3  # 200 px
    inst[30:32, 50:52] = 4  # 4 px
    inst[0, 0] = -1
    ids, boxes, counts = visible_boxes(inst, min_pixels=50)
    np.testing.assert_array_equal(ids, [3])
    np.testing.assert_allclose(boxes, [[10, 5, 30, 15]])
    np.testing.assert_array_equal(counts, [200])
    ids, boxes, _ = visible_boxes(inst, min_pixels=1)
    np.testing.assert_array_equal(ids, [3, 4])
    np.testing.assert_allclose(boxes[1], [50, 30, 52, 32])


def test_scene_boxes_lie_in_the_image_and_match_the_instance_masks(small_scene):
    width, height = small_scene.frames[0].image_size
    labels = {o.id: o.label for o in small_scene.objects}
    n_boxes = 0
    for f, mask in zip(small_scene.frames, small_scene.instance_masks):
        assert f.image.shape == (height, width, 3) and f.image.dtype == np.uint8
        assert f.depth.shape == (height, width) and f.depth.dtype == np.float32
        for b in f.boxes2d:
            x0, y0, x1, y1 = b.bbox
            assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height
            ids = np.unique(mask[int(y0) : int(y1), int(x0) : int(x1)])
            assert any(labels.get(int(k)) == b.label for k in ids)
            n_boxes += 1
        visible = np.bincount(mask[mask > 0].ravel().astype(np.int64))
        for k in np.flatnonzero(visible >= 0.005 * width * height):
            if visible[k] >= 50:
                assert labels[int(k)] in {b.label for b in f.boxes2d}
    assert n_boxes >= len(small_scene.frames), "objects should be seen"


def test_images_carry_texture_shading_and_noise(small_scene):
    imgs = np.stack([f.image for f in small_scene.frames]).astype(np.float64)
    assert 30 < imgs.mean() < 225, "exposed sensibly"
    assert imgs.std() > 20, "contrast from textures, colours and shading"
    # sensor noise: neighbouring pixels of flat surfaces still differ a little
    dx = np.abs(np.diff(imgs, axis=2))
    assert 0.5 < np.median(dx) < 12
    depth = np.stack([f.depth for f in small_scene.frames])
    assert (depth > 0.1).all() and depth.max() < 12.0


def test_texture_bank_is_tileable_and_bounded():
    bank = make_texture_bank(np.random.default_rng(0), size=64)
    assert bank.shape[1:] == (64, 64) and bank.dtype == np.float32
    assert bank.min() >= 0 and bank.max() <= 1
    with pytest.raises(ValueError, match="power of two"):
        make_texture_bank(np.random.default_rng(0), size=100)
