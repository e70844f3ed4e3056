"""Point sampling and grouping glue: KNN graph, farthest point sampling, ball query.

The KNN graph feeds the surface filter's EdgeConv (paper Sec. 3.2); farthest point sampling
and ball query group the votes into proposals (Sec. 3.3, VoteNet). Neighbour searches use
``scipy.spatial.cKDTree`` (the ball query of a request's votes: compiled, over a grid of cells
or every centre-point pair, held equal to the tree query by tests); farthest point sampling is a
compiled pass per sample, held equal by tests to ``fpsample.fps_sampling`` (the library, which
cannot start its faster bucket variants where asked) and to :func:`_fps_reference` (numpy).
All outputs are deterministic. Torch-free.
"""

from __future__ import annotations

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

    A compiled pass per sample (:func:`_fps_kernel`: float32 squared distances, the last
    index on ties), the same indices as ``fpsample.fps_sampling`` and :func:`_fps_reference`
    (tests hold all three equal) in 3.3 instead of 7.8 ms for 256 of 9,538 points. fpsample's
    bucket variants (``bucket_fps_kdtree_sampling``, ``bucket_fps_kdline_sampling``) are exact
    FPS too and faster still (1.1 ms), but in fpsample 1.0.2 they read ``start_idx`` after
    their KD-tree build has reordered the points (``start_idx=s`` starts from the point at
    position s of that order), so they cannot start from ``start``.
    """
    pts = as_points(points)
    kk = _check_count(k, "k")
    n = pts.shape[0]
    if n == 0:
        raise ValueError("farthest_point_sampling needs at least one point, got 0")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start < n:
        raise ValueError(f"start must be an int in [0, {n}) for {n} points, got {start!r}")
    m = min(kk, n)
    x, y, z = np.ascontiguousarray(pts.T, dtype=np.float32)  # one contiguous row per axis
    idx = np.empty(m, dtype=np.int64)
    _fps_kernel(x, y, z, m, int(start), idx)
    return _pad_columns(idx[None], kk, 0)[0]


@numba.njit(cache=True, nogil=True)
def _fps_kernel(x: np.ndarray, y: np.ndarray, z: np.ndarray, m: int, start: int,
                out: np.ndarray) -> None:
    """:func:`farthest_point_sampling` of ``m`` indices into ``out`` from coordinates (N,)
    float32 each: every pass lowers each point's squared distance to the samples by that to
    the newest one, then takes the last point of the largest."""
    n = x.shape[0]
    dist = np.full(n, np.inf, dtype=np.float32)
    cur = start
    for i in range(m):
        out[i] = cur
        cx, cy, cz = x[cur], y[cur], z[cur]
        for j in range(n):
            dx = x[j] - cx
            dy = y[j] - cy
            dz = z[j] - cz
            dist[j] = min(dx * dx + dy * dy + dz * dz, dist[j])
        best = dist.max()
        j = n - 1
        while dist[j] != best:
            j -= 1
        cur = j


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
        bound = float(np.nextafter(rad, np.inf))
        edge = bound / BALL_CELL_SPLIT
        cells = np.prod(np.floor((pts.max(axis=0) - pts.min(axis=0)) / edge) + 1.0)
        if cells <= CELL_GRID_CELLS:
            _ball_cells_kernel(pts, ctr, bound, m, ns, spread and m > ns, out, edge)
        else:
            _ball_kernel(pts, ctr, bound, m, ns, spread and m > ns, out)
        return out
    return _ball_query_tree(pts, ctr, rad, ns, spread)


def _ranked_neighbours(nsample: int, n: int, spread: bool) -> int:
    """How many of the nearest points within the radius :func:`ball_query` ranks per centre:
    ``nsample``, or up to ``SPREAD_CAP`` to spread over; never more than the ``n`` points."""
    return min(max(nsample, SPREAD_CAP) if spread else nsample, n)


BRUTE_FORCE_PAIRS = 20_000_000
"""Centre-point pairs up to which :func:`ball_query` runs compiled: over the cells of edge
``radius / BALL_CELL_SPLIT`` that each ball overlaps (:func:`_ball_cells_kernel`), or where
that grid would exceed :data:`CELL_GRID_CELLS` cells over every centre-point pair
(:func:`_ball_kernel`: the 256 proposals over the 5,400 votes of a val request took about
half the time of the tree's k-nearest query of 512, 6 against 12 ms); beyond it the cKDTree
query answers."""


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
        _pick_group(cand[order], m, ns, spread, out[c])


@numba.njit(cache=True, nogil=True)
def _pick_group(ranked: np.ndarray, m: int, ns: int, spread: bool, row: np.ndarray) -> None:
    """One centre's group into ``row`` (ns,) from the points inside its ball ranked by
    distance, ties by index: the ``m`` nearest kept, then evenly spaced ranks (``spread``) or
    the nearest, padded with the nearest."""
    inside = min(ranked.shape[0], m)
    if spread:
        step = (inside - 1) / max(ns - 1, 1)
        for j in range(ns):
            row[j] = ranked[int(np.rint(j * step))]
    else:
        for j in range(ns):
            row[j] = ranked[j] if j < inside else ranked[0]


BALL_CELL_SPLIT = 2
"""The cells of the ball query's grid have edge ``radius / BALL_CELL_SPLIT``."""

CELL_GRID_CELLS = 4_000_000
"""Cells of edge ``radius / BALL_CELL_SPLIT`` over the points' bounding box up to which
:func:`ball_query` searches each centre's ball cell by cell (:func:`_ball_cells_kernel`);
beyond (a few points spread far apart) the pass over every centre-point pair does."""


@numba.njit(cache=True, nogil=True)
def _ball_cells_kernel(pts: np.ndarray, ctr: np.ndarray, bound: float, m: int, ns: int,
                       spread: bool, out: np.ndarray, edge: float) -> None:
    """:func:`_ball_kernel`'s groups, the same to the index, from the points of the cells
    (edge ``edge``) that a centre's ball overlaps instead of from every point: the points are
    sorted by cell, a dense table gives every cell's run, and each centre's points inside the
    ball are ranked by distance with equal distances put in index order. A centre with an
    empty ball measures every point for its nearest."""
    n = pts.shape[0]
    lo = np.empty(3)
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        lo[a] = pts[:, a].min()
        dims[a] = int(np.floor((pts[:, a].max() - lo[a]) / edge)) + 1
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        ix = int(np.floor((pts[i, 0] - lo[0]) / edge))
        iy = int(np.floor((pts[i, 1] - lo[1]) / edge))
        iz = int(np.floor((pts[i, 2] - lo[2]) / edge))
        keys[i] = (ix * dims[1] + iy) * dims[2] + iz
    by_cell = np.argsort(keys)
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for c in range(start.shape[0] - 1):
        start[c + 1] += start[c]
    b2 = bound * bound
    dist = np.empty(n)
    cand = np.empty(n, dtype=np.int64)
    span = np.empty((3, 2), dtype=np.int64)
    for c in range(ctr.shape[0]):
        for a in range(3):  # the cells the ball overlaps, clipped to the grid
            span[a, 0] = max(int(np.floor((ctr[c, a] - bound - lo[a]) / edge)), 0)
            span[a, 1] = min(int(np.floor((ctr[c, a] + bound - lo[a]) / edge)), dims[a] - 1)
        count = 0
        for ix in range(span[0, 0], span[0, 1] + 1):
            for iy in range(span[1, 0], span[1, 1] + 1):
                row = (ix * dims[1] + iy) * dims[2]
                for r in range(start[row + span[2, 0]], start[row + span[2, 1] + 1]):
                    i = by_cell[r]
                    dx, dy = pts[i, 0] - ctr[c, 0], pts[i, 1] - ctr[c, 1]
                    dz = pts[i, 2] - ctr[c, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < b2:
                        dist[count] = d2
                        cand[count] = i
                        count += 1
        if count == 0:
            _ball_kernel(pts, ctr[c:c + 1], bound, m, ns, spread, out[c:c + 1])
            continue
        by_dist = np.argsort(dist[:count])
        ranked = cand[:count][by_dist]
        d = dist[:count][by_dist]
        j = 0
        while j < count:  # equal distances: by index, as the stable sort of the pair pass
            e = j + 1
            while e < count and d[e] == d[j]:
                e += 1
            if e - j > 1:
                ranked[j:e] = np.sort(ranked[j:e])
            j = e
        _pick_group(ranked, m, ns, spread, out[c])
