"""The camera sensor of a broad scene: from linear radiance to an 8-bit frame.

Per frame, in this order: vignetting; auto-exposure (a gain that brings the mean luminance
to a target, smoothed over frames, biased by an exposure compensation); white balance (a
partial correction of the light's colour, with an error); motion blur along the image motion
of the scan (a shutter open for a fraction of the frame interval); sensor noise (read noise,
and shot noise growing with the luminance); saturation; a tone curve per channel (highlight
shoulder, gamma, contrast, lift, a colour grade); and, for some scenes, a JPEG round trip at
a low quality. The depth map and the instance mask are untouched: only the colour image is
degraded.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from synth.broad.parts import u
from synth.render import CameraModel

LUT_STEPS = 4096
LUT_RANGE = 3.0
"""Linear values mapped by the tone curve: [0, LUT_RANGE] (above clips to white)."""
MAX_BLUR_PX = 6
"""Longest motion blur streak, pixels."""


@dataclass(frozen=True)
class Sensor:
    """A scene's camera settings.

    exposure_ev: exposure compensation, stops; target: mean linear luminance auto-exposure
    aims for; adapt: weight of the previous frame's gain (log domain, 0 = instant);
    white_balance: (3,) RGB gains; saturation: 1 = unchanged; gamma: display gamma;
    contrast: S-curve blend in [0, 1]; lift: black level in [0, 1]; shoulder: linear value
    that maps to white; grade: (3,) RGB gains after the curve; vignette: darkening at the
    corners; read_noise, shot_noise: std of the read noise and the variance per unit signal
    of the shot noise; shutter: fraction of the frame interval the shutter is open (motion
    blur); jpeg_quality: 1-100 for a JPEG round trip, 0 for none.
    """

    exposure_ev: float
    target: float
    adapt: float
    white_balance: tuple[float, float, float]
    saturation: float
    gamma: float
    contrast: float
    lift: float
    shoulder: float
    grade: tuple[float, float, float]
    vignette: float
    read_noise: float
    shot_noise: float
    shutter: float
    jpeg_quality: int

    @functools.cached_property
    def lut(self) -> np.ndarray:
        """(3 * LUT_STEPS,) uint8 tone curve of each channel, one after the other."""
        x = np.arange(LUT_STEPS) / (LUT_STEPS - 1) * LUT_RANGE
        y = np.clip(x * (1 + x / self.shoulder**2) / (1 + x), 0, 1)  # 1 at x = shoulder
        y = y ** (1 / self.gamma)
        y = (1 - self.contrast) * y + self.contrast * y * y * (3 - 2 * y)
        y = self.lift + (1 - self.lift) * y
        out = np.stack([np.clip(y * g, 0, 1) for g in self.grade])
        return np.round(out * 255).astype(np.uint8).reshape(-1)


def sample_sensor(rng: np.random.Generator, light_color: np.ndarray) -> Sensor:
    """Draw a scene's sensor; ``light_color`` (3,) RGB of the scene's light, which the white
    balance partly corrects."""
    strength = u(rng, 0.5, 1.0)
    wb = (1.0 / np.maximum(light_color, 0.05)) ** strength * rng.uniform(0.94, 1.06, 3)
    wb = wb / wb[1]
    grade = rng.uniform(0.95, 1.05, 3)
    return Sensor(
        exposure_ev=u(rng, -0.5, 0.5),
        target=u(rng, 0.24, 0.42),
        adapt=u(rng, 0.3, 0.85),
        white_balance=(float(wb[0]), float(wb[1]), float(wb[2])),
        saturation=u(rng, 0.6, 1.35),
        gamma=u(rng, 1.4, 2.2),
        contrast=u(rng, 0.1, 0.7),
        lift=u(rng, 0.0, 0.06),
        shoulder=u(rng, 1.2, 3.0),
        grade=(float(grade[0]), float(grade[1]), float(grade[2])),
        vignette=u(rng, 0.0, 0.6),
        read_noise=u(rng, 0.002, 0.02),
        shot_noise=u(rng, 0.0, 0.004),
        shutter=u(rng, 0.0, 0.25) if rng.random() < 0.6 else 0.0,
        jpeg_quality=int(rng.integers(30, 86)) if rng.random() < 0.5 else 0,
    )


def auto_gain(radiance: np.ndarray, sensor: Sensor, previous: float | None) -> float:
    """Exposure gain of a frame of linear ``radiance`` (3, P): the target over the mean
    luminance (of every 7th pixel), times 2^EV, blended in the log domain with ``previous``
    (None for the first frame), within [0.2, 8]."""
    sub = radiance[:, ::7]
    mean = float(0.2126 * sub[0].mean() + 0.7152 * sub[1].mean() + 0.0722 * sub[2].mean())
    gain = sensor.target / max(mean, 1e-4) * 2.0**sensor.exposure_ev
    if previous is not None:
        gain = float(np.exp(sensor.adapt * np.log(previous) + (1 - sensor.adapt) * np.log(gain)))
    return float(np.clip(gain, 0.2, 8.0))


def blur_streak(
    K: np.ndarray, pose_prev: np.ndarray, pose: np.ndarray, depth: float, shutter: float
) -> tuple[float, float]:
    """Motion blur streak (dx, dy) pixels of a frame: where the point seen at the principal
    point of the previous frame, ``depth`` metres away, moves in this frame, times the
    shutter fraction; at most MAX_BLUR_PX long."""
    p = pose_prev[:3, :3] @ np.array([0.0, 0.0, depth]) + pose_prev[:3, 3]
    c = pose[:3, :3].T @ (p - pose[:3, 3])
    if c[2] <= 0.05:
        return 0.0, 0.0
    dx = (K[0, 0] * c[0] / c[2]) * shutter
    dy = (K[1, 1] * c[1] / c[2]) * shutter
    n = float(np.hypot(dx, dy))
    if n > MAX_BLUR_PX:
        dx, dy = dx * MAX_BLUR_PX / n, dy * MAX_BLUR_PX / n
    return float(dx), float(dy)


def motion_blur(img: np.ndarray, streak: tuple[float, float]) -> np.ndarray:
    """Average of copies of ``img`` (3, H, W) float32 shifted along ``streak`` (dx, dy)
    pixels, centred on the frame's own position; edges clamp."""
    dx, dy = streak
    steps = int(np.ceil(max(abs(dx), abs(dy))))
    if steps < 1:
        return img
    m = steps
    pad = np.pad(img, ((0, 0), (m, m), (m, m)), mode="edge")
    _, h, w = img.shape
    out = np.zeros_like(img)
    for k in range(steps + 1):
        f = k / steps - 0.5
        sx, sy = int(round(f * dx)), int(round(f * dy))
        out += pad[:, m + sy : m + sy + h, m + sx : m + sx + w]
    out *= np.float32(1.0 / (steps + 1))
    return out


