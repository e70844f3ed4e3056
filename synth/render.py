"""Ray-cast rendering of a synthetic scene: colour, depth and the visible-instance mask.

One primary ray per pixel centre is cast with Embree (see ``synth._raycast``); everything else
is vectorised numpy over the pixels: the hit point and depth from the hit triangle's plane, a
procedural texture looked up in the object's own frame, Lambertian shading from the face normal
under one or two point lights (with hard shadows from the first) plus ambient, a vignette, and
Gaussian sensor noise. No OpenGL.

The stages are public so that another style can shade and expose differently and reuse the
rest: ``trace_view`` (rays, hits, per-pixel face attributes), ``shadow_mask``, ``albedo``;
``render_frame`` is the classic shading and sensor on top of them.

Depth is the z coordinate in the camera frame (what a depth sensor reports), metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from synth._raycast import RayCaster
from synth.layout import PlacedObject
from synth.materials import TEXTURE_SIZE, Material
from synth.room import Room


@dataclass(frozen=True, eq=False)
class MaterialTable:
    """All materials of a scene, stacked for vectorised shading.

    color, color2: (M, 3) float32 RGB in [0, 1]; texture: (M,) int32 bank index;
    scale: (M,) float32 tiles per metre; offset: (2, M) float32 (u, v) shift in tiles.
    """

    color: np.ndarray
    color2: np.ndarray
    texture: np.ndarray
    scale: np.ndarray
    offset: np.ndarray

    @classmethod
    def from_materials(cls, materials: Sequence[Material]) -> MaterialTable:
        return cls(
            color=np.array([m.color for m in materials], dtype=np.float32).reshape(-1, 3),
            color2=np.array([m.color2 for m in materials], dtype=np.float32).reshape(-1, 3),
            texture=np.array([m.texture for m in materials], dtype=np.int32),
            scale=np.array([m.scale for m in materials], dtype=np.float32),
            offset=np.ascontiguousarray(
                np.array([m.offset for m in materials], dtype=np.float32).reshape(-1, 2).T
            ),
        )


# Rows of SceneGeometry.face_shading (one column per face).
_N = slice(0, 3)  # unit normal, world frame
_TU = slice(3, 7)  # texel u = TU[:3] . p + TU[3]
_TV = slice(7, 11)  # texel v = TV[:3] . p + TV[3]
_C1 = slice(11, 14)  # albedo where the texture is 0
_C2 = slice(14, 17)  # albedo where the texture is 1
_TEX = 17  # flat offset of the face's texture in the bank
_SHADING_COLUMNS = 18


@dataclass(frozen=True, eq=False)
class SceneGeometry:
    """Every surface of a scene (room and objects) in one mesh, with per-face attributes.

    vertices: (V, 3) float64 world frame, metres; faces: (F, 3) int64.
    face_object: (F,) int16 object id (0 = the room).
    face_shading: (18, F) float32, one column per face so a pixel needs one gather: the unit
        normal (world frame), two affine maps from a world point (metres) to texel coordinates
        (u, v) -- the point's coordinates in its owner's own frame picked by the face's
        orientation, times the material's tiles per metre, plus its offset -- the two albedo
        colours (RGB in [0, 1]) and the flat offset of the material's texture in the bank.
    texture_size: side S of the bank's textures the texel maps are scaled for.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    face_shading: np.ndarray
    texture_size: int
    caster: RayCaster

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit face normals, world frame."""
        return self.face_shading[_N].T


@dataclass(frozen=True)
class Lighting:
    """Scene lighting and sensor model.

    positions: (L, 3) float64 point lights, world frame, metres; intensity: (L,) float64;
    falloff: distance (metres) at which a light's irradiance halves; ambient: uniform term;
    tint: (3,) RGB of the light; shadows: hard shadows from the first light;
    noise_sigma: std of Gaussian pixel noise on [0, 1] values; vignette: darkening at corners.
    """

    positions: np.ndarray
    intensity: np.ndarray
    falloff: float = 2.5
    ambient: float = 0.3
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shadows: bool = True
    noise_sigma: float = 0.01
    vignette: float = 0.15


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered view.

    image: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres along the camera z axis
    (0 = nothing hit); instance: (H, W) int16 object id seen at each pixel (0 = room, -1 none).
    """

    image: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


