"""Point sampling and grouping glue: KNN graph, farthest point sampling, ball query.

The KNN graph feeds the surface filter's EdgeConv (paper Sec. 3.2); farthest point sampling
and ball query group the votes into proposals (Sec. 3.3, VoteNet). Neighbour searches use
``scipy.spatial.cKDTree`` (the ball query of a request's votes: a compiled pass over every
centre-point pair, held equal to the tree query by a test); farthest point sampling uses the
compiled ``fpsample`` package behind the validating layer here, with :func:`_fps_reference`
(plain numpy) held equal by a test.
All outputs are deterministic. Torch-free.
"""

from __future__ import annotations

import fpsample
import numba
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["as_points", "ball_query", "farthest_point_sampling", "knn_graph"]


def as_points(points: object, name: str = "points") -> np.ndarray:
    """Check a point array; return it (N, 3) float64, C-contiguous. N may be 0.

    Raises ValueError when the shape is not (N, 3) or a coordinate is NaN or inf.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name}[{bad}] is not finite: {arr[bad].tolist()}")
    return arr


def _check_count(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def _pad_columns(idx: np.ndarray, width: int, column: int) -> np.ndarray:
    """Pad (n, m) indices to (n, width) by repeating column ``column`` of each row."""
    if idx.shape[1] >= width:
        return idx
    fill = np.repeat(idx[:, column : column + 1], width - idx.shape[1], axis=1)
    return np.concatenate([idx, fill], axis=1)


def knn_graph(points: np.ndarray, k: int) -> np.ndarray:
    """The k nearest neighbours of every point, itself first.

    Args:
        points: (P, 3) float, any frame, metres.
        k: neighbours per point, >= 1 (self included).

    Returns:
        (P, k) int64 indices into ``points``, ascending distance, column 0 the point itself
        (also when exact duplicates exist). When ``P < k`` each row holds all P points and is
        padded by repeating its farthest one.
    """
    pts = as_points(points)
    kk = _check_count(k, "k")
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, kk), dtype=np.int64)
    k_eff = min(kk, n)
    tree = cKDTree(pts, leafsize=32, balanced_tree=False)  # fastest build + query measured
    _, idx = tree.query(pts, k=k_eff, workers=-1)
    idx = np.asarray(idx, dtype=np.int64).reshape(n, k_eff)  # (P, k_eff)
    own = np.arange(n, dtype=np.int64)
    wrong = np.flatnonzero(idx[:, 0] != own)  # only where a duplicate point won the tie
    if wrong.size:
        rows = idx[wrong]  # (w, k_eff)
        others = rows != own[wrong, None]
        # the other neighbours in their order (self dropped), then self in front
        order = np.argsort(~others, axis=1, kind="stable")[:, : k_eff - 1]
        rest = np.take_along_axis(rows, order, axis=1)
        idx[wrong] = np.concatenate([own[wrong, None], rest], axis=1)
    return _pad_columns(idx, kk, k_eff - 1)


def _fps_reference(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Plain numpy farthest point sampling, the reference of :func:`farthest_point_sampling`.

    Same contract and float32 arithmetic (squared distances; on ties the *last* farthest
    index, as fpsample does) as the compiled path; O(N k).
    """
    pts = as_points(points).astype(np.float32)
    n = pts.shape[0]
    kk = _check_count(k, "k")
    if n == 0 or not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}) for {n} points, got {start}")
    m = min(kk, n)
    out = np.empty(m, dtype=np.int64)
    dist = np.full(n, np.inf, dtype=np.float32)
    cur = int(start)
    for i in range(m):
        out[i] = cur
        diff = pts - pts[cur]  # (N, 3)
        np.minimum(dist, (diff * diff).sum(axis=1), out=dist)
        cur = n - 1 - int(np.argmax(dist[::-1]))  # last maximum
    return _pad_columns(out[None], kk, 0)[0]


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Farthest point sampling of ``k`` indices, starting at point ``start``.

    Args:
        points: (N, 3) float, any frame, metres; N >= 1.
        k: samples, >= 1.
        start: index of the first sample, in ``[0, N)`` (an index into ``points``).

    Returns:
        (k,) int64 indices into ``points``, in sampling order (``[0]`` is ``start``; each next
        one is the point farthest from all chosen before, the last index on ties). When ``N < k``
        all N points come in that order, padded by repeating the first index.

    Uses ``fpsample.fps_sampling`` (exact, float32 squared distances). The bucket variants
    (``bucket_fps_kdtree_sampling``, ``bucket_fps_kdline_sampling``) are exact FPS too and 5-10x
    faster, but in fpsample 1.0.2 they read ``start_idx`` after their KD-tree build has
    reordered the points, so they start from an arbitrary point instead of ``start``.
    """
    pts = as_points(points)
    kk = _check_count(k, "k")
    n = pts.shape[0]
    if n == 0:
        raise ValueError("farthest_point_sampling needs at least one point, got 0")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start < n:
        raise ValueError(f"start must be an int in [0, {n}) for {n} points, got {start!r}")
    m = min(kk, n)
    pc = np.ascontiguousarray(pts, dtype=np.float32)
    idx = np.asarray(fpsample.fps_sampling(pc, m, start_idx=int(start)), dtype=np.int64)
    return _pad_columns(idx[None], kk, 0)[0]


SPREAD_CAP = 512  # spread ball query: neighbours ranked per centre at most


def ball_query(points: np.ndarray, centers: np.ndarray, radius: float, nsample: int,
               spread: bool = False) -> np.ndarray:
    """Group up to ``nsample`` points within ``radius`` of every centre.

    Args:
        points: (N, 3) float, metres; N >= 1.
        centers: (k, 3) float, same frame and unit.
        radius: metres, finite and > 0; a point at distance ``<= radius`` is inside.
        nsample: indices per centre, >= 1.
        spread: pick the ``nsample`` points spread over the whole ball instead of the nearest:
            of the ``m`` points within ``radius`` (the ``SPREAD_CAP`` nearest at most), ranked
            by distance, those at ranks ``round(i (m - 1) / (nsample - 1))``. Ranks evenly
            spaced are evenly spaced in the ball's volume, so the group covers the ball as
            PointNet++'s pick of the first ``nsample`` in (random) index order does, while
            staying deterministic. On dense points the ``nsample`` nearest cover only a small
            core of the ball (16 of 150 votes within 0.3 m reach 0.12 m).

    Returns:
        (k, nsample) int64 indices into ``points``. Each row holds the (at most ``nsample``)
        points within ``radius`` nearest to its centre (or spread over the ball), in ascending
        distance, padded by repeating the first (nearest) one. A centre with no point within
        ``radius`` gets its nearest point, repeated. Unlike PointNet++'s CUDA kernel (first
        ``nsample`` in index order) the choice does not depend on the order of ``points``.
    """
    pts = as_points(points)
    ctr = as_points(centers, "centers")
    ns = _check_count(nsample, "nsample")
    rad = float(radius)
    if not np.isfinite(rad) or rad <= 0:
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    n = pts.shape[0]
    if n == 0:
        raise ValueError("ball_query needs at least one point, got 0")
    if ctr.shape[0] == 0:
        return np.zeros((0, ns), dtype=np.int64)
    if ctr.shape[0] * n <= BRUTE_FORCE_PAIRS:
        m = _ranked_neighbours(ns, n, spread)
        out = np.empty((ctr.shape[0], ns), dtype=np.int64)
        _ball_kernel(pts, ctr, np.nextafter(rad, np.inf), m, ns, spread and m > ns, out)
        return out
    return _ball_query_tree(pts, ctr, rad, ns, spread)


def _ranked_neighbours(nsample: int, n: int, spread: bool) -> int:
    """How many of the nearest points within the radius :func:`ball_query` ranks per centre:
    ``nsample``, or up to ``SPREAD_CAP`` to spread over; never more than the ``n`` points."""
    return min(max(nsample, SPREAD_CAP) if spread else nsample, n)


BRUTE_FORCE_PAIRS = 20_000_000
"""Centre-point pairs up to which :func:`ball_query` measures every distance (compiled, one
pass per centre: the 256 proposals over the 5,400 votes of a val request take about half the
time of the tree's k-nearest query of 512, 6 against 12 ms); beyond it the cKDTree query
answers."""


def _ball_query_tree(pts: np.ndarray, ctr: np.ndarray, rad: float, ns: int,
                     spread: bool) -> np.ndarray:
    """:func:`ball_query` by cKDTree's k-nearest query (:func:`_ranked_neighbours` within
    ``rad``), for inputs past :data:`BRUTE_FORCE_PAIRS`; the tests hold the two equal."""
    n = pts.shape[0]
    m = _ranked_neighbours(ns, n, spread)
    tree = cKDTree(pts, leafsize=32, balanced_tree=False)
    # distance_upper_bound is strict: nudge it up one ulp so that d == radius is inside
    _, idx = tree.query(ctr, k=m, distance_upper_bound=np.nextafter(rad, np.inf), workers=-1)
    idx = np.asarray(idx, dtype=np.int64).reshape(ctr.shape[0], m)  # (k, m), n = missing
    empty = np.flatnonzero(idx[:, 0] == n)
    if empty.size:
        _, nearest = tree.query(ctr[empty], k=1)
        idx[empty, 0] = np.asarray(nearest, dtype=np.int64).reshape(-1)
    if spread and m > ns:
        inside = np.maximum((idx < n).sum(axis=1), 1)  # (k,) points within the radius
        ranks = np.rint(np.arange(ns)[None, :] * ((inside[:, None] - 1) / max(ns - 1, 1)))
        ranks = ranks.astype(np.int64)  # (k, ns), repeats where fewer than ns are inside
        idx = np.take_along_axis(idx, ranks, axis=1)
    idx = np.where(idx == n, idx[:, :1], idx)
    return _pad_columns(idx, ns, 0)


@numba.njit(cache=True, nogil=True)
def _ball_kernel(pts: np.ndarray, ctr: np.ndarray, bound: float, m: int, ns: int,
                 spread: bool, out: np.ndarray) -> None:
    """:func:`ball_query` into ``out`` (k, ns), one centre at a time: the points closer than
    ``bound`` (the radius nudged up one ulp, as the tree query takes it) ranked by distance,
    ties by index, the ``m`` nearest kept; then evenly spaced ranks (``spread``) or the
    nearest, padded with the nearest; an empty ball gives the nearest point."""
    n = pts.shape[0]
    b2 = bound * bound
    dist = np.empty(n)
    cand = np.empty(n, dtype=np.int64)
    for c in range(ctr.shape[0]):
        cx, cy, cz = ctr[c, 0], ctr[c, 1], ctr[c, 2]
        count = 0
        best, best_d = 0, np.inf
        for i in range(n):
            dx, dy, dz = pts[i, 0] - cx, pts[i, 1] - cy, pts[i, 2] - cz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best_d:
                best, best_d = i, d2
            if d2 < b2:
                dist[count] = d2
                cand[count] = i
                count += 1
        if count == 0:
            out[c, :] = best
            continue
        order = np.argsort(dist[:count], kind="mergesort")  # stable: ties by index
        inside = min(count, m)
        if spread:
            step = (inside - 1) / max(ns - 1, 1)
            for j in range(ns):
                out[c, j] = cand[order[int(np.rint(j * step))]]
        else:
            for j in range(ns):
                out[c, j] = cand[order[j]] if j < inside else cand[order[0]]