def develop(
    radiance: np.ndarray,
    sensor: Sensor,
    camera: CameraModel,
    gain: float,
    streak: tuple[float, float],
    rng: np.random.Generator,
    noise: np.ndarray,
) -> np.ndarray:
    """Turn linear radiance (3, P) float32 of one frame into its (H, W, 3) uint8 RGB image,
    with this frame's exposure ``gain`` and blur ``streak``; ``noise`` is a noise_buffer from
    which a random window is taken (``rng`` picks it)."""
    width, height = camera.size
    if sensor.vignette > 0:
        factor = np.float32(1.0) - np.float32(sensor.vignette * 0.5) * camera.radius2
        factor *= np.float32(gain)
        c = radiance * factor[None]
    else:
        c = radiance * np.float32(gain)
    c *= np.asarray(sensor.white_balance, dtype=np.float32)[:, None]
    if streak != (0.0, 0.0):
        c = motion_blur(c.reshape(3, height, width), streak).reshape(3, -1)
    lum = np.float32(0.2126) * c[0] + np.float32(0.7152) * c[1] + np.float32(0.0722) * c[2]
    n = c.size
    at = int(rng.integers(0, len(noise) - n))
    # read noise plus shot noise whose variance grows with the pixel's luminance
    sigma = np.sqrt(
        np.float32(sensor.read_noise**2)
        + np.float32(sensor.shot_noise) * np.maximum(lum, np.float32(0.0))
    )
    c += noise[at : at + n].reshape(c.shape) * sigma[None]
    if sensor.saturation != 1.0:  # about the (noise-free) luminance
        c -= lum[None]
        c *= np.float32(sensor.saturation)
        c += lum[None]
    scale = np.float32((LUT_STEPS - 1) / LUT_RANGE)
    idx = np.clip(c.T * scale, 0, LUT_STEPS - 1).astype(np.int32)  # (P, 3)
    idx += np.array([0, LUT_STEPS, 2 * LUT_STEPS], dtype=np.int32)
    image = sensor.lut[idx].reshape(height, width, 3)
    if sensor.jpeg_quality:
        image = jpeg_round_trip(image, sensor.jpeg_quality)
    return image


def jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` (H, W, 3) uint8 RGB encoded as JPEG at ``quality`` (1-100) and decoded."""
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise ValueError(f"cannot JPEG-encode a {image.shape} image")
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if decoded is None:
        raise ValueError(f"cannot JPEG-decode a {image.shape} image")
    return np.ascontiguousarray(decoded[:, :, ::-1])
