"""Point sampling and grouping glue: KNN graph, farthest point sampling, ball query.

The KNN graph feeds the surface filter's EdgeConv (paper Sec. 3.2); farthest point sampling
and ball query group the votes into proposals (Sec. 3.3, VoteNet). The neighbour searches are
compiled passes over a grid of cells (the KNN graph and the ball query of a request's votes),
held equal by tests to brute force and to ``scipy.spatial.cKDTree``, which answers where the
points are too unevenly spread for a grid; farthest point sampling is a compiled pass per
sample, held equal by tests to ``fpsample.fps_sampling`` (the library, which cannot start its
faster bucket variants where asked) and to :func:`_fps_reference` (numpy). All outputs are
deterministic. Torch-free.
"""

from __future__ import annotations

import math
import os

import numpy as np
from scipy.spatial import cKDTree

from runtime._jit import kernel
from runtime.parallel import run_parts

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
        (P, k) int64 indices into ``points``, ascending distance (equal distances in index
        order), column 0 the point itself (also when exact duplicates exist). When ``P < k``
        each row holds all P points and is padded by repeating its farthest one.

    Compiled (:func:`_knn_cells_kernel`): the points sorted into a grid of cells, each point's
    neighbours searched from its own cell outwards, the queries split over
    :data:`KNN_THREADS` threads. On the benchmark scene's 9,609 scattered points (k = 16) it
    took 10 ms against cKDTree's 15-19 on this 2-core machine, with the same graph. Below
    :data:`KNN_TREE_BELOW` points, and where the points are spread so unevenly that no grid
    serves (more than :data:`CELL_GRID_CELLS` cells, or one cell over :data:`KNN_CELL_CAP`
    points), the cKDTree query answers (:func:`_knn_tree`, which the tests hold equal).
    """
    pts = as_points(points)
    kk = _check_count(k, "k")
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, kk), dtype=np.int64)
    k_eff = min(kk, n)
    edge = _knn_cell_edge(pts, k_eff)
    idx = None if edge is None else _knn_cells(pts, k_eff, edge)
    if idx is None:
        idx = _knn_tree(pts, k_eff)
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


KNN_CELL_POINTS = 5.0
"""Points per occupied cell that :func:`knn_graph` sizes its grid for: on scattered surface
points 3.5 to 9 per cell were within 5% of the fastest (14.5 ms single-threaded for 9,609
points), 1 per cell twice as slow."""

KNN_THREADS = 8
"""The most threads :func:`knn_graph` splits its queries over (never more than the cores)."""

KNN_PARALLEL_POINTS = 2_000
"""Points per thread below which :func:`knn_graph` does not start another one."""


def _knn_cell_edge(pts: np.ndarray, k: int) -> float | None:
    """The cell edge of :func:`knn_graph`'s grid (metres), or None where the tree answers:
    fewer than :data:`KNN_TREE_BELOW` points, or a grid that fine would exceed
    :data:`CELL_GRID_CELLS` cells by far.

    A first edge from the bounding box (``k`` points per cell were the points spread through
    its volume; each side counted at least a twentieth of the longest, for points on a plane
    or a line), then one correction to :data:`KNN_CELL_POINTS` per occupied cell, scaling
    as on surfaces (points per cell ~ edge^2)."""
    n = pts.shape[0]
    if n < KNN_TREE_BELOW:
        return None
    extent = pts.max(axis=0) - pts.min(axis=0)
    if extent.max() <= 0:
        return None  # every point the same
    first = float(np.cbrt(np.prod(np.maximum(extent, extent.max() / 20)) * k / n))
    occupied = int(np.count_nonzero(np.diff(_cell_runs(pts, first)[3])))
    edge = first * float(np.clip(np.sqrt(KNN_CELL_POINTS * occupied / n), 1 / 8, 8))
    fits = float(np.cbrt(np.prod(extent / edge + 1.0) / CELL_GRID_CELLS))
    if fits > 4.0:
        return None
    return edge * max(fits, 1.0)


KNN_TREE_BELOW = 1_000
"""Points below which :func:`knn_graph` asks cKDTree (a millisecond or less either way)."""

KNN_CELL_CAP = 256
"""Points in one cell of :func:`knn_graph`'s grid above which cKDTree answers instead."""


