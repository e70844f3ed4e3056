"""runtime.mvdepth: the compiled cost volume, decision and z-buffer equal their numpy references,
and the stacked blur each keyframe's own; the sweep finds the depth of a textured plane seen
from posed neighbours where the prior is wrong, keeps the prior where there is nothing to match,
sweeps each pass over its own range, keeps only the cells a neighbour confirms, spreads its
correction locally and across keyframes, and its parameters are refused when malformed."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.boxes import rotation_z
from runtime.mvdepth import (
    MultiViewDepthParams,
    choose_neighbours,
    consistent_cells,
    decide,
    local_ratio,
    multiview_depth,
    project_confident,
    sweep_costs,
    sweep_costs_reference,
)
from runtime.visibility import MIN_Z

W, H, CELL = 64, 48, 4
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])


def _texture(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
    """A smooth random texture in [0, 1] on the plane, metres."""
    rng = np.random.default_rng(seed)
    out = np.zeros_like(x)
    for _ in range(12):
        k = rng.uniform(10.0, 30.0, 2)
        out += np.sin(k[0] * x + rng.uniform(0, 6.3)) * np.cos(k[1] * y + rng.uniform(0, 6.3))
    return (0.5 + out / 24.0).astype(np.float32)


def _plane_scene(depth: float = 2.0, shifts=((0.0, 0.0), (0.12, 0.0), (0.0, 0.1),
                                             (-0.1, 0.05))):
    """Cameras looking down +z at the plane z = depth (world = camera 0), translated by
    ``shifts`` (x, y metres): (F, 3, H, W) RGB images, (F, 3, 3) K, (F, 4, 4) poses."""
    f = len(shifts)
    poses = np.repeat(np.eye(4)[None], f, axis=0)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    images = np.zeros((f, 3, H, W), np.float32)
    for i, (tx, ty) in enumerate(shifts):
        poses[i, 0, 3], poses[i, 1, 3] = tx, ty
        X = tx + depth * (xs + 0.5 - K[0, 2]) / K[0, 0]
        Y = ty + depth * (ys + 0.5 - K[1, 2]) / K[1, 1]
        images[i] = _texture(X, Y)[None]
    return images, np.repeat(K[None], f, axis=0), poses


def _random_inputs(seed: int):
    rng = np.random.default_rng(seed)
    f = 3
    grey = rng.random((f, 24, 32)).astype(np.float32)
    prior = (2.0 + rng.random((f, 24, 32))).astype(np.float32)
    Kc = np.repeat(np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])[None], f, axis=0)
    poses = np.repeat(np.eye(4)[None], f, axis=0)
    for i in range(1, f):
        poses[i, :3, :3] = rotation_z(rng.uniform(-0.05, 0.05))[:3, :3]
        poses[i, :3, 3] = rng.uniform(-0.15, 0.15, 3)
    return grey, prior, Kc, poses


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("margin,step", [(0, 1), (2, 1), (2, 2), (1, 2)])
def test_compiled_cost_volume_equals_the_numpy_reference(seed, margin, step):
    grey, prior, Kc, poses = _random_inputs(seed)
    nbrs = np.array([[1, 2], [0, -1], [-1, -1]])  # the last frame has no neighbour
    scales = np.geomspace(0.7, 1.4, 6)
    got = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, margin, threads=2, step=step)
    want = sweep_costs_reference(grey, prior, Kc, poses, nbrs, scales, 4, margin, step)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4)
    assert got[1][2].sum() == 0 and got[0][2].sum() == 0  # nothing matched for frame 2
    assert got[1][0].max() == 2  # both neighbours saw some windows


def test_a_sparse_window_takes_every_steps_pixel_and_refuses_a_step_over_the_cell():
    grey, prior, Kc, poses = _random_inputs(0)
    nbrs = np.array([[1, 2], [0, -1], [-1, -1]])
    scales = np.geomspace(0.7, 1.4, 6)
    # the texture over a window of step 2 is the variance of its even rows and columns
    texture = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, step=2)[2]
    np.testing.assert_allclose(texture[0, 1, 1], grey[0, 2:10:2, 2:10:2].var(), rtol=1e-4)
    dense = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2)[2]
    assert not np.allclose(texture, dense)
    with pytest.raises(ValueError, match="window step"):
        sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, step=5)
    with pytest.raises(ValueError, match="window_step"):
        MultiViewDepthParams.from_mapping({"window_step": 0})


@pytest.mark.parametrize("step", [1, 2])
def test_textureless_cells_are_skipped_and_the_others_keep_their_cost(step):
    grey, prior, Kc, poses = _random_inputs(3)
    grey[:, :, :14] = 0.4  # a flat wall on the left: its cells can never be trusted
    nbrs = np.array([[1, 2], [0, 2], [1, 0]])
    scales = np.geomspace(0.7, 1.4, 6)
    full = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, step=step)
    texture = full[2]
    low = texture < 1e-3
    assert low.any() and (~low).any()
    got = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, threads=2, step=step,
                      min_texture=1e-3)
    want = sweep_costs_reference(grey, prior, Kc, poses, nbrs, scales, 4, 2, step,
                                 min_texture=1e-3)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(got[2], texture)
    low_s = np.broadcast_to(low[:, None], got[0].shape)
    assert (got[0][low_s] == 0).all() and (got[1][low_s] == 0).all()
    # the cells that get a cost see the very pixels they saw without the skip
    np.testing.assert_allclose(got[0][~low_s], full[0][~low_s], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(got[1][~low_s], full[1][~low_s])
    assert full[1][low_s].max() > 0  # without the skip those cells were matched


@pytest.mark.parametrize("step", [1, 2])
def test_an_active_mask_matches_only_its_cells_as_they_were_matched(step):
    grey, prior, Kc, poses = _random_inputs(4)
    nbrs = np.array([[1, 2], [0, 2], [1, 0]])
    scales = np.geomspace(0.7, 1.4, 6)
    full = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, step=step)
    active = np.random.default_rng(1).random(full[2].shape) < 0.2
    active[1] = False  # a keyframe with nothing left to match
    got = sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, threads=2, step=step,
                      active=active)
    want = sweep_costs_reference(grey, prior, Kc, poses, nbrs, scales, 4, 2, step,
                                 active=active)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4)
    on = np.broadcast_to(active[:, None], got[0].shape)
    np.testing.assert_allclose(got[0][on], full[0][on], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(got[1][on], full[1][on])
    assert (got[1][~on] == 0).all() and full[1][~on].max() > 0
    np.testing.assert_array_equal(got[2], full[2])  # the texture is every cell's
    with pytest.raises(ValueError, match="active must have the cost grid's shape"):
        sweep_costs(grey, prior, Kc, poses, nbrs, scales, 4, 2, active=active[:, 1:])


def test_a_second_pass_matches_cells_whose_prior_was_out_of_the_range():
    images, Ks, poses = _plane_scene(2.0)
    f, h, w = len(images), H // CELL, W // CELL
    prior = np.full((f, h, w), 2.3, np.float32)
    prior[:, :, w // 2:] = 3.2  # 0.63 of the truth: below the range of 0.7-1.4x
    one = MultiViewDepthParams(neighbours=2, hypotheses=16, scale_range=(0.7, 1.4),
                               fuse="local", fuse_sigma=2.0, propagate=0.5)
    first = multiview_depth(prior, images, Ks, poses, one)
    right = np.zeros((f, h, w), bool)
    right[:, 2:-2, w // 2 + 2:-2] = True
    assert first.confident[~right].mean() > 0.3
    assert first.confident[right].mean() < 0.05
    two = multiview_depth(prior, images, Ks, poses,
                          MultiViewDepthParams(**{**one.to_mapping(), "scale_range": (0.7, 1.4),
                                                  "passes": 2}))
    # the first pass's cells stay as they were; the fill brought the right half within the
    # range, and the second pass matched it there
    assert (two.confident >= first.confident).all()
    np.testing.assert_array_equal(two.depth[first.confident], first.depth[first.confident])
    assert two.confident[right].mean() > 0.3
    err = np.abs(two.depth / 2.0 - 1.0)
    new = err[two.confident & right]
    assert np.median(new) < 0.02 and (new < 0.03).mean() > 0.85
    assert np.abs(two.depth[right] / 2.0 - 1.0).mean() < np.abs(
        first.depth[right] / 2.0 - 1.0).mean() / 2


def test_the_sweep_finds_a_textured_planes_depth_from_a_prior_15_percent_too_far():
    images, Ks, poses = _plane_scene(2.0)
    prior = np.full((len(images), H // CELL, W // CELL), 2.3, np.float32)
    params = MultiViewDepthParams(neighbours=2, hypotheses=16, scale_range=(0.7, 1.4))
    out = multiview_depth(prior, images, Ks, poses, params)
    assert out.confident.mean() > 0.3
    err = np.abs(out.depth / 2.0 - 1.0)
    # near the border a cell whose true plane no neighbour sees may take a wrong one
    # (runtime.mvdepth, step 3): a few, and on the border only
    assert (err[out.confident] < 0.03).mean() > 0.9
    inner = np.zeros(out.confident.shape, bool)
    inner[:, 2:-2, 2:-2] = True
    assert (err[out.confident & inner] < 0.03).all()
    # the cells left to the prior take the scene's correction of its scale
    assert out.scale == pytest.approx(2.0 / 2.3, rel=0.03)
    assert (err[~out.confident] < 0.03).all()
    assert (out.neighbours[:, 0] >= 0).all()
    assert (out.neighbours != np.arange(len(images))[:, None]).all()
    # fuse="prior" leaves those cells as they were
    kept = multiview_depth(prior, images, Ks, poses,
                           MultiViewDepthParams(neighbours=2, hypotheses=16,
                                                scale_range=(0.7, 1.4), fuse="prior"))
    np.testing.assert_array_equal(kept.depth[~kept.confident], np.float32(2.3))
    assert kept.scale == 1.0


def test_a_textureless_view_keeps_its_prior():
    images, Ks, poses = _plane_scene(2.0)
    images[:] = 0.5
    prior = np.full((len(images), H // CELL, W // CELL), 2.3, np.float32)
    out = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams())
    assert not out.confident.any()
    np.testing.assert_array_equal(out.depth, prior)


def test_a_single_frame_or_frames_without_baseline_keep_their_prior():
    images, Ks, poses = _plane_scene(2.0, shifts=((0.0, 0.0),))
    prior = np.full((1, H // CELL, W // CELL), 2.3, np.float32)
    out = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams())
    np.testing.assert_array_equal(out.depth, prior)
    assert (out.neighbours == -1).all()
    images, Ks, poses = _plane_scene(2.0, shifts=((0.0, 0.0), (0.001, 0.0)))  # 0.05% baseline
    out = multiview_depth(np.full((2, H // CELL, W // CELL), 2.3, np.float32), images, Ks,
                          poses, MultiViewDepthParams())
    assert (out.neighbours == -1).all()


def test_neighbours_need_a_baseline_an_axis_within_the_angle_and_the_view():
    _, Ks, poses = _plane_scene(2.0, shifts=((0.0, 0.0), (0.12, 0.0), (0.3, 0.0), (0.0, 0.0)))
    poses[3, :3, :3] = rotation_z(np.pi)[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # looks back
    prior = np.full((4, H // CELL, W // CELL), 2.0, np.float32)
    params = MultiViewDepthParams(neighbours=3, target_ratio=0.06)
    nb = choose_neighbours(poses, Ks, (W, H), prior, params)
    assert nb.shape == (4, 3)
    assert nb[0, 0] == 1  # 0.12 / 2 = 0.06: the target ratio, ranked first
    assert 3 not in nb[0] and (nb[3] == -1).all()  # the camera facing away matches none
    assert 0 not in nb[3]


def test_a_keyframe_with_too_few_confident_cells_keeps_none():
    rng = np.random.default_rng(0)
    f, s, h, w = 2, 8, 6, 8
    cost = np.full((f, s, h, w), 1.0, np.float32)
    cost[:, 3] = 0.1  # a clear minimum inside the range, on every cell
    cost[1, 3, 1:] = 1.0  # frame 1: only its first row is sure
    seen = np.ones_like(cost)
    texture = np.full((f, h, w), 0.01, np.float32)
    prior = (1.0 + rng.random((f, h, w))).astype(np.float32)
    scales = np.geomspace(0.7, 1.4, s)
    _, conf = decide(cost, seen, texture, prior, scales, MultiViewDepthParams(min_share=0.3))
    assert conf[0].all() and not conf[1].any()
    _, conf = decide(cost, seen, texture, prior, scales, MultiViewDepthParams(min_share=0.1))
    assert conf[1, 0].all() and not conf[1, 1:].any()


def _decide_numpy(cost, seen, texture, prior, scales, params):
    """decide's rule in whole-array numpy (the form it had before it was compiled)."""
    S = len(scales)
    mean = np.where(seen > 0, cost / np.maximum(seen, 1.0), 2.0)
    best = np.argmin(mean, axis=1)
    c_best = np.take_along_axis(mean, best[:, None], 1)[:, 0]
    far = np.abs(np.arange(S)[None, :, None, None] - best[:, None]) > 2
    c_far = np.where(far, mean, 9.0).min(axis=1)
    b = np.clip(best, 1, S - 2)
    cm, c0, cp = (np.take_along_axis(mean, (b + k)[:, None], 1)[:, 0] for k in (-1, 0, 1))
    den = cm - 2 * c0 + cp
    off = np.clip(np.where(den > 1e-6, 0.5 * (cm - cp) / np.maximum(den, 1e-6), 0.0), -0.5, 0.5)
    log_s = np.log(scales)
    depth = prior * np.exp(log_s[b] + off * (log_s[1] - log_s[0]))
    confident = ((1.0 - c_best > params.min_ncc) & (c_far - c_best > params.min_margin)
                 & (best > 0) & (best < S - 1) & (texture > params.min_texture))
    confident[confident.reshape(len(confident), -1).mean(axis=1) < params.min_share] = False
    return depth.astype(np.float32), confident


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_decision_equals_the_rule_in_numpy(seed):
    rng = np.random.default_rng(seed)
    f, s, h, w = 4, 12, 10, 14
    seen = rng.integers(0, 3, (f, s, h, w)).astype(np.float32)
    cost = (rng.random((f, s, h, w)) * 2 * seen).astype(np.float32)
    cost[:, 5, 2:6] = 0.05 * seen[:, 5, 2:6]  # a clear minimum over a block of cells
    texture = (rng.random((f, h, w)) * 1e-3).astype(np.float32)
    prior = (0.5 + 3 * rng.random((f, h, w))).astype(np.float32)
    scales = np.geomspace(0.3, 1.4, s)
    params = MultiViewDepthParams(min_share=0.02)
    depth, conf = decide(cost, seen, texture, prior, scales, params)
    want_depth, want_conf = _decide_numpy(cost, seen, texture, prior, scales, params)
    assert conf.any() and not conf.all()
    np.testing.assert_array_equal(conf, want_conf)
    np.testing.assert_allclose(depth, want_depth, rtol=1e-6)


