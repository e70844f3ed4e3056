"""KNN graph, farthest point sampling (fpsample vs the numpy reference), ball query."""

from __future__ import annotations

import numpy as np
import pytest

import runtime.sampling as sampling
from runtime.sampling import (
    SPREAD_CAP,
    _ball_query_tree,
    _fps_reference,
    _knn_cell_edge,
    _knn_tree,
    as_points,
    ball_query,
    farthest_point_sampling,
    knn_graph,
)


def _cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 3)) * np.array([6.0, 6.0, 3.0])).astype(np.float32)


def _sq_dist(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


# ---------------------------------------------------------------- knn_graph


def test_knn_graph_equals_brute_force():
    pts = _cloud(500)
    idx = knn_graph(pts, 16)
    assert idx.shape == (500, 16) and idx.dtype == np.int64
    d2 = _sq_dist(pts, pts)
    expected = np.argsort(d2, axis=1, kind="stable")[:, :16]
    np.testing.assert_array_equal(idx[:, 0], np.arange(500))
    np.testing.assert_allclose(
        np.take_along_axis(d2, idx, 1), np.take_along_axis(d2, expected, 1), rtol=1e-12
    )


def test_knn_graph_puts_self_first_with_duplicate_points():
    pts = np.repeat(_cloud(20), 3, axis=0)  # every point three times
    idx = knn_graph(pts, 4)
    np.testing.assert_array_equal(idx[:, 0], np.arange(60))
    assert all(np.unique(row).size == 4 for row in idx)
    # the two copies are the next neighbours
    np.testing.assert_array_equal(
        np.sort(idx[:, 1:3] // 3, axis=1), np.repeat(idx[:, :1] // 3, 2, 1)
    )


def test_knn_graph_with_more_duplicates_than_k_keeps_self_first():
    pts = np.zeros((10, 3), dtype=np.float32)
    idx = knn_graph(pts, 3)
    np.testing.assert_array_equal(idx[:, 0], np.arange(10))
    assert all(np.unique(row).size == 3 for row in idx)


def test_knn_graph_pads_with_farthest_when_fewer_points_than_k():
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]], dtype=np.float32)
    idx = knn_graph(pts, 5)
    np.testing.assert_array_equal(idx, [[0, 1, 2, 2, 2], [1, 0, 2, 2, 2], [2, 1, 0, 0, 0]])


def test_knn_graph_empty_and_single_point():
    assert knn_graph(np.zeros((0, 3), np.float32), 8).shape == (0, 8)
    np.testing.assert_array_equal(knn_graph(np.ones((1, 3)), 3), [[0, 0, 0]])


def test_knn_graph_rejects_bad_inputs():
    with pytest.raises(ValueError, match="k must"):
        knn_graph(_cloud(5), 0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        knn_graph(np.zeros((5, 2)), 2)
    bad = _cloud(5)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"points\[3\]"):
        knn_graph(bad, 2)


def _knn_brute(pts, k):
    """The k nearest by squared float64 distance, equal distances in index order."""
    return np.argsort(_sq_dist(pts, pts), axis=1, kind="stable")[:, :k]


def _surfaces(n, seed=0):
    """Points on a room's floor, two walls and a box, as scattering leaves them."""
    rng = np.random.default_rng(seed)
    uv = rng.random((n, 2))
    side = rng.integers(0, 4, n)
    pts = np.zeros((n, 3))
    pts[side == 0] = np.c_[uv[side == 0] * [6, 5], np.zeros((side == 0).sum())]
    pts[side == 1] = np.c_[uv[side == 1, 0] * 6, np.zeros((side == 1).sum()),
                           uv[side == 1, 1] * 2.5]
    pts[side == 2] = np.c_[np.zeros((side == 2).sum()), uv[side == 2] * [5, 2.5]]
    pts[side == 3] = np.c_[2 + uv[side == 3] * 0.8, np.full((side == 3).sum(), 0.7)]
    return pts.astype(np.float32)


@pytest.mark.parametrize("cloud", ["volume", "surfaces", "clusters"])
def test_knn_graph_grid_equals_brute_force_and_tree(cloud):
    if cloud == "volume":
        pts = _cloud(3000, seed=1)
    elif cloud == "surfaces":
        pts = _surfaces(3000)
    else:  # 300 clusters of 5 points, far apart for k = 16: the search widens several times
        rng = np.random.default_rng(2)
        centres = rng.random((300, 3)) * np.array([40.0, 40.0, 3.0])
        pts = (np.repeat(centres, 5, axis=0) + rng.normal(0, 0.01, (1500, 3))).astype(np.float32)
    assert _knn_cell_edge(as_points(pts), 16) is not None  # the compiled grid answers
    idx = knn_graph(pts, 16)
    np.testing.assert_array_equal(idx, _knn_brute(pts, 16))
    np.testing.assert_array_equal(idx, _knn_tree(as_points(pts), 16))


