"""The broad look: texture bank, light colour, shading with shadows, and the sensor model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from synth.broad.look import BroadLighting, kelvin_rgb, shade
from synth.broad.room import make_broad_room
from synth.broad.sensor import (
    LUT_STEPS,
    MAX_BLUR_PX,
    auto_gain,
    blur_streak,
    develop,
    jpeg_round_trip,
    motion_blur,
    sample_sensor,
)
from synth.broad.textures import TEXTURE_FAMILIES, make_broad_bank
from synth.camera import look_rotation, make_intrinsics
from synth.layout import PlacedObject
from synth.render import CameraModel, build_geometry, noise_buffer, trace_view
from synth.shapes import MeshBuilder


def test_broad_bank_is_bounded_varied_and_validated():
    bank = make_broad_bank(np.random.default_rng(0), size=64)
    assert bank.shape == (len(TEXTURE_FAMILIES), 64, 64) and bank.dtype == np.float32
    assert bank.min() >= 0 and bank.max() <= 1
    assert (bank.reshape(len(bank), -1).std(axis=1) > 0.02).all(), "no flat texture"
    other = make_broad_bank(np.random.default_rng(1), size=64)
    assert not np.array_equal(bank, other)
    with pytest.raises(ValueError, match="power of two"):
        make_broad_bank(np.random.default_rng(0), size=96)


def test_colour_temperature_runs_from_warm_to_cool():
    warm, day, cool = kelvin_rgb(2700), kelvin_rgb(6500), kelvin_rgb(9000)
    assert warm.max() == pytest.approx(1.0) and warm[0] > warm[1] > warm[2]
    assert day.min() > 0.9, "daylight is near white"
    assert cool[2] >= cool[0], "above 6600 K blue leads"
    blues = [kelvin_rgb(k)[2] for k in range(2000, 7000, 500)]
    assert np.all(np.diff(blues) >= 0)


def _box_scene(light_z: float = 2.2):
    """A rectangular broad room with one box in the middle and a camera looking at it."""
    room = make_broad_room(np.random.default_rng(5), kind="mixed", shape="rectangle")
    Lx, Ly, H = room.room.size
    b = MeshBuilder()
    b.box((0.6, 0.6, 0.6), (0, 0, 0.3), 0)
    from synth.broad.materials import solid

    shape = b.build("cabinet", "test", [solid((0.8, 0.8, 0.8))])
    obj = PlacedObject(1, shape, np.array([Lx / 2, Ly / 2, 0.0]), 0.0)
    geom = build_geometry(room.room, [obj])
    size = (96, 72)
    K = make_intrinsics(size, 60.0)
    pose = np.eye(4)
    pose[:3, :3] = look_rotation(np.array([0.0]), np.array([-0.6]), np.array([0.0]))[0]
    pose[:3, 3] = [Lx / 2 - 1.8, Ly / 2, 1.5]
    camera = CameraModel.create(K, size)
    return room, geom, camera, pose, size


def _lighting(kelvin: float, key: int, position) -> BroadLighting:
    return BroadLighting(
        positions=np.array([position], dtype=np.float64),
        group=np.array([0]),
        intensity=np.array([1.0]),
        colors=np.stack([kelvin_rgb(kelvin)] * 3),
        kelvin=np.full(3, kelvin),
        falloff=3.0,
        ambient=np.full(3, 0.05),
        key=key,
    )


def test_shading_casts_the_key_lights_shadow_and_takes_its_colour():
    room, geom, camera, pose, size = _box_scene()
    Lx, Ly, _ = room.room.size
    bank = make_broad_bank(np.random.default_rng(0), size=128)
    hits = trace_view(geom, camera, pose)
    above_front = (Lx / 2 - 0.2, Ly / 2, 2.2)  # the box shadows the floor behind it
    lit = shade(geom, hits, bank, _lighting(4000, -1, above_front), size)
    shadowed = shade(geom, hits, bank, _lighting(4000, 0, above_front), size)
    assert lit.shape == (3, size[0] * size[1]) and lit.dtype == np.float32
    assert (shadowed <= lit + 1e-6).all(), "shadows only remove light"
    dark = shadowed.sum(axis=0) < 0.5 * lit.sum(axis=0)
    assert 0.01 < dark.mean() < 0.5, dark.mean()
    warm = shade(geom, hits, bank, _lighting(2700, -1, above_front), size)
    cool = shade(geom, hits, bank, _lighting(9000, -1, above_front), size)
    assert warm[0].sum() / warm[2].sum() > 1.5 * cool[0].sum() / cool[2].sum()


def test_sensor_tone_curve_is_monotone_and_exposure_tracks_brightness():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = sample_sensor(rng, np.array([1.0, 0.9, 0.7]))
        lut = s.lut.reshape(3, LUT_STEPS).astype(int)
        assert (np.diff(lut, axis=1) >= 0).all()
        assert lut[:, 0].max() <= 0.07 * 255 + 1 and lut[:, -1].min() >= 230
        assert s.white_balance[2] > s.white_balance[0], "a warm light is balanced towards blue"
    radiance = np.full((3, 1000), 0.2, dtype=np.float32)
    g1 = auto_gain(radiance, s, None)
    g2 = auto_gain(radiance * 2, s, None)
    assert g1 == pytest.approx(2 * g2, rel=1e-5)
    blended = auto_gain(radiance * 2, dataclasses.replace(s, adapt=0.5), g1)
    assert g2 < blended < g1


def test_develop_degrades_only_the_colour_as_its_settings_say():
    rng = np.random.default_rng(1)
    size = (64, 48)
    camera = CameraModel.create(make_intrinsics(size, 60.0), size)
    noise = noise_buffer(rng, camera)
    base = sample_sensor(rng, np.ones(3))
    clean = dataclasses.replace(
        base,
        read_noise=0.0,
        shot_noise=0.0,
        vignette=0.0,
        jpeg_quality=0,
        saturation=1.0,
        white_balance=(1.0, 1.0, 1.0),
    )
    radiance = np.zeros((3, size[0] * size[1]), dtype=np.float32)
    radiance[:, : radiance.shape[1] // 2] = 0.6
    img = develop(radiance, clean, camera, 1.0, (0.0, 0.0), rng, noise)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert len(np.unique(img)) <= 6, "no noise, no blur: two flat levels"
    noisy = develop(
        radiance, dataclasses.replace(clean, read_noise=0.02), camera, 1.0, (0.0, 0.0), rng, noise
    )
    assert len(np.unique(noisy)) > 20
    dim = develop(
        radiance, dataclasses.replace(clean, vignette=0.6), camera, 1.0, (0.0, 0.0), rng, noise
    )
    assert dim[0, 0].mean() < img[0, 0].mean(), "vignetting darkens the corners"
    jpg = jpeg_round_trip(img, 30)
    assert jpg.shape == img.shape and not np.array_equal(jpg, img)
    assert abs(float(jpg.mean()) - float(img.mean())) < 3


def test_motion_blur_smears_along_the_streak_and_keeps_the_mean():
    img = np.zeros((3, 20, 40), dtype=np.float32)
    img[:, :, 20:] = 1.0
    out = motion_blur(img, (6.0, 0.0))
    row = out[0, 10]
    assert 0 < row[18] < 1 and 0 < row[22] < 1, "the edge spreads over the streak"
    assert row[10] == 0 and row[30] == 1
    np.testing.assert_allclose(out.mean(), img.mean(), atol=0.02)
    np.testing.assert_array_equal(motion_blur(img, (0.0, 0.0)), img)


def test_blur_streak_follows_the_camera_motion_and_is_bounded():
    K = make_intrinsics((320, 240), 60.0)
    pose = np.eye(4)
    pose[:3, :3] = look_rotation(np.array([0.0]), np.array([0.0]), np.array([0.0]))[0]
    assert blur_streak(K, pose, pose, 2.0, 0.2) == (0.0, 0.0)
    moved = pose.copy()
    moved[:3, 3] = [0.0, -0.05, 0.0]  # 5 cm to the camera's right (world -y)
    dx, dy = blur_streak(K, pose, moved, 2.0, 0.2)
    assert dx < 0 and abs(dy) < 1e-9, "the scene slides left in the image"
    far = pose.copy()
    far[:3, 3] = [0.0, -1.0, 0.0]
    assert np.hypot(*blur_streak(K, pose, far, 2.0, 1.0)) == pytest.approx(MAX_BLUR_PX)
