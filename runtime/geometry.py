"""Point geometry glue: a surface normal and a viewing direction for every scattered point.

The aggregated image features of a point (mean and variance over views) say what the point
looks like, not which way its surface faces nor from where it was seen; under a world frame of
arbitrary yaw (FORMAT.md) the backbone then has only the pattern of occupied voxels to tell a
chair's back from its seat. These six channels give it that direction explicitly. Both are
vectors in the world frame, so they turn with it: ``point_geometry(R p) = R point_geometry(p)``
for a rotation about z (a test holds it), which is what lets training rotate cached points and
their geometry instead of recomputing it. Torch-free.
"""

from __future__ import annotations

import math

import numpy as np

from runtime._jit import kernel

__all__ = ["CANONICAL_YAW_STEP", "CENTROID_CELL", "EIGEN_GAP", "GEOMETRY_CHANNELS",
           "canonical_yaw", "centroid_offsets", "frame_yaw", "least_eigenvectors",
           "neighbour_scatter", "point_geometry", "rotate_geometry", "scatter_matrices"]

GEOMETRY_CHANNELS = 6
"""normal (3) then viewing direction (3), unit vectors, world frame."""


def point_geometry(
    points: np.ndarray, frame: np.ndarray, poses: np.ndarray, knn: np.ndarray
) -> np.ndarray:
    """Normals and viewing directions of scattered points.

    points: (P, 3) float world, metres; frame: (P,) int source frame of each point, -1 for
    points from no frame (grid points: they look from the mean camera centre); poses: (F, 4, 4)
    camera-to-world; knn: (P, K) int64 neighbour indices (self first) from
    ``runtime.sampling.knn_graph``.

    Returns (P, 6) float32: the unit normal of the plane fitted to each point's K neighbours
    (the covariance's least eigenvector), turned to face the camera, then the unit vector from
    the point to that camera. A point whose neighbours are all one point gets normal (0, 0, 0).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    if n == 0:
        return np.zeros((0, GEOMETRY_CHANNELS), np.float32)
    cov6 = neighbour_scatter(pts, np.asarray(knn, dtype=np.int64).reshape(n, -1))
    normal = least_eigenvectors(cov6)
    degenerate = np.abs(cov6[:, :3]).sum(1) + 2 * np.abs(cov6[:, 3:]).sum(1) < 1e-12
    centres = np.asarray(poses, dtype=np.float64)[:, :3, 3]  # (F, 3)
    fr = np.asarray(frame, dtype=np.int64).reshape(n)
    cam = np.where((fr >= 0)[:, None], centres[np.clip(fr, 0, len(centres) - 1)],
                   centres.mean(axis=0))  # (P, 3)
    view = cam - pts
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
    normal *= np.where((normal * view).sum(axis=1, keepdims=True) < 0, -1.0, 1.0)
    normal[degenerate] = 0.0
    return np.concatenate([normal, view], axis=1).astype(np.float32)


def scatter_matrices(centred: np.ndarray) -> np.ndarray:
    """The six distinct entries ``xx yy zz xy xz yz`` (P, 6) of each point's scatter matrix,
    from its neighbours' offsets to their mean (P, K, 3)."""
    return _scatter6(centred[..., 0], centred[..., 1], centred[..., 2])


def neighbour_scatter(points: np.ndarray, knn: np.ndarray) -> np.ndarray:
    """:func:`scatter_matrices` of each point's neighbours (``knn`` (P, K) indices into
    ``points`` (N, 3) float64) about their mean. One coordinate at a time: the (P, K) columns
    reduce along their contiguous axis, where the (P, K, 3) gather reduced along a strided
    one at a quarter of the speed (9.4 -> 2.2 ms on 5,400 points). The means are summed in
    another order, so the two agree to rounding (1e-12 relative); bit for bit where the
    points are float32 values (the pipeline's), whose float64 sums of K <= 2**29 are exact."""
    cols = []
    for j in range(3):
        c = points[:, j][knn]  # (P, K) contiguous
        c -= c.mean(axis=1, keepdims=True)
        cols.append(c)
    return _scatter6(*cols)