def test_knn_graph_grid_ranks_ties_by_index_on_a_lattice():
    g = np.arange(12, dtype=np.float32) * 0.04  # 1,728 points, many equal distances
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = pts[np.random.default_rng(3).permutation(len(pts))]
    assert _knn_cell_edge(as_points(pts), 10) is not None
    np.testing.assert_array_equal(knn_graph(pts, 10), _knn_brute(pts, 10))


def test_knn_graph_grid_keeps_self_first_among_duplicates():
    pts = np.repeat(_surfaces(700, seed=4), 2, axis=0)  # 1,400 points, each twice
    idx = knn_graph(pts, 6)
    np.testing.assert_array_equal(idx[:, 0], np.arange(1400))
    np.testing.assert_array_equal(idx[:, 1], np.arange(1400) ^ 1)  # then its copy
    d2 = _sq_dist(pts, pts)
    np.testing.assert_array_equal(np.take_along_axis(d2, idx, 1),
                                  np.take_along_axis(d2, _knn_brute(pts, 6), 1))


def test_knn_graph_split_over_threads_gives_the_one_thread_graph(monkeypatch):
    pts = _surfaces(9000, seed=5)
    monkeypatch.setattr(sampling.os, "cpu_count", lambda: 4)
    split = knn_graph(pts, 16)  # 4 runs of the kernel, 3 of them in the pool
    monkeypatch.setattr(sampling, "KNN_THREADS", 1)
    np.testing.assert_array_equal(split, knn_graph(pts, 16))


@pytest.mark.parametrize("outlier", [1e3, 1e7])
def test_knn_graph_far_outlier_falls_back_to_the_tree(monkeypatch, outlier):
    pts = _surfaces(2000, seed=6)
    pts[0] = outlier  # 1e3: the room's points crowd one cell; 1e7: no fine grid fits
    asked = []
    tree = sampling._knn_tree
    monkeypatch.setattr(sampling, "_knn_tree", lambda p, k: asked.append(k) or tree(p, k))
    idx = knn_graph(pts, 8)
    assert asked == [8]
    np.testing.assert_array_equal(idx[1:], _knn_brute(pts, 8)[1:])
    assert idx[0, 0] == 0


# ---------------------------------------------------------------- farthest point sampling


@pytest.mark.parametrize("start", [0, 17, 4999])
def test_fps_equals_numpy_reference(start):
    pts = _cloud(5000, seed=1)
    idx = farthest_point_sampling(pts, 256, start=start)
    assert idx.shape == (256,) and idx.dtype == np.int64
    assert idx[0] == start
    np.testing.assert_array_equal(idx, _fps_reference(pts, 256, start=start))


@pytest.mark.parametrize("seed", range(6))
def test_compiled_fps_equals_the_fpsample_library(seed):
    """The compiled pass against ``fpsample.fps_sampling``, on clouds of any scale, some on a
    coarse lattice (many equal distances: the last index wins in both)."""
    import fpsample

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 6000))
    pts = (rng.random((n, 3)) * rng.uniform(0.01, 50.0)).astype(np.float32)
    if seed % 2:
        pts = np.round(pts * 2.0) / 2.0
    k, start = int(rng.integers(1, min(n, 300) + 1)), int(rng.integers(0, n))
    np.testing.assert_array_equal(farthest_point_sampling(pts, k, start=start),
                                  fpsample.fps_sampling(pts, k, start_idx=start))


def test_fps_reference_picks_the_farthest_point_each_step():
    pts = _cloud(300, seed=2)
    idx = _fps_reference(pts, 40)
    d2 = _sq_dist(pts, pts)
    for i in range(1, 40):
        dmin = d2[idx[:i]].min(axis=0)
        assert dmin[idx[i]] == pytest.approx(dmin.max(), rel=1e-5)
    assert np.unique(idx).size == 40


def test_fps_on_duplicates_and_grid_ties_equals_reference():
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = np.concatenate([grid, grid[:50]]).astype(np.float32)  # exact ties and duplicates
    idx = farthest_point_sampling(pts, 100, start=3)
    np.testing.assert_array_equal(idx, _fps_reference(pts, 100, start=3))
    assert np.unique(pts[idx], axis=0).shape[0] == 100


def test_fps_pads_with_first_index_when_fewer_points_than_k():
    pts = _cloud(5)
    idx = farthest_point_sampling(pts, 8, start=2)
    assert idx[0] == 2
    assert sorted(idx[:5].tolist()) == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(idx[5:], 2)
    np.testing.assert_array_equal(idx, _fps_reference(pts, 8, start=2))