def test_params_round_trip_and_refuse_what_is_malformed():
    p = MultiViewDepthParams(neighbours=2, hypotheses=8, scale_range=(0.7, 1.4))
    assert MultiViewDepthParams.from_mapping(p.to_mapping()) == p
    assert MultiViewDepthParams.from_mapping({}) == MultiViewDepthParams()
    for bad, match in (({"neighbors": 2}, r"unknown parameters \['neighbors'\]"),
                       ({"hypotheses": 2}, r"hypotheses must be an integer in \[3, 256\]"),
                       ({"neighbours": True}, "neighbours must be an integer"),
                       ({"scale_range": [1.4, 0.7]}, "scale_range must be"),
                       ({"min_ncc": float("nan")}, "min_ncc must be a finite number"),
                       ({"fuse": "all"}, "fuse must be 'scene', 'prior' or 'local'"),
                       ({"fuse_sigma": 0}, "fuse_sigma and fuse_strength must be positive"),
                       ({"propagate": -0.1}, "propagate must be 0"),
                       ({"propagate": "yes"}, "propagate must be a finite number"),
                       ({"passes": 0}, r"passes must be an integer in \[1, 4\]"),
                       ({"passes": 5}, r"passes must be an integer in \[1, 4\]"),
                       ({"pass_ranges": [[0.7, 1.4]]}, "pass_ranges must be a list"),
                       ({"pass_ranges": [[1.4, 0.7, 8]]}, "pass_ranges must be a list"),
                       ({"pass_ranges": [[0.7, 1.4, 8.0]]}, "pass_ranges must be a list"),
                       ({"pass_ranges": [[0.7, 1.4, 2]]}, "pass_ranges must be a list"),
                       ({"pass_ranges": [[0.7, 1.4, 8]] * 5}, "pass_ranges must be a list"),
                       ({"pass_ranges": [[0.7, 1.4, 8]], "passes": 2},
                        r"pass_ranges sets every pass; leave out \['passes'\]"),
                       ({"consistency": 1.0}, "consistency must be 0"),
                       ({"consistency": -0.1}, "consistency must be 0")):
        with pytest.raises(ValueError, match=match):
            MultiViewDepthParams.from_mapping(bad)
    with pytest.raises(ValueError, match="must be an object"):
        MultiViewDepthParams.from_mapping([1, 2])  # type: ignore[arg-type]
    ranged = MultiViewDepthParams.from_mapping({"pass_ranges": [[0.3, 1.4, 16], [0.7, 1.4, 8]],
                                                "consistency": 0.1})
    section = ranged.to_mapping()
    assert section["pass_ranges"] == [[0.3, 1.4, 16], [0.7, 1.4, 8]]
    assert not {"passes", "scale_range", "hypotheses"} & set(section)
    assert MultiViewDepthParams.from_mapping(section) == ranged
    assert [len(s) for s in ranged.pass_scales()] == [16, 8]
    assert [len(s) for s in p.pass_scales()] == [8]