def sample_lighting(rng: np.random.Generator, room: Room) -> Lighting:
    """Draw light intensities, colour temperature and sensor noise for a room's lamps."""
    n = len(room.lights)
    warm = float(rng.uniform(-1, 1))
    tint = (1.0 + 0.06 * warm, 1.0, 1.0 - 0.08 * warm)
    return Lighting(
        positions=room.lights.copy(),
        intensity=rng.uniform(0.8, 1.1, n) / np.sqrt(n),
        falloff=float(rng.uniform(2.2, 3.2)),
        ambient=float(rng.uniform(0.25, 0.4)),
        tint=tint,
        noise_sigma=float(rng.uniform(0.006, 0.014)),
        vignette=float(rng.uniform(0.05, 0.25)),
    )


def build_geometry(
    room: Room, objects: Sequence[PlacedObject], texture_size: int = TEXTURE_SIZE
) -> SceneGeometry:
    """Concatenate the room and the placed objects into one renderable mesh."""
    parts = [
        (
            room.vertices,
            room.faces,
            room.face_material,
            room.materials,
            0,
            0.0,
            np.zeros(3),
            room.vertices,
        )
    ]
    for o in objects:
        parts.append(
            (
                o.shape.vertices,
                o.shape.faces,
                o.shape.face_material,
                o.shape.materials,
                o.id,
                o.yaw,
                o.position,
                o.world_vertices(),
            )
        )
    verts, faces, owners, rows = [], [], [], []
    count = 0
    S = float(texture_size)
    for local_v, f, face_mat, mats, oid, yaw, origin, world_v in parts:
        table = MaterialTable.from_materials(mats)
        local_n = _face_normals(local_v, f)
        axis = np.argmax(np.abs(local_n), axis=1)  # (F,)
        c, s_ = np.cos(yaw), np.sin(yaw)
        Rt = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])  # world -> own frame
        u_row = np.where(axis == 0, 1, 0)  # own-frame coordinate that is u: y if axis x else x
        v_row = np.where(axis == 2, 1, 2)  # and v: y if axis z else z
        m = face_mat.astype(np.int64)
        scale = table.scale[m].astype(np.float64) * S  # texels per metre
        row = np.zeros((len(f), _SHADING_COLUMNS))
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        row[:, _N] = local_n @ R.T
        for cols, sel, off in ((_TU, u_row, table.offset[0]), (_TV, v_row, table.offset[1])):
            a = Rt[sel] * scale[:, None]  # (F, 3)
            row[:, cols.start : cols.start + 3] = a
            row[:, cols.start + 3] = off[m] * S - a @ np.asarray(origin, dtype=np.float64)
        row[:, _C1] = table.color[m]
        row[:, _C2] = table.color2[m]
        row[:, _TEX] = table.texture[m] * S * S
        verts.append(world_v)
        faces.append(f + count)
        count += len(world_v)
        owners.append(np.full(len(f), oid, dtype=np.int16))
        rows.append(row)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    return SceneGeometry(
        vertices=V,
        faces=F,
        face_object=np.concatenate(owners),
        face_shading=np.ascontiguousarray(np.concatenate(rows).T, dtype=np.float32),
        texture_size=int(texture_size),
        caster=RayCaster(V, F),
    )


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera-frame directions through every pixel centre, row-major.

    K: (3, 3) intrinsics; size: (width, height). Returns (H * W, 3) float64 with z = 1, so the
    ray parameter of a hit equals its depth (camera z), metres.
    """
    width, height = size
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x.ravel(), y.ravel(), np.ones(width * height)], axis=1)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Per-pixel constants of one camera, computed once per scene.

    K: (3, 3) float64; size: (width, height); rays: (H * W, 3) float32 pixel_rays and
    rays_t: (3, H * W) float32 the same, one row per axis; radius2: (H * W,) float32 squared
    distance from the image centre in half-widths (for the vignette).
    """

    K: np.ndarray
    size: tuple[int, int]
    rays: np.ndarray
    rays_t: np.ndarray
    radius2: np.ndarray

    @classmethod
    def create(cls, K: np.ndarray, size: tuple[int, int]) -> CameraModel:
        width, height = size
        uu = (np.arange(width) + 0.5 - width / 2) / (width / 2)
        vv = (np.arange(height) + 0.5 - height / 2) / (width / 2)
        r2 = (uu[None, :] ** 2 + vv[:, None] ** 2).ravel().astype(np.float32)
        rays = pixel_rays(K, size).astype(np.float32)
        return cls(
            np.asarray(K, dtype=np.float64),
            (int(width), int(height)),
            rays,
            np.ascontiguousarray(rays.T),
            r2,
        )


_GAMMA_STEPS = 4096
_GAMMA_LUT = np.clip(
    np.round((np.arange(_GAMMA_STEPS) / (_GAMMA_STEPS - 1)) ** (1 / 1.3) * 255), 0, 255
).astype(np.uint8)