def test_fps_single_point():
    np.testing.assert_array_equal(farthest_point_sampling(np.zeros((1, 3)), 3), [0, 0, 0])


def test_fps_rejects_bad_inputs():
    with pytest.raises(ValueError, match="at least one point"):
        farthest_point_sampling(np.zeros((0, 3)), 4)
    with pytest.raises(ValueError, match="start"):
        farthest_point_sampling(_cloud(5), 4, start=5)
    with pytest.raises(ValueError, match="start"):
        farthest_point_sampling(_cloud(5), 4, start=-1)
    with pytest.raises(ValueError, match="k must"):
        farthest_point_sampling(_cloud(5), 0)


# ---------------------------------------------------------------- ball query


def test_ball_query_equals_brute_force():
    pts = _cloud(2000, seed=3)
    ctr = _cloud(64, seed=4)
    radius, ns = 0.3, 16
    idx = ball_query(pts, ctr, radius, ns)
    assert idx.shape == (64, ns) and idx.dtype == np.int64
    d = np.sqrt(_sq_dist(ctr, pts))
    for c in range(64):
        inside = np.flatnonzero(d[c] <= radius)
        if inside.size == 0:
            np.testing.assert_array_equal(idx[c], np.argmin(d[c]))
            continue
        nearest = inside[np.argsort(d[c, inside], kind="stable")][:ns]
        m = nearest.size
        np.testing.assert_allclose(d[c, idx[c, :m]], d[c, nearest], rtol=1e-12)
        assert set(idx[c, :m].tolist()) <= set(inside.tolist())
        np.testing.assert_array_equal(idx[c, m:], idx[c, 0])


def test_ball_query_radius_is_inclusive():
    pts = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.5, 0, 0]])
    idx = ball_query(pts, np.zeros((1, 3)), 1.0, 4)
    np.testing.assert_array_equal(idx, [[0, 1, 2, 0]])


def test_ball_query_uses_nearest_point_when_ball_is_empty():
    pts = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    idx = ball_query(pts, np.array([[4.0, 0, 0], [0.1, 0, 0]]), 0.5, 3)
    np.testing.assert_array_equal(idx, [[1, 1, 1], [0, 0, 0]])


def test_ball_query_more_samples_than_points_and_no_centres():
    pts = _cloud(3)
    idx = ball_query(pts, pts, 100.0, 6)
    assert idx.shape == (3, 6)
    np.testing.assert_array_equal(idx[:, 0], [0, 1, 2])
    assert all(set(row.tolist()) == {0, 1, 2} for row in idx)
    assert ball_query(pts, np.zeros((0, 3)), 1.0, 4).shape == (0, 4)


def test_spread_ball_query_takes_evenly_spaced_ranks_of_the_ball():
    pts = _cloud(3000, seed=5)
    ctr = _cloud(40, seed=6)
    radius, ns = 0.4, 8
    idx = ball_query(pts, ctr, radius, ns, spread=True)
    assert idx.shape == (40, ns) and idx.dtype == np.int64
    d = np.sqrt(_sq_dist(ctr, pts))
    for c in range(40):
        inside = np.flatnonzero(d[c] <= radius)
        if inside.size == 0:
            np.testing.assert_array_equal(idx[c], np.argmin(d[c]))
            continue
        ranked = np.sort(d[c, inside])[:SPREAD_CAP]
        ranks = np.rint(np.arange(ns) * (ranked.size - 1) / (ns - 1)).astype(int)
        np.testing.assert_allclose(d[c, idx[c]], ranked[ranks], rtol=1e-12)


def test_spread_ball_query_covers_the_ball_and_ignores_point_order():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1.0, 1.0, (4000, 3))  # ~350 points in the ball, under SPREAD_CAP
    ctr = np.zeros((1, 3))
    near = ball_query(pts, ctr, 0.55, 8)
    spread = ball_query(pts, ctr, 0.55, 8, spread=True)
    reach = np.linalg.norm(pts[spread[0]], axis=1)
    assert np.linalg.norm(pts[near[0]], axis=1).max() < 0.25
    assert reach.max() > 0.5 and reach.min() < 0.1
    order = rng.permutation(len(pts))
    again = ball_query(pts[order], ctr, 0.55, 8, spread=True)
    np.testing.assert_array_equal(order[again[0]], spread[0])


def test_spread_ball_query_with_few_points_inside_keeps_them_all():
    pts = np.array([[0.0, 0, 0], [0.2, 0, 0], [0.4, 0, 0], [3.0, 0, 0]])
    idx = ball_query(pts, np.zeros((1, 3)), 0.5, 6, spread=True)
    assert set(idx[0].tolist()) == {0, 1, 2} and idx[0, 0] == 0
    lone = ball_query(pts, np.array([[2.0, 0, 0]]), 0.5, 4, spread=True)
    np.testing.assert_array_equal(lone, [[3, 3, 3, 3]])


