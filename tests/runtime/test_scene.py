"""The scene reader and writer hold to the contract of FORMAT.md."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.scene import (
    CLASSES,
    Box2D,
    Frame,
    Object3D,
    SceneError,
    SceneWarning,
    image_size_of,
    read_scene,
    validate_boxes2d,
    validate_intrinsics,
    validate_pose,
    write_scene,
)

K = np.array([[277.0, 0.0, 160.0], [0.0, 277.0, 120.0], [0.0, 0.0, 1.0]])


def _pose(yaw: float, t=(1.0, 2.0, 1.5)) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    # camera looking along world +x rotated by yaw, OpenCV axes (x right, y down, z forward)
    forward = np.array([c, s, 0.0])
    right = np.array([s, -c, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    T[:3, :3] = np.stack([right, down, forward], axis=1)
    T[:3, 3] = t
    return T


def _frames(n: int = 3) -> list[Frame]:
    """n frames of 320x240 with random images, random depth in 0.5-4 m and a 2D box."""
    rng = np.random.default_rng(0)
    return [
        Frame(
            frame_id=i * 10,
            K=K,
            pose=_pose(0.3 * i),
            image_size=(320, 240),
            image=rng.integers(0, 255, (240, 320, 3), dtype=np.uint8),
            depth=rng.uniform(0.5, 4.0, (240, 320)).astype(np.float32),
            boxes2d=(Box2D("chair", (10.0, 20.0, 100.0, 200.0), 0.9),),
        )
        for i in range(n)
    ]


def _scene(tmp_path: Path, n: int = 3, frames: list[Frame] | None = None) -> Path:
    rng = np.random.default_rng(1)
    objects = [Object3D(3, "chair", (1.2, 0.45, 0.43), (0.52, 0.55, 0.86), 0.61)]
    root = tmp_path / "scene"
    write_scene(root, "synth_000001", frames if frames is not None else _frames(n), objects,
                rng.random((50, 3)).astype(np.float32))
    return root


def test_write_then_read_round_trips_every_field(tmp_path):
    root = _scene(tmp_path)
    scene = read_scene(root)
    assert scene.scene_id == "synth_000001"
    assert [f.frame_id for f in scene.frames] == [0, 10, 20]
    f = scene.frames[1]
    np.testing.assert_allclose(f.K, K, atol=1e-9)
    np.testing.assert_allclose(f.pose, _pose(0.3), atol=1e-8)
    assert f.image_size == (320, 240)
    assert f.color().shape == (240, 320, 3) and f.color().dtype == np.uint8
    depth = f.depth_m()
    assert depth is not None and depth.dtype == np.float32
    assert f.boxes2d == (Box2D("chair", (10.0, 20.0, 100.0, 200.0), 0.9),)
    assert scene.objects == (Object3D(3, "chair", (1.2, 0.45, 0.43), (0.52, 0.55, 0.86), 0.61),)
    pts = scene.scene_points()
    assert pts is not None and pts.shape == (50, 3)
    boxes, labels = scene.gt_boxes()
    assert boxes.shape == (1, 7) and labels.tolist() == [0]


def test_depth_round_trip_is_millimetre_exact(tmp_path):
    frames = _frames()
    frames[1].depth[:2, :3] = 0.0  # no measurement
    root = _scene(tmp_path, frames=frames)
    mm = cv2.imread(str(root / "depth" / "0.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16  # millimetres, as FORMAT.md has it
    for given, read in zip(frames, read_scene(root).frames):
        depth = read.depth_m()
        assert depth.dtype == np.float32 and depth.shape == given.depth.shape
        # the nearest millimetre of the depth given: half a millimetre, and float32's rounding
        np.testing.assert_allclose(depth, given.depth, rtol=0, atol=0.5e-3 + 1e-6)
    assert (read_scene(root).frames[1].depth_m()[:2, :3] == 0).all()


def test_frames_sort_numerically_not_lexically(tmp_path):
    root = _scene(tmp_path, n=3)  # ids 0, 10, 20: "10" < "2" lexically
    (root / "color" / "20.jpg").rename(root / "color" / "2.jpg")
    (root / "pose" / "20.txt").rename(root / "pose" / "2.txt")
    (root / "depth" / "20.png").rename(root / "depth" / "2.png")
    (root / "boxes2d" / "20.json").rename(root / "boxes2d" / "2.json")
    assert [f.frame_id for f in read_scene(root).frames] == [0, 2, 10]


def test_reader_rejects_non_rigid_pose(tmp_path):
    root = _scene(tmp_path)
    T = _pose(0.0)
    T[:3, :3] *= 1.1
    np.savetxt(root / "pose" / "10.txt", T)
    with pytest.raises(SceneError, match=r"pose/10\.txt.*not rigid"):
        read_scene(root)


def test_reader_rejects_reflection_pose(tmp_path):
    root = _scene(tmp_path)
    T = _pose(0.0)
    T[:3, 0] *= -1
    np.savetxt(root / "pose" / "0.txt", T)
    with pytest.raises(SceneError, match=r"det R = -1"):
        read_scene(root)


def test_reader_rejects_pose_of_wrong_shape(tmp_path):
    root = _scene(tmp_path)
    np.savetxt(root / "pose" / "0.txt", np.eye(3))
    with pytest.raises(SceneError, match=r"pose/0\.txt: pose must be 4x4, got shape \(3, 3\)"):
        read_scene(root)


def test_reader_rejects_intrinsics_of_wrong_shape(tmp_path):
    root = _scene(tmp_path)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", np.eye(2))
    with pytest.raises(SceneError, match=r"intrinsic_color\.txt: intrinsics must be 3x3 or 4x4"):
        read_scene(root)


def test_reader_rejects_singular_intrinsics(tmp_path):
    root = _scene(tmp_path)
    bad = np.eye(4)
    bad[0, 0] = 0.0
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", bad)
    with pytest.raises(SceneError, match="focal lengths must be positive"):
        read_scene(root)


def test_reader_rejects_image_without_pose(tmp_path):
    root = _scene(tmp_path)
    (root / "pose" / "10.txt").unlink()
    with pytest.raises(SceneError, match=r"color/10\.jpg: no pose file pose/10\.txt"):
        read_scene(root)


def test_reader_rejects_unknown_label_in_boxes2d(tmp_path):
    root = _scene(tmp_path)
    (root / "boxes2d" / "0.json").write_text(json.dumps([{"label": "lamp", "bbox": [1, 2, 3, 4]}]))
    with pytest.raises(SceneError, match=r"boxes2d/0\.json\[0\]: label 'lamp' is not one of"):
        read_scene(root)


def test_reader_rejects_unknown_label_in_annotation(tmp_path):
    root = _scene(tmp_path)
    ann = json.loads((root / "annotation.json").read_text())
    ann["objects"][0]["label"] = "piano"
    (root / "annotation.json").write_text(json.dumps(ann))
    with pytest.raises(SceneError, match=r"annotation\.json: objects\[0\]: label 'piano'"):
        read_scene(root)


def test_reader_rejects_box_outside_image(tmp_path):
    root = _scene(tmp_path)
    (root / "boxes2d" / "0.json").write_text(
        json.dumps([{"label": "chair", "bbox": [10, 10, 400, 100]}])
    )
    with pytest.raises(SceneError, match="outside the 320x240 image"):
        read_scene(root)


def test_reader_rejects_inverted_box(tmp_path):
    root = _scene(tmp_path)
    (root / "boxes2d" / "0.json").write_text(
        json.dumps([{"label": "chair", "bbox": [50, 10, 40, 100]}])
    )
    with pytest.raises(SceneError, match="x0 < x1"):
        read_scene(root)


def test_reader_rejects_depth_of_wrong_dtype(tmp_path):
    root = _scene(tmp_path)
    cv2.imwrite(str(root / "depth" / "0.png"), np.zeros((240, 320), np.uint8))
    scene = read_scene(root)  # depth is read on demand
    with pytest.raises(SceneError, match=r"depth/0\.png: depth must be a 16-bit single-channel"):
        scene.frames[0].depth_m()


def test_reader_rejects_corrupt_image(tmp_path):
    root = _scene(tmp_path)
    (root / "color" / "0.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(SceneError, match=r"color/0\.jpg: cannot read image header"):
        read_scene(root)


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk declaring width x height (8-bit RGB), and no pixels."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk)))


def test_an_image_whose_header_asks_for_too_many_pixels_is_refused_before_decoding(tmp_path):
    from runtime.scene import MAX_IMAGE_PIXELS, read_color

    root = _scene(tmp_path)
    (root / "color" / "0.jpg").unlink()
    big = root / "color" / "0.png"
    big.write_bytes(_png_header(20_000, 20_000))  # 400 Mpx: 1.1 GiB if OpenCV decoded it
    limit = r"color/0\.png: a 20000x20000 image \(400,000,000 pixels\) is more than the "
    with pytest.raises(SceneError, match=limit + rf"{MAX_IMAGE_PIXELS:,}"):
        read_scene(root)
    with pytest.raises(SceneError, match=limit):
        read_color(big)  # the SDK's path images: the same check before any decoding
    big.write_bytes(_png_header(10_000, 10_000))  # at the limit: its header passes
    assert image_size_of(big) == (10_000, 10_000)


def test_reader_rejects_invalid_json(tmp_path):
    root = _scene(tmp_path)
    (root / "annotation.json").write_text("{not json")
    with pytest.raises(SceneError, match=r"annotation\.json: invalid JSON"):
        read_scene(root)


def test_reader_skips_nan_pose_with_warning(tmp_path):
    root = _scene(tmp_path)
    T = _pose(0.0)
    T[0, 0] = np.nan
    np.savetxt(root / "pose" / "10.txt", T)
    with pytest.warns(SceneWarning, match=r"pose/10\.txt: pose holds NaN or inf"):
        scene = read_scene(root)
    assert [f.frame_id for f in scene.frames] == [0, 20]
    assert [s.frame_id for s in scene.skipped] == [10]


def test_reader_refuses_scene_with_no_valid_frame(tmp_path):
    root = _scene(tmp_path, n=1)
    (root / "pose" / "0.txt").write_text("-inf -inf -inf -inf\n" * 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError, match="no valid frame"):
            read_scene(root)


def test_reader_ignores_extra_files(tmp_path):
    root = _scene(tmp_path)
    (root / "color" / "notes.txt").write_text("hello")
    (root / "color" / "thumb.jpg").write_bytes(b"")
    (root / "extra.bin").write_bytes(b"\x00")
    assert len(read_scene(root).frames) == 3


def test_reader_names_missing_intrinsics(tmp_path):
    root = _scene(tmp_path)
    (root / "intrinsic" / "intrinsic_color.txt").unlink()
    with pytest.raises(SceneError, match=r"intrinsic_color\.txt: missing"):
        read_scene(root)


def test_boxes_within_half_pixel_are_clipped():
    (box,) = validate_boxes2d([{"label": "bed", "bbox": [-0.3, 0, 320.4, 240]}], (320, 240), "x")
    assert box.bbox == (0.0, 0.0, 320.0, 240.0)
    assert box.score == 1.0


def test_validate_pose_returns_none_for_inf():
    T = np.eye(4)
    T[1, 3] = -np.inf
    assert validate_pose(T, "p") is None


def test_validate_intrinsics_takes_top_left_of_4x4():
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.testing.assert_array_equal(validate_intrinsics(K4, "k"), K)


def _write_scannet_fixture(root: Path) -> None:
    """A scene as ScanNet's SensReader exports it: 1296x968 colour, 640x480 depth, 4x4
    intrinsics for both, and one frame with a -inf pose (ScanNet has such frames)."""
    rng = np.random.default_rng(1)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    kc = np.array([[1170.19, 0, 647.75, 0], [0, 1170.19, 483.75, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    kd = np.array([[577.59, 0, 318.91, 0], [0, 578.73, 242.68, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", kc, fmt="%f")
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", kd, fmt="%f")
    for i in range(3):
        img = rng.integers(0, 255, (968, 1296, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), img)
        cv2.imwrite(str(root / "depth" / f"{i}.png"),
                    rng.integers(0, 5000, (480, 640)).astype(np.uint16))
        T = _pose(0.2 * i)
        if i == 1:
            T[:] = -np.inf
        np.savetxt(root / "pose" / f"{i}.txt", T, fmt="%f")


def test_scannet_shaped_export_loads(tmp_path):
    root = tmp_path / "scene0000_00"
    _write_scannet_fixture(root)
    with pytest.warns(SceneWarning):
        scene = read_scene(root)
    assert scene.scene_id == "scene0000_00"
    assert [f.frame_id for f in scene.frames] == [0, 2]
    f = scene.frames[0]
    assert f.image_size == (1296, 968)
    assert f.color().shape == (968, 1296, 3)
    depth = f.depth_m()
    assert depth is not None and depth.shape == (480, 640)
    Kd = f.depth_intrinsics(depth.shape)
    np.testing.assert_allclose(Kd[0, 0], 577.59)
    assert scene.objects is None


def test_depth_intrinsics_scale_with_size_when_no_depth_file():
    f = Frame(0, K, np.eye(4), (320, 240))
    Kd = f.depth_intrinsics((60, 80))
    np.testing.assert_allclose(Kd[0], K[0] / 4)
    np.testing.assert_allclose(Kd[1], K[1] / 4)


def test_class_list_is_the_contracts():
    assert CLASSES == ("chair", "table", "monitor", "sofa", "bed", "trashbin", "bathtub",
                       "bookshelf", "cabinet")


def test_a_scene_with_no_surface_points_writes_and_reads_back_empty(tmp_path):
    frames = [Frame(frame_id=0, K=K, pose=_pose(0.0), image_size=(320, 240),
                    image=np.zeros((240, 320, 3), np.uint8))]
    root = write_scene(tmp_path / "empty", "synth_000002", frames, [],
                       np.zeros((0, 3), np.float32))
    points = read_scene(root).scene_points()
    assert points is not None and points.shape == (0, 3) and points.dtype == np.float32


def test_turn_scene_moves_poses_and_boxes_together(tmp_path):
    from runtime.boxes import box_corners
    from runtime.scene import turn_scene

    scene = read_scene(_scene(tmp_path))
    turned = turn_scene(scene, 0.9, (0.5, -1.0, 0.0))
    c, s = np.cos(0.9), np.sin(0.9)
    M = np.array([[c, -s, 0, 0.5], [s, c, 0, -1.0], [0, 0, 1, 0], [0, 0, 0, 1]])
    for a, b in zip(scene.frames, turned.frames):
        np.testing.assert_allclose(b.pose, M @ a.pose, atol=1e-12)
        assert b.color_path == a.color_path and b.boxes2d == a.boxes2d
    want = box_corners(scene.gt_boxes()[0]) @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(box_corners(turned.gt_boxes()[0]), want, atol=1e-9)
    assert turned.root is None  # world-frame files of the original are not mixed in


def _jpeg_with_orientation(image: np.ndarray, orientation: int) -> bytes:
    """``image`` (H, W, 3) RGB as a JPEG whose EXIF says to turn it (6: a quarter turn)."""
    import io

    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=95, exif=exif.tobytes())
    return buf.getvalue()


def test_exif_orientation_is_ignored_so_decoded_size_is_the_checked_size(tmp_path):
    # a phone JPEG stored 320x240 with orientation 6 (display: 240 wide, 320 high); OpenCV's
    # default decode would turn it, leaving the boxes' check and K on the stored grid
    root = _scene(tmp_path)
    color = root / "color" / "0.jpg"
    stored = read_scene(root).frames[0].color()
    tagged = _jpeg_with_orientation(stored, 6)
    assert cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (320, 240)
    color.write_bytes(tagged)
    frame = read_scene(root).frames[0]
    img = frame.color()
    assert frame.image_size == (320, 240)
    assert img.shape == (240, 320, 3)
    untagged = cv2.imdecode(np.frombuffer(_jpeg_with_orientation(stored, 1), np.uint8),
                            cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(img, untagged)