def test_images_that_do_not_match_the_depth_grid_are_refused():
    images, Ks, poses = _plane_scene(2.0)
    prior = np.full((len(images), 10, 16), 2.0, np.float32)  # 48 / 10 is no stride
    with pytest.raises(ValueError, match="integer stride"):
        multiview_depth(prior, images, Ks, poses, MultiViewDepthParams())
    with pytest.raises(ValueError, match="K_net and poses must have shapes"):
        multiview_depth(np.full((len(images), 12, 16), 2.0, np.float32), images, Ks[:2], poses,
                        MultiViewDepthParams())


def test_the_local_ratio_follows_nearby_confident_cells_and_falls_back_to_the_scene():
    f, h, w = 2, 30, 40
    prior = np.full((f, h, w), 2.0, np.float32)
    swept = prior.copy()
    confident = np.zeros((f, h, w), bool)
    confident[0, :4, :4] = True  # frame 0: a sure corner, 20% nearer than the prior
    swept[0, :4, :4] = 1.6
    r = local_ratio(swept, prior, confident, 1.1, sigma=3.0, strength=0.01)
    assert r.shape == (f, h, w) and r.dtype == np.float32
    assert r[0, 3, 3] == pytest.approx(0.8, abs=0.015)  # at the sure cells: theirs
    assert 0.8 < r[0, 4, 4] < r[0, 6, 6] < r[0, 10, 10] < 1.1  # then towards the scene's
    assert r[0, -1, -1] == pytest.approx(1.1, abs=1e-3)  # far from them: the scene's
    assert np.allclose(r[1], 1.1)  # a frame with none: the scene's everywhere
    # more strength pulls even the sure cells' neighbours towards the scene's factor
    pulled = local_ratio(swept, prior, confident, 1.1, sigma=3.0, strength=1.0)
    assert r[0, 4, 4] + 0.1 < pulled[0, 4, 4] < 1.1