def test_ball_query_rejects_bad_inputs():
    with pytest.raises(ValueError, match="radius"):
        ball_query(_cloud(5), _cloud(2), 0.0, 4)
    with pytest.raises(ValueError, match="nsample"):
        ball_query(_cloud(5), _cloud(2), 1.0, 0)
    with pytest.raises(ValueError, match="at least one point"):
        ball_query(np.zeros((0, 3)), _cloud(2), 1.0, 4)
    with pytest.raises(ValueError, match="centers"):
        ball_query(_cloud(5), np.zeros((2, 4)), 1.0, 4)


def test_as_points_returns_float64_contiguous():
    pts = as_points(_cloud(4)[:, :].T.copy().T)
    assert pts.dtype == np.float64 and pts.flags.c_contiguous


@pytest.mark.parametrize("spread", [False, True])
@pytest.mark.parametrize(("n", "k", "radius", "ns"), [
    (5000, 256, 0.3, 32),  # a request's votes and proposals
    (3000, 64, 1.5, 16),  # balls fuller than SPREAD_CAP
    (40, 30, 0.2, 8),  # mostly empty balls
    (5, 7, 10.0, 16),  # fewer points than samples
])
def test_compiled_ball_query_equals_the_tree_query(spread, n, k, radius, ns):
    pts = as_points(_cloud(n, seed=n))
    ctr = as_points(_cloud(k, seed=k + 1))
    got = ball_query(pts, ctr, radius, ns, spread=spread)  # compiled: k * n is small
    np.testing.assert_array_equal(got, _ball_query_tree(pts, ctr, radius, ns, spread))


@pytest.mark.parametrize("spread", [False, True])
@pytest.mark.parametrize("lattice", [False, True])
def test_cell_ball_query_equals_the_pass_over_every_pair(spread, lattice):
    """The cell grid's groups against every centre-point pair: clustered points (votes), a
    lattice (many equal distances, ranked by index in both), centres outside the cloud
    (empty balls: the nearest point)."""
    rng = np.random.default_rng(3)
    blobs = rng.random((12, 3)) * [6.0, 6.0, 2.0]
    pts = blobs[rng.integers(0, 12, 4000)] + rng.normal(0.0, 0.15, (4000, 3))
    if lattice:
        pts = np.round(pts * 10.0) / 10.0
    ctr = np.concatenate([pts[rng.integers(0, 4000, 200)], [[30.0, 0.0, 0.0], [-5.0, 3, 1]]])
    pts, ctr = as_points(pts), as_points(ctr)
    for radius, ns in ((0.3, 32), (0.25, 8), (1.0, 16)):
        bound = float(np.nextafter(radius, np.inf))
        m = sampling._ranked_neighbours(ns, len(pts), spread)
        want = np.empty((len(ctr), ns), np.int64)
        sampling._ball_kernel(pts, ctr, bound, m, ns, spread and m > ns, want)
        for split in (1, 2, 3):
            got = np.full((len(ctr), ns), -1, np.int64)
            sampling._ball_cells_kernel(pts, ctr, bound, m, ns, spread and m > ns, got,
                                        bound / split)
            np.testing.assert_array_equal(got, want)
    if not lattice:  # the tree orders equal distances its own way
        np.testing.assert_array_equal(ball_query(pts, ctr, 0.3, 32, spread=spread),
                                      _ball_query_tree(pts, ctr, 0.3, 32, spread))


def test_ball_query_over_a_grid_too_large_passes_over_every_pair(monkeypatch):
    pts, ctr = _cloud(2000, seed=1), _cloud(50, seed=2)
    cells = ball_query(pts, ctr, 0.5, 16, spread=True)
    monkeypatch.setattr(sampling, "CELL_GRID_CELLS", 10)
    monkeypatch.setattr(sampling, "_ball_cells_kernel", None)  # would fail if called
    np.testing.assert_array_equal(ball_query(pts, ctr, 0.5, 16, spread=True), cells)


def test_ball_query_past_the_brute_force_bound_uses_the_tree(monkeypatch):
    pts, ctr = _cloud(2000, seed=1), _cloud(50, seed=2)
    small = ball_query(pts, ctr, 0.5, 16, spread=True)
    monkeypatch.setattr(sampling, "BRUTE_FORCE_PAIRS", 10)
    monkeypatch.setattr(sampling, "_ball_kernel", None)  # would fail if called
    monkeypatch.setattr(sampling, "_ball_cells_kernel", None)
    np.testing.assert_array_equal(ball_query(pts, ctr, 0.5, 16, spread=True), small)