def noise_buffer(rng: np.random.Generator, camera: CameraModel) -> np.ndarray:
    """Standard-normal samples, (4 * H * W * 3,) float32, from which each frame of a scene takes
    a random window of sensor noise (cheaper than drawing fresh samples per frame)."""
    width, height = camera.size
    return rng.standard_normal(4 * width * height * 3, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class SurfaceHits:
    """What the primary rays of one view hit: one entry per pixel, row-major (P = H * W).

    hit: (P,) bool; tri: (P,) int64 hit triangle (0 where nothing is hit); depth: (P,) float32
    camera z, metres (0 = nothing hit); direction: three (P,) float32 world-frame ray
    directions (camera-z component 1); point: three (P,) float32 world-frame hit points;
    normal: three (P,) float32 unit face normals turned to face the camera; rows: (18, P)
    float32 the hit faces' ``face_shading`` columns.
    """

    hit: np.ndarray
    tri: np.ndarray
    depth: np.ndarray
    direction: tuple[np.ndarray, np.ndarray, np.ndarray]
    point: tuple[np.ndarray, np.ndarray, np.ndarray]
    normal: tuple[np.ndarray, np.ndarray, np.ndarray]
    rows: np.ndarray

    def instance(self, geom: SceneGeometry, size: tuple[int, int]) -> np.ndarray:
        """(H, W) int16 owner id seen at each pixel (``geom.face_object``; -1 = nothing)."""
        width, height = size
        ids = np.where(self.hit, geom.face_object[self.tri], np.int16(-1)).astype(np.int16)
        return ids.reshape(height, width)


def trace_view(geom: SceneGeometry, camera: CameraModel, pose: np.ndarray) -> SurfaceHits:
    """Cast one primary ray per pixel centre of ``camera`` from ``pose`` (4, 4) float64
    camera-to-world (OpenCV axes) and gather the hit faces' shading attributes."""
    R = pose[:3, :3].astype(np.float32)
    origin = pose[:3, 3]
    # World directions of the pixel rays (camera-z component 1), one row per axis. Written out
    # rather than a matmul: BLAS threads would fight the worker processes for the cores.
    rx, ry, rz = camera.rays_t
    dx, dy, dz = (R[i, 0] * rx + R[i, 1] * ry + R[i, 2] * rz for i in range(3))  # (P,) each
    d = np.stack([dx, dy, dz], axis=1)  # (P, 3) float32 for the ray caster
    tri, t = geom.caster.first_hit(np.broadcast_to(origin, d.shape), d)
    hit = tri >= 0
    ti = np.maximum(tri, 0)
    t = np.where(hit, t, np.float32(0.0))
    o32 = origin.astype(np.float32)
    px, py, pz = o32[0] + dx * t, o32[1] + dy * t, o32[2] + dz * t  # hit points, world, metres
    rows = np.take(geom.face_shading, ti, axis=1)  # (18, P): one gather per pixel
    nx, ny, nz = rows[0], rows[1], rows[2]
    flip = np.where(nx * dx + ny * dy + nz * dz > 0, np.float32(-1.0), np.float32(1.0))
    nx, ny, nz = nx * flip, ny * flip, nz * flip  # now facing the camera
    return SurfaceHits(hit, ti, t, (dx, dy, dz), (px, py, pz), (nx, ny, nz), rows)


def shadow_mask(
    geom: SceneGeometry, hits: SurfaceHits, light: np.ndarray, select: np.ndarray | None = None
) -> np.ndarray:
    """Whether the segment from each hit point (lifted 1 mm off its surface) to the point
    ``light`` (3,) world frame, metres, is blocked: (P,) bool, or (len(select),) bool for the
    pixel indices ``select`` only."""
    px, py, pz = hits.point
    nx, ny, nz = hits.normal
    if select is not None:
        px, py, pz, nx, ny, nz = (a[select] for a in (px, py, pz, nx, ny, nz))
    lp = np.asarray(light, dtype=np.float32)
    lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
    eps = np.float32(1e-3)
    start = np.stack([px + eps * nx, py + eps * ny, pz + eps * nz], axis=1)
    seg = np.stack([lx, ly, lz], axis=1)
    return geom.caster.occluded(start, seg)


def render_frame(
    geom: SceneGeometry,
    textures: np.ndarray,
    lighting: Lighting,
    camera: CameraModel,
    pose: np.ndarray,
    rng: np.random.Generator,
    noise: np.ndarray | None = None,
) -> RenderedFrame:
    """Render one view.

    textures: (T, S, S) float32 bank of make_texture_bank (S a power of two);
    camera: intrinsics and image size; pose: (4, 4) float64 camera-to-world (OpenCV axes);
    rng: draws the sensor noise, or its window in ``noise`` (a noise_buffer) when given.
    """
    check_bank(geom, textures)
    width, height = camera.size
    hits = trace_view(geom, camera, pose)
    hit, t = hits.hit, hits.depth
    px, py, pz = hits.point
    nx, ny, nz = hits.normal

    light = np.float32(lighting.ambient) * (np.float32(0.8) + np.float32(0.2) * nz)
    inv_f2 = np.float32(1.0 / lighting.falloff**2)
    for k, (lp, li) in enumerate(zip(lighting.positions.astype(np.float32), lighting.intensity)):
        lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
        dist2 = lx * lx + ly * ly + lz * lz
        lit = np.maximum((nx * lx + ny * ly + nz * lz) / np.sqrt(dist2), np.float32(0.0))
        if k == 0 and lighting.shadows:
            lit[shadow_mask(geom, hits, lp)] = 0.0
        light += np.float32(li) * lit / (np.float32(1.0) + dist2 * inv_f2)
    if lighting.vignette > 0:
        light *= np.float32(1.0) - np.float32(lighting.vignette * 0.5) * camera.radius2
    light *= hit
    color = albedo(hits.rows, textures, px, py, pz)  # (3, P)
    color *= light * np.asarray(lighting.tint, dtype=np.float32)[:, None]
    if lighting.noise_sigma > 0:
        n = color.size
        if noise is not None and len(noise) >= 2 * n:
            at = int(rng.integers(0, len(noise) - n))
            sample = noise[at : at + n].reshape(color.shape)
        else:
            sample = rng.standard_normal(color.shape, dtype=np.float32)
        color += sample * np.float32(lighting.noise_sigma)
    idx = np.clip(color.T * np.float32(_GAMMA_STEPS - 1), 0, _GAMMA_STEPS - 1).astype(np.int32)
    image = _GAMMA_LUT[idx].reshape(height, width, 3)
    return RenderedFrame(
        image=image,
        depth=t.reshape(height, width),
        instance=hits.instance(geom, camera.size),
    )


def check_bank(geom: SceneGeometry, textures: np.ndarray) -> None:
    """ValueError unless ``textures`` (T, S, S) has the texel size ``geom`` was built for."""
    if textures.shape[-1] != geom.texture_size:
        raise ValueError(
            f"texture bank of {textures.shape[-1]} texels, geometry built for {geom.texture_size}"
        )


def albedo(
    rows: np.ndarray, textures: np.ndarray, px: np.ndarray, py: np.ndarray, pz: np.ndarray
) -> np.ndarray:
    """Textured albedo (3, n) float32 of hit points (px, py, pz) (n,) on faces whose
    face_shading columns are ``rows`` (18, n)."""
    size = textures.shape[-1]
    tu = rows[3] * px + rows[4] * py + rows[5] * pz + rows[6]
    tv = rows[7] * px + rows[8] * py + rows[9] * pz + rows[10]
    iu = np.floor(tu).astype(np.int32) & (size - 1)
    iv = np.floor(tv).astype(np.int32) & (size - 1)
    flat = rows[_TEX].astype(np.int32) + iv * size + iu
    tex = np.take(textures.reshape(-1), flat)  # (n,)
    c1 = rows[_C1]
    return c1 + (rows[_C2] - c1) * tex


def visible_boxes(
    instance: np.ndarray, min_pixels: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D boxes of the objects seen in an instance mask.

    instance: (H, W) integer object ids (<= 0 = not an object). An object is kept when at
    least ``min_pixels`` of its pixels are visible. Returns ids (M,) int64 ascending,
    boxes (M, 4) float64 ``[x0, y0, x1, y1]`` pixel edges (pixel (u, v) covers
    [u, u+1) x [v, v+1), so x1 = last column + 1), and pixel counts (M,) int64.
    """
    ids, counts = visible_ids(instance, min_pixels)
    boxes = np.zeros((len(ids), 4))
    for i, k in enumerate(ids):
        mask = instance == k
        cols = np.flatnonzero(mask.any(axis=0))
        rows = np.flatnonzero(mask.any(axis=1))
        boxes[i] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return ids, boxes, counts


def visible_ids(instance: np.ndarray, min_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """The objects of an instance mask that get a 2D box (:func:`visible_boxes`' rule): ids
    (M,) int64 ascending with at least ``min_pixels`` (and 1) visible pixels, and those pixel
    counts (M,) int64."""
    counts = np.bincount(np.maximum(instance.ravel().astype(np.int64), 0))
    counts[0] = 0
    ids = np.flatnonzero(counts >= max(min_pixels, 1))
    return ids.astype(np.int64), counts[ids].astype(np.int64)