def _zbuffer_reference(depth, confident, Kc, poses, cell):
    f, h, w = depth.shape
    out = np.full((f, h, w), np.inf)
    for i in range(f):
        for y, x in zip(*np.nonzero(confident[i])):
            ray = np.linalg.inv(Kc[i]) @ np.array([(x + 0.5) * cell, (y + 0.5) * cell, 1.0])
            world = poses[i, :3, :3] @ (ray * depth[i, y, x]) + poses[i, :3, 3]
            for j in range(f):
                if j == i:
                    continue
                cam = poses[j, :3, :3].T @ (world - poses[j, :3, 3])
                if cam[2] <= MIN_Z:
                    continue
                q = Kc[j] @ cam
                u, v = q[0] / q[2] / cell, q[1] / q[2] / cell
                if 0 <= u < w and 0 <= v < h:
                    out[j, int(v), int(u)] = min(out[j, int(v), int(u)], cam[2])
    return out


@pytest.mark.parametrize("sigma", [1.0, 2.6, 3.0])
def test_the_local_ratio_blurs_every_keyframe_as_if_alone(sigma):
    # all keyframes go through one blur, stacked with zero rows between them: each must come
    # out as its own blur with zeros beyond its border would give it
    import cv2

    rng = np.random.default_rng(0)
    f, h, w = 3, 9, 12
    prior = (1.0 + rng.random((f, h, w))).astype(np.float32)
    swept = (prior * (0.8 + 0.4 * rng.random((f, h, w)))).astype(np.float32)
    confident = rng.random((f, h, w)) < 0.3
    got = local_ratio(swept, prior, confident, 1.1, sigma, 0.01)
    log_r = np.where(confident, np.log(swept / prior), 0.0).astype(np.float32)
    for i in range(f):
        c = confident[i].astype(np.float32)
        num = cv2.GaussianBlur(log_r[i] * c, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(c, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        want = np.exp((num + 0.01 * np.log(1.1)) / (den + 0.01))
        np.testing.assert_allclose(got[i], want, rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_zbuffer_equals_its_reference(seed):
    _, prior, Kc, poses = _random_inputs(seed)
    depth = prior[:, ::4, ::4].copy()
    confident = np.random.default_rng(seed).random(depth.shape) < 0.4
    got = project_confident(depth, confident, Kc, poses, 4)
    want = _zbuffer_reference(depth, confident, Kc, poses, 4)
    assert np.isfinite(got).sum() > 20
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-5)
    assert np.isinf(project_confident(depth, np.zeros_like(confident), Kc, poses, 4)).all()


def test_a_keyframe_the_sweep_misses_takes_its_scale_from_the_others_points():
    images, Ks, poses = _plane_scene(2.0)
    prior = np.full((len(images), H // CELL, W // CELL), 2.3, np.float32)
    prior[1] = 3.2  # the true 2.0 lies below its range (2.24-4.48): none of its cells is sure
    base = dict(neighbours=2, hypotheses=16, scale_range=(0.7, 1.4), fuse="local")
    alone = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams(**base))
    assert not alone.confident[1].any() and alone.confident[0].mean() > 0.3
    # without the others' points frame 1 keeps its prior times the scene's factor: 39% off
    assert alone.scale == pytest.approx(2.0 / 2.3, rel=0.03)
    assert np.median(alone.depth[1]) == pytest.approx(3.2 * alone.scale, rel=0.01)
    # the sure cells of frames 0, 2 and 3 seen from frame 1 carry the plane's depth there
    shared = multiview_depth(prior, images, Ks, poses,
                             MultiViewDepthParams(**base, propagate=0.5))
    assert not shared.confident[1].any()
    assert np.median(np.abs(shared.depth[1] / 2.0 - 1.0)) < 0.03
    np.testing.assert_array_equal(shared.depth[shared.confident],
                                  alone.depth[alone.confident])
    # the others' unsure cells are filled from their neighbourhood: the plane's depth
    for i in (0, 2, 3):
        assert np.median(np.abs(shared.depth[i][~shared.confident[i]] / 2.0 - 1.0)) < 0.03


def test_pass_ranges_give_each_pass_its_own_range():
    images, Ks, poses = _plane_scene(2.0)
    prior = np.full((len(images), H // CELL, W // CELL), 3.4, np.float32)  # 0.59 of the truth
    base = dict(neighbours=2, fuse="local", fuse_sigma=2.0)
    regular = multiview_depth(prior, images, Ks, poses,
                              MultiViewDepthParams(**base, hypotheses=16, scale_range=(0.7, 1.4),
                                                   passes=2))
    assert regular.confident.mean() < 0.05  # below the range, and the fill cannot bring it in
    wide = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams(
        **base, pass_ranges=((0.4, 1.4, 24), (0.7, 1.4, 8))))
    assert wide.confident.mean() > 0.3
    err = np.abs(wide.depth / 2.0 - 1.0)
    assert np.median(err[wide.confident]) < 0.02
    assert np.median(err) < 0.03 < np.median(np.abs(regular.depth / 2.0 - 1.0))
    # a pass that decides nothing does not end the ones after it when their ranges differ
    late = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams(
        **base, pass_ranges=((0.7, 1.4, 16), (0.4, 1.4, 24))))
    assert late.confident.mean() > 0.3


def test_consistency_keeps_what_a_neighbour_confirms():
    _, Ks, poses = _plane_scene(2.0)
    f, h, w = len(Ks), H // CELL, W // CELL
    depth = np.full((f, h, w), 2.0, np.float32)
    confident = np.ones((f, h, w), bool)
    nbrs = np.array([[1, 2], [0, 2], [0, 1], [0, 1]])
    cand = np.zeros((f, h, w), bool)
    cand[0, 4:8, 4:10] = True
    # on the plane: frame 1 and 2 see the same point at the same depth
    assert (consistent_cells(depth, cand, confident, Ks, poses, nbrs, CELL, 0.05) == cand).all()
    # 25% too near: where it lands in the neighbours the plane is 2.0 m away, not 1.5
    wrong = depth.copy()
    wrong[0, 4:8, 4:10] = 1.5
    assert not consistent_cells(wrong, cand, confident, Ks, poses, nbrs, CELL, 0.05).any()
    # a band wider than the error lets it through
    assert consistent_cells(wrong, cand, confident, Ks, poses, nbrs, CELL, 0.4)[cand].all()
    # where the neighbours' cells are not confident, nothing confirms
    alone = confident.copy()
    alone[1:] = False
    assert not consistent_cells(depth, cand, alone, Ks, poses, nbrs, CELL, 0.05).any()
    # a neighbour of -1 confirms nothing; the one left still does
    assert (consistent_cells(depth, cand, confident, Ks, poses,
                             np.array([[-1, 2], [0, -1], [0, 1], [0, 1]]), CELL, 0.05)
            == cand).all()
    none = np.zeros_like(cand)
    assert not consistent_cells(depth, none, confident, Ks, poses, nbrs, CELL, 0.05).any()


def test_consistency_drops_a_false_match_and_keeps_the_planes_cells():
    images, Ks, poses = _plane_scene(2.0)
    prior = np.full((len(images), H // CELL, W // CELL), 2.3, np.float32)
    base = dict(neighbours=2, hypotheses=16, scale_range=(0.7, 1.4))
    plain = multiview_depth(prior, images, Ks, poses, MultiViewDepthParams(**base))
    checked = multiview_depth(prior, images, Ks, poses,
                              MultiViewDepthParams(**base, consistency=0.05))
    assert (checked.confident <= plain.confident).all()
    inner = np.zeros(plain.confident.shape, bool)
    inner[:, 2:-2, 2:-2] = True
    # the true matches are mutual: nearly all of the inner ones stay
    assert checked.confident[inner & plain.confident].mean() > 0.9
    # near the border the sweep alone took wrong planes (runtime.mvdepth, step 3); no
    # neighbour confirms them
    assert (np.abs(plain.depth / 2.0 - 1.0)[plain.confident] > 0.03).any()
    err = np.abs(checked.depth / 2.0 - 1.0)
    assert (err[checked.confident] < 0.03).all()