def _scatter6(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([(x * x).sum(1), (y * y).sum(1), (z * z).sum(1),
                     (x * y).sum(1), (x * z).sum(1), (y * z).sum(1)], axis=1)


EIGEN_GAP = 1e-3
"""Below this gap between the two least eigenvalues (relative to the largest) a scatter
matrix's least eigenvector goes to ``numpy.linalg.eigh`` instead of the closed form."""


def least_eigenvectors(cov6: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (P, 3) float64 of the least eigenvalue of symmetric 3x3 matrices given
    by their six entries (P, 6) ``xx yy zz xy xz yz``.

    Closed form: the eigenvalues from the trigonometric solution of the characteristic cubic,
    the eigenvector as the longest cross product of two rows of ``C - lambda_min I``. Where the
    two least eigenvalues are closer than ``EIGEN_GAP`` times the largest (a line of points, a
    ball, all-equal points), the eigenvector is ill-conditioned and ``numpy.linalg.eigh``
    answers for those rows, so that they get exactly its choice. Elsewhere the two agree to
    about 1e-12 (a test holds them to 1e-9); the closed form takes the batched LAPACK calls
    out of the glue (measured by studies/normals_bench.py, docs/HISTORY.md, issue 13).
    """
    c = np.asarray(cov6, dtype=np.float64).reshape(-1, 6)
    a, b, cc, d, e, f = c.T
    q = (a + b + cc) / 3.0
    off = d * d + e * e + f * f
    p = np.sqrt(np.maximum(((a - q) ** 2 + (b - q) ** 2 + (cc - q) ** 2 + 2.0 * off) / 6.0, 0))
    safe = np.where(p > 0, p, 1.0)
    ba, bb, bc = (a - q) / safe, (b - q) / safe, (cc - q) / safe
    bd, be, bf = d / safe, e / safe, f / safe
    half_det = 0.5 * (ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be)
                      + be * (bd * bf - bb * be))
    phi = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    rows = np.stack([np.stack([a - lam_min, d, e], 1), np.stack([d, b - lam_min, f], 1),
                     np.stack([e, f, cc - lam_min], 1)], axis=1)  # (P, 3, 3)
    cands = np.stack([np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]),
                      np.cross(rows[:, 1], rows[:, 2])], axis=1)  # (P, 3, 3)
    lengths = np.linalg.norm(cands, axis=2)  # (P, 3)
    best = lengths.argmax(axis=1)
    idx = np.arange(len(c))
    out = cands[idx, best] / np.maximum(lengths[idx, best], 1e-300)[:, None]
    scale = np.maximum(np.abs(lam_max), np.abs(lam_min))
    hard = ~(lam_mid - lam_min > EIGEN_GAP * scale)  # also NaN and all-zero matrices
    if hard.any():
        h = c[hard]
        mats = np.stack([np.stack([h[:, 0], h[:, 3], h[:, 4]], 1),
                         np.stack([h[:, 3], h[:, 1], h[:, 5]], 1),
                         np.stack([h[:, 4], h[:, 5], h[:, 2]], 1)], axis=1)
        out[hard] = np.linalg.eigh(mats)[1][:, :, 0]
    return out


def rotate_geometry(geometry: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The geometry channels (P, 6) in a world turned by ``rotation`` (3, 3)."""
    g = np.asarray(geometry, dtype=np.float32).reshape(-1, GEOMETRY_CHANNELS)
    r = np.asarray(rotation, dtype=np.float32)
    return np.concatenate([g[:, :3] @ r.T, g[:, 3:] @ r.T], axis=1)


def canonical_yaw(geometry: np.ndarray) -> float:
    """The scene's dominant horizontal direction, modulo a quarter turn, from point normals.

    Walls and the faces of box-like furniture meet at right angles, so the horizontal parts of
    the normals, z = nx + i ny, cluster at four directions a quarter turn apart; the fourth
    power maps all four onto one, weighted by |z|^4 (vertical faces count, floors and seats
    do not). Returns the angle in (-pi/4, pi/4] of sum(z^4) / 4, 0 when it is degenerate.
    It turns with the world: for points turned by a about z the result is this one + a,
    modulo pi/2. geometry: (P, 6) from :func:`point_geometry` (the normal is its first 3).
    """
    g = np.asarray(geometry, dtype=np.float64).reshape(-1, GEOMETRY_CHANNELS)
    z = g[:, 0] + 1j * g[:, 1]
    total = (z ** 4).sum()
    if len(g) == 0 or abs(total) < 1e-6 * max(len(g), 1):
        return 0.0
    a = float(np.angle(total)) / 4.0
    return a if a > -np.pi / 4 else a + np.pi / 2


CANONICAL_YAW_STEP = float(np.radians(1.0))
"""radians: the grid :func:`frame_yaw` rounds the canonical yaw to."""


def frame_yaw(geometry: np.ndarray, step: float = CANONICAL_YAW_STEP) -> float:
    """The yaw the 3D stages turn the world by: :func:`canonical_yaw` rounded to a multiple of
    ``step``, in (-pi/4, pi/4].

    The estimate sums every point's normal, and a normal can jump when a 1e-7 change of the
    points swaps its k-th neighbour, so two backends (onnxruntime and PyTorch, two CPUs) give
    yaws a little apart: 0.004 and 0.013 degrees on two val scenes whose scattered points agreed
    to 5e-7 m. Turning the whole cloud by that much moves points across voxel borders
    everywhere and sends the discontinuous glue (farthest point sampling, NMS) down another
    path. On the eight val scenes where an exported model's ONNX and PyTorch runs matched 5 of
    about 170 boxes, they matched 147 with the yaw on this grid: the two agree unless the
    estimate lies within that difference of a rounding boundary. A frame at most step / 2 off
    the room's axes changes nothing for a detector trained under any yaw. Rounding also folds
    -pi/4 onto pi/4 (the same frame up to a quarter turn) where the continuous estimate flips
    between the two.
    """
    q = float(np.round(canonical_yaw(geometry) / step) * step)
    return q if q > -np.pi / 4 + 1e-9 else q + np.pi / 2


CENTROID_CELL = 0.1
"""metres: the grid cell of :func:`centroid_offsets`."""


def centroid_offsets(points: np.ndarray, radii: tuple[float, ...] | list[float],
                     cell: float = CENTROID_CELL) -> np.ndarray:
    """Where the mass of the cloud lies around each point, at several scales.

    For each radius r, the offset from each point to the centroid of the points in the
    axis-aligned cube of half-width ``round(r / cell)`` cells around the point's grid cell,
    divided by r (so mostly in [-1, 1]). points: (P, 3) float, metres, in the frame the
    backbone works in (the cube is axis-aligned there). Returns (P, 3 len(radii)) float32,
    radius by radius, x y z each.

    With predicted depth an object's points are smeared along the viewing rays by more than
    its own size, so no single point (nor its normal or viewing direction) tells on which side
    of the object it lies; the centroid of its neighbourhood does, and a rotation-equivariant
    linear fit on these offsets explains part of the horizontal distance to the object's
    centre that the backbone's own features did not (``studies/vote_errors.py``). The cube sums
    come from summed-area tables of a dense grid of counts and coordinate sums (float64), 8
    corners per point and radius, so the cost grows with the cloud's extent and the points, not
    with the points in each cube.
    """
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or len(radii) == 0:
        return np.zeros((len(p), 3 * len(radii)), np.float32)
    rs = np.array([float(r) for r in radii], np.float64)
    ks = np.array([max(1, int(round(float(r) / cell))) for r in radii], np.int64)
    return _centroid_kernel(p, rs, ks, float(cell))


@kernel
def _centroid_kernel(p: np.ndarray, radii: np.ndarray, ks: np.ndarray,
                     cell: float) -> np.ndarray:
    """:func:`centroid_offsets` compiled: (P, 3 R) float32 from (P, 3) float64 points, the
    radii and their half-widths in cells. The same float64 operations in the same order as
    the numpy formulation it replaced (``runtime.reference.centroid_offsets_reference``):
    per-cell sums in point order, cumulative sums along x, then y, then z, and the 8 corners
    of each cube added in corner order, so the offsets are equal bit for bit."""
    n = p.shape[0]
    lo = np.empty(3)
    for a in range(3):
        lo[a] = p[:, a].min()
    rel = np.empty((n, 3))
    idx = np.empty((n, 3), np.int64)
    shape = np.zeros(3, np.int64)
    for i in range(n):
        for a in range(3):
            rel[i, a] = p[i, a] - lo[a]
            idx[i, a] = np.int64(math.floor(rel[i, a] / cell))
            shape[a] = max(shape[a], idx[i, a] + 1)
    sx, sy, sz = shape[0], shape[1], shape[2]
    # (4, X+1, Y+1, Z+1): count, x, y, z sums, cumulated over the three axes, zero-padded
    table = np.zeros((4, sx + 1, sy + 1, sz + 1))
    for i in range(n):
        x, y, z = idx[i, 0] + 1, idx[i, 1] + 1, idx[i, 2] + 1
        table[0, x, y, z] += 1.0
        for c in range(3):
            table[c + 1, x, y, z] += rel[i, c]
    for c in range(4):
        for x in range(2, sx + 1):
            for y in range(1, sy + 1):
                for z in range(1, sz + 1):
                    table[c, x, y, z] += table[c, x - 1, y, z]
        for x in range(1, sx + 1):
            for y in range(2, sy + 1):
                for z in range(1, sz + 1):
                    table[c, x, y, z] += table[c, x, y - 1, z]
        for x in range(1, sx + 1):
            for y in range(1, sy + 1):
                for z in range(2, sz + 1):
                    table[c, x, y, z] += table[c, x, y, z - 1]
    out = np.zeros((n, 3 * radii.shape[0]), np.float32)
    lo_c = np.empty(3, np.int64)
    hi_c = np.empty(3, np.int64)
    total = np.empty(4)
    for j in range(radii.shape[0]):
        k = ks[j]
        for i in range(n):
            for a in range(3):
                lo_c[a] = max(idx[i, a] - k, 0)  # the cube's first cell
                hi_c[a] = min(idx[i, a] + k, shape[a] - 1) + 1  # one past its last
            total[:] = 0.0
            for corner in range(8):
                cx = hi_c[0] if corner & 1 else lo_c[0]
                cy = hi_c[1] if corner >> 1 & 1 else lo_c[1]
                cz = hi_c[2] if corner >> 2 & 1 else lo_c[2]
                ones = (corner & 1) + (corner >> 1 & 1) + (corner >> 2 & 1)
                sign = 1.0 if (3 - ones) % 2 == 0 else -1.0
                for c in range(4):
                    total[c] += sign * table[c, cx, cy, cz]
            count = max(total[0], 1.0)
            for a in range(3):
                out[i, 3 * j + a] = np.float32(((total[a + 1] / count) - rel[i, a]) / radii[j])
    return out