def _knn_tree(pts: np.ndarray, k: int) -> np.ndarray:
    """(N, k) int64: cKDTree's k nearest of every point (equal distances in its own order)."""
    tree = cKDTree(pts, leafsize=32, balanced_tree=False)  # fastest build + query measured
    _, idx = tree.query(pts, k=k, workers=-1)
    return np.asarray(idx, dtype=np.int64).reshape(pts.shape[0], k)


def _knn_cells(pts: np.ndarray, k: int, edge: float) -> np.ndarray | None:
    """(N, k) int64: :func:`_knn_cells_kernel` over the grid of cells of edge ``edge``, the
    queries (in cell order) split into runs for the threads; None where a cell holds more than
    :data:`KNN_CELL_CAP` points (most points in a few cells, far from the rest: every query
    there would measure them all)."""
    n = pts.shape[0]
    lo, dims, order, start = _cell_runs(pts, edge)
    if np.diff(start).max() > KNN_CELL_CAP:
        return None
    srt = np.ascontiguousarray(pts[order].T)  # (3, N): x, y, z of the points in cell order
    out = np.empty((n, k), dtype=np.int64)
    parts = max(1, min(KNN_THREADS, os.cpu_count() or 1, n // KNN_PARALLEL_POINTS))
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)

    def run(part: int) -> None:
        _knn_cells_kernel(srt[0], srt[1], srt[2], order, k, edge, lo, dims, start,
                          int(bounds[part]), int(bounds[part + 1]), out)

    run_parts("scatterdet-knn", KNN_THREADS, parts, run)
    return out


@kernel
def _cell_runs(pts: np.ndarray, edge: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points sorted into a grid of cells of edge ``edge`` from their lowest corner:
    ``(lo (3,), dims (3,) int64, by_cell (N,) int64 the points in cell order, start
    (cells + 1,) int64)``; cell ``(ix, iy, iz)``'s points are
    ``by_cell[start[c]:start[c + 1]]``, ``c = (ix * dims[1] + iy) * dims[2] + iz``."""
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
    by_cell = np.argsort(keys, kind="mergesort")
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for c in range(start.shape[0] - 1):
        start[c + 1] += start[c]
    return lo, dims, by_cell, start


_NEAR_FIRST = np.array(sorted(((a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1)
                               for c in (-1, 0, 1)), key=lambda o: sum(v * v for v in o)),
                       dtype=np.int64)
"""The 27 cell offsets around a cell, its own first, then by distance (faces, edges, corners):
near cells first fill a point's k nearest with near points early."""

_GAP_SLACK = 1e-9
"""Cell-to-point gaps are shrunk by this fraction of the cell edge before pruning a cell, so
that rounding in a point's cell index never drops a neighbour."""


@kernel
def _knn_cells_kernel(sx: np.ndarray, sy: np.ndarray, sz: np.ndarray, order: np.ndarray,
                      k: int, edge: float, lo: np.ndarray, dims: np.ndarray,
                      start: np.ndarray, q0: int, q1: int, out: np.ndarray) -> None:
    """The k nearest (squared distance, then index) of the points at cell-order positions
    ``q0:q1`` into their rows of ``out`` (N, k), from the grid of :func:`_cell_runs`.

    sx, sy, sz: (N,) coordinates in cell order; order: (N,) their indices. Per point, three
    phases over cells: the 27 around its own (:data:`_NEAR_FIRST`); while fewer than k were
    found, a cube of cells twice as wide; then every cell the ball of the k-th distance reaches
    beyond those. Once k are held, a cell farther than the k-th distance is skipped and the
    k nearest are kept sorted by insertion."""
    bd = np.empty(k)
    bi = np.empty(k, dtype=np.int64)
    lx, ly, lz = lo[0], lo[1], lo[2]
    nx, ny, nz = dims[0], dims[1], dims[2]
    slack = edge * _GAP_SLACK
    for qi in range(q0, q1):
        px, py, pz = sx[qi], sy[qi], sz[qi]
        cx = int(np.floor((px - lx) / edge))
        cy = int(np.floor((py - ly) / edge))
        cz = int(np.floor((pz - lz) / edge))
        cnt = 0
        worst = np.inf
        s = 1
        phase = 0  # 0: the 27 cells, nearest first; 1: a wider cube; 2: the ball
        ex0, ex1, ey0, ey1, ez0, ez1 = cx - 1, cx + 1, cy - 1, cy + 1, cz - 1, cz + 1
        while True:
            if phase == 0:  # the three loops walk the offsets table
                bx0, bx1, by0, by1, bz0, bz1 = 0, _NEAR_FIRST.shape[0] - 1, 0, 0, 0, 0
            elif phase == 1:
                bx0, bx1 = max(cx - s, 0), min(cx + s, nx - 1)
                by0, by1 = max(cy - s, 0), min(cy + s, ny - 1)
                bz0, bz1 = max(cz - s, 0), min(cz + s, nz - 1)
            else:
                rad = math.sqrt(worst) + slack
                bx0 = max(int(np.floor((px - rad - lx) / edge)), 0)
                bx1 = min(int(np.floor((px + rad - lx) / edge)), nx - 1)
                by0 = max(int(np.floor((py - rad - ly) / edge)), 0)
                by1 = min(int(np.floor((py + rad - ly) / edge)), ny - 1)
                bz0 = max(int(np.floor((pz - rad - lz) / edge)), 0)
                bz1 = min(int(np.floor((pz + rad - lz) / edge)), nz - 1)
            for ix in range(bx0, bx1 + 1):
                for iy in range(by0, by1 + 1):
                    for iz in range(bz0, bz1 + 1):
                        if phase == 0:
                            gx = cx + _NEAR_FIRST[ix, 0]
                            gy = cy + _NEAR_FIRST[ix, 1]
                            gz = cz + _NEAR_FIRST[ix, 2]
                            if gx < 0 or gy < 0 or gz < 0 or gx >= nx or gy >= ny or gz >= nz:
                                continue
                        else:
                            gx, gy, gz = ix, iy, iz
                            if ex0 <= ix <= ex1 and ey0 <= iy <= ey1 and ez0 <= iz <= ez1:
                                continue  # searched before
                        if cnt == k:  # skip a cell farther than the k-th distance
                            b = lx + gx * edge
                            g = max(max(b - px, px - b - edge) - slack, 0.0)
                            g2 = g * g
                            b = ly + gy * edge
                            g = max(max(b - py, py - b - edge) - slack, 0.0)
                            g2 += g * g
                            b = lz + gz * edge
                            g = max(max(b - pz, pz - b - edge) - slack, 0.0)
                            if g2 + g * g > worst:
                                continue
                        c = (gx * ny + gy) * nz + gz
                        for q in range(start[c], start[c + 1]):
                            dx = sx[q] - px
                            dy = sy[q] - py
                            dz = sz[q] - pz
                            d = dx * dx + dy * dy + dz * dz
                            if d > worst:
                                continue
                            j = order[q]
                            if cnt == k:
                                if d == worst and j > bi[k - 1]:
                                    continue
                                m = k - 1
                            else:
                                m = cnt
                                cnt += 1
                            while m > 0 and (bd[m - 1] > d or (bd[m - 1] == d and bi[m - 1] > j)):
                                bd[m] = bd[m - 1]
                                bi[m] = bi[m - 1]
                                m -= 1
                            bd[m] = d
                            bi[m] = j
                            if cnt == k:
                                worst = bd[k - 1]
            if phase == 2:
                break
            if phase == 1:
                ex0, ex1, ey0, ey1, ez0, ez1 = bx0, bx1, by0, by1, bz0, bz1
            if ex0 <= 0 and ey0 <= 0 and ez0 <= 0 and ex1 >= nx - 1 and ey1 >= ny - 1 \
                    and ez1 >= nz - 1:
                break  # the whole grid was searched
            if cnt == k:
                phase = 2
            else:  # cubes of 7, 15, 31 ... cells: few rounds where points are sparse
                phase = 1
                s = 2 * s + 1
        row = order[qi]
        for m in range(k):
            out[row, m] = bi[m]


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


@kernel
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


@kernel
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


@kernel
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


@kernel
def _ball_cells_kernel(pts: np.ndarray, ctr: np.ndarray, bound: float, m: int, ns: int,
                       spread: bool, out: np.ndarray, edge: float) -> None:
    """:func:`_ball_kernel`'s groups, the same to the index, from the points of the cells
    (edge ``edge``) that a centre's ball overlaps instead of from every point: the points are
    sorted by cell, a dense table gives every cell's run, and each centre's points inside the
    ball are ranked by distance with equal distances put in index order. A centre with an
    empty ball measures every point for its nearest."""
    n = pts.shape[0]
    lo, dims, by_cell, start = _cell_runs(pts, edge)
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
