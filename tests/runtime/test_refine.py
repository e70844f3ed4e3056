"""runtime.refine: detected boxes fitted to the frames' 2D boxes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from runtime.boxes import box_iou_3d
from runtime.glue import GlueParams, RawDetections, refine_detections
from runtime.refine import (
    RefineParams,
    fit_boxes,
    fit_cost,
    multiview_support,
    pad_frame_boxes,
    project_rects,
    rects_jacobian,
    refine_boxes,
)

SIZE = (160, 120)
K = np.array([[120.0, 0.0, 80.0], [0.0, 120.0, 60.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera: x right, y down, z forward) at ``eye`` facing
    ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def ring(n: int = 12, radius: float = 3.5, height: float = 1.4, span: float = 1.6) -> np.ndarray:
    """(n, 4, 4) poses on an arc around the origin, all facing it."""
    angles = np.linspace(-span / 2, span / 2, n)
    return np.stack([look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]),
                             np.array([0.0, 0.0, 0.4])) for a in angles])


GT = np.array([[0.0, 0.0, 0.45, 0.5, 0.5, 0.9, 0.3],  # chair
               [0.3, -1.1, 0.4, 1.2, 0.7, 0.8, -0.4],  # table
               [-0.6, 0.9, 0.45, 0.5, 0.5, 0.9, 1.2]])  # another chair
GT_LABELS = np.array([0, 1, 0])


def frame_boxes(poses: np.ndarray, shrink: float = 0.9, hull: np.ndarray | None = None,
                Ks: np.ndarray | None = None, objects: np.ndarray = GT,
                object_labels: np.ndarray = GT_LABELS) -> tuple[list, list]:
    """The 2D boxes a detector would give: each object's projected box a little smaller than
    the box itself (a silhouette inside its box), clipped to the image, dropped when off it;
    with ``hull`` (T, 3) the projections of that unit-frame shape in every object instead.
    Ks: (F, 3, 3) each frame's intrinsics (default: K in every frame); objects (N, 7) and
    object_labels (N,): what the frames see (default: GT)."""
    small = objects.copy()
    small[:, 3:6] *= shrink
    Ks = np.broadcast_to(K, (len(poses), 3, 3)) if Ks is None else Ks
    hulls = None if hull is None else np.broadcast_to(hull, (len(objects), len(hull), 3))
    rects, front = project_rects(small, np.linalg.inv(poses), Ks, hulls)
    boxes, labels = [], []
    for j in range(len(poses)):
        r = np.clip(rects[:, j], 0.0, [SIZE[0], SIZE[1], SIZE[0], SIZE[1]])
        ok = front[:, j] & (r[:, 2] - r[:, 0] > 2) & (r[:, 3] - r[:, 1] > 2)
        boxes.append(r[ok])
        labels.append(object_labels[ok])
    return boxes, labels


def detected(shift: float = 0.25, seed: int = 0) -> np.ndarray:
    """The ground truth as a depth-smeared detector sees it: centres off by ``shift`` metres,
    sizes 15% off, headings 0.15 rad off."""
    rng = np.random.default_rng(seed)
    out = GT.copy()
    d = rng.normal(size=(len(GT), 3))
    out[:, :3] += shift * d / np.linalg.norm(d, axis=1, keepdims=True)
    out[:, 3:6] *= 1.15
    out[:, 6] += 0.15
    return out


def test_refine_boxes_moves_displaced_centres_onto_their_objects():
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, RefineParams())
    before = np.linalg.norm(det[:, :3] - GT[:, :3], axis=1)
    after = np.linalg.norm(fitted[:, :3] - GT[:, :3], axis=1)
    assert (views >= 3).all()
    assert (after < 0.06).all(), (before, after)
    np.testing.assert_array_equal(fitted[:, 3:6], det[:, 3:6])  # the size is put back
    assert (np.abs(fitted[:, 6] - GT[:, 6]) < np.abs(det[:, 6] - GT[:, 6])).all()
    iou_before = np.diag(box_iou_3d(det, GT))
    iou_after = np.diag(box_iou_3d(fitted, GT))
    assert (iou_after > iou_before + 0.1).all(), (iou_before, iou_after)


def test_refine_boxes_keeps_the_heading_without_fit_yaw():
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    fitted, _, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE,
                             RefineParams(fit_yaw=False))
    np.testing.assert_array_equal(fitted[:, 6], det[:, 6])
    assert (np.linalg.norm(fitted[:, :3] - GT[:, :3], axis=1) < 0.1).all()


def test_refine_boxes_leaves_boxes_seen_in_too_few_frames():
    poses = ring()[:2]
    fb, fl = frame_boxes(poses)
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, RefineParams())
    np.testing.assert_array_equal(fitted, det)
    np.testing.assert_array_equal(views, 0)


def test_refine_boxes_matches_only_boxes_of_the_detections_class():
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    other = [np.where(lab == 0, 2, 3) for lab in fl]  # every 2D box of another class
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, other, K, poses, SIZE, RefineParams())
    np.testing.assert_array_equal(fitted, det)
    np.testing.assert_array_equal(views, 0)


def test_refine_boxes_keeps_a_box_whose_fit_would_move_it_too_far():
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected(shift=0.25)
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE,
                                 RefineParams(max_shift=0.05))
    np.testing.assert_array_equal(fitted, det)
    np.testing.assert_array_equal(views, 0)


def test_refine_boxes_ignores_clipped_edges():
    """A camera close to the objects clips their 2D boxes at the image border; the clipped
    edges are not fitted, so the fit stays as good as from the free edges alone."""
    poses = ring(n=12, radius=2.0)
    fb, fl = frame_boxes(poses)
    assert any((b[:, [0, 1]] <= 0).any() or (b[:, 2] >= SIZE[0]).any() or
               (b[:, 3] >= SIZE[1]).any() for b in fb if len(b))
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, RefineParams())
    moved = views > 0
    assert moved.any()
    err = np.linalg.norm(fitted[moved, :3] - GT[moved, :3], axis=1)
    assert (err < 0.08).all(), err


def centre_errors(boxes: np.ndarray, truth: np.ndarray = GT) -> np.ndarray:
    """(N,) metres between the boxes' centres and the true ones."""
    return np.linalg.norm(boxes[:, :3] - truth[:, :3], axis=1)


def test_refine_boxes_holds_up_to_pixel_noise_on_the_2d_boxes():
    """Every edge of every 2D box off by N(0, 1 px): a pixel is 3 cm across at the objects'
    3.5 m, and the fit spreads it over the ~48 edges of 12 frames, so the centres still land
    within a few centimetres of the objects (0.25 m off before)."""
    poses = ring()
    fb, fl = frame_boxes(poses)
    rng = np.random.default_rng(0)
    noisy = [b + rng.normal(0.0, 1.0, b.shape) for b in fb]
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, noisy, fl, K, poses, SIZE, RefineParams())
    assert (views >= 3).all()
    assert centre_errors(fitted).max() < 0.06, centre_errors(fitted)
    assert (np.diag(box_iou_3d(fitted, GT)) > np.diag(box_iou_3d(det, GT)) + 0.1).all()


def test_refine_boxes_discounts_outlier_2d_boxes():
    """In 3 of the 12 frames every 2D box is 25 px to one side (another object's, a bad
    detection): the Cauchy weights leave those frames' edges out of the fit, which lands as
    near as from the good frames alone; plain least squares (robust_px huge) is dragged off.
    A spurious box of the same class in every frame, away from the objects, changes nothing."""
    poses = ring()
    fb, fl = frame_boxes(poses)
    bad = [b + [25.0, 0.0, 25.0, 0.0] if j in (1, 5, 9) else b for j, b in enumerate(fb)]
    det = detected()
    robust, views, _ = refine_boxes(det, GT_LABELS, bad, fl, K, poses, SIZE, RefineParams())
    plain, _, _ = refine_boxes(det, GT_LABELS, bad, fl, K, poses, SIZE,
                               RefineParams(robust_px=1e6))
    assert (views >= 3).all()
    assert centre_errors(robust).max() < 0.02, centre_errors(robust)
    assert centre_errors(plain).max() > 0.1, centre_errors(plain)
    clean, _, clean_support = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE,
                                           RefineParams())
    spurious = np.array([[2.0, 2.0, 14.0, 12.0]])  # a corner of the image no object reaches
    rects = project_rects(GT, np.linalg.inv(poses), np.broadcast_to(K, (len(poses), 3, 3)))[0]
    assert ((rects[..., 0] > spurious[0, 2]) | (rects[..., 1] > spurious[0, 3])).all()
    extra_b = [np.vstack([b, spurious]) for b in fb]
    extra_l = [np.append(lab, 0) for lab in fl]
    again, _, support = refine_boxes(det, GT_LABELS, extra_b, extra_l, K, poses, SIZE,
                                     RefineParams())
    np.testing.assert_array_equal(again, clean)
    np.testing.assert_array_equal(support, clean_support)


# two chairs side by side, 0.7 m apart, and their detections pulled towards each other (the
# scattered points of both smeared between them), 10% too large
PAIR = np.array([[0.0, -0.35, 0.45, 0.5, 0.5, 0.9, 0.0], [0.0, 0.35, 0.45, 0.5, 0.5, 0.9, 0.0]])
PAIR_LABELS = np.array([0, 0])
PAIR_DETECTED = PAIR + [[0.0, 0.2, 0.0, 0.05, 0.05, 0.09, 0.0],
                        [0.0, -0.2, 0.0, 0.05, 0.05, 0.09, 0.0]]


def test_two_chairs_side_by_side_each_fit_their_own_2d_box():
    """Two detections of one class whose projections overlap both chairs' 2D boxes: each is
    matched to the box it overlaps most and fitted onto its own chair; where one chair's
    box is missing (every other frame) the other's box, the only one left to compete for,
    does not pull its detection over, and both survive the NMS after the fit."""
    poses = ring()
    fb, fl = frame_boxes(poses, objects=PAIR, object_labels=PAIR_LABELS)
    assert all(len(b) == 2 for b in fb)
    fitted, views, support = refine_boxes(PAIR_DETECTED, PAIR_LABELS, fb, fl, K, poses, SIZE,
                                          RefineParams())
    assert (views == len(poses)).all()
    assert centre_errors(fitted, PAIR).max() < 0.01, centre_errors(fitted, PAIR)
    missing = [b[:1] if j % 2 == 0 else b for j, b in enumerate(fb)]  # chair 1 unseen
    missing_l = [lab[:1] if j % 2 == 0 else lab for j, lab in enumerate(fl)]
    half, _, half_support = refine_boxes(PAIR_DETECTED, PAIR_LABELS, missing, missing_l, K,
                                         poses, SIZE, RefineParams())
    assert centre_errors(half, PAIR).max() < 0.02, centre_errors(half, PAIR)
    assert half_support[1] < support[1] and half_support[0] == pytest.approx(support[0])
    raw = RawDetections(boxes=PAIR_DETECTED, labels=PAIR_LABELS,
                        scores=np.array([0.9, 0.8], np.float32),
                        class_probs=np.eye(9, dtype=np.float32)[PAIR_LABELS],
                        proposal=np.array([3, 4]))
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    out = refine_detections(raw, missing, missing_l, Ks, poses,
                            glue_params(refine=RefineParams()))
    np.testing.assert_array_equal(np.sort(out.proposal), [3, 4])
    np.testing.assert_allclose(out.boxes[np.argsort(out.proposal)], half, rtol=0, atol=1e-12)


def zoom_intrinsics(n: int, seed: int = 5) -> np.ndarray:
    """(n, 3, 3) intrinsics of a camera that zooms along the path (focal 90 to 170 px) with
    its principal point a few pixels off the centre, another in every frame."""
    rng = np.random.default_rng(seed)
    Ks = np.repeat(K[None], n, axis=0)
    Ks[:, 0, 0] = Ks[:, 1, 1] = np.linspace(90.0, 170.0, n)
    Ks[:, 0, 2] += rng.uniform(-8.0, 8.0, n)
    Ks[:, 1, 2] += rng.uniform(-6.0, 6.0, n)
    return Ks


def test_refine_boxes_projects_each_frame_with_its_own_intrinsics():
    """2D boxes of a zooming camera: fitted with each frame's K the centres land as near as
    with one fixed camera; with one K for all frames they land decimetres off."""
    poses = ring()
    Ks = zoom_intrinsics(len(poses))
    fb, fl = frame_boxes(poses, Ks=Ks)
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, fb, fl, Ks, poses, SIZE, RefineParams())
    assert (views >= 3).all()
    assert centre_errors(fitted).max() < 0.006, centre_errors(fitted)
    one_k, _, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, RefineParams())
    assert centre_errors(one_k).min() > 0.1, centre_errors(one_k)
    # the glue leaves out frames of unknown boxes and keeps each other frame's own K
    raw = RawDetections(boxes=det, labels=GT_LABELS, scores=np.array([0.9, 0.8, 0.7], np.float32),
                        class_probs=np.eye(9, dtype=np.float32)[GT_LABELS],
                        proposal=np.arange(3))
    unknown = [None if j % 4 == 1 else b for j, b in enumerate(fb)]
    kept = [j for j in range(len(poses)) if j % 4 != 1]
    out = refine_detections(raw, unknown, fl, Ks, poses, glue_params(refine=RefineParams()))
    want, _, _ = refine_boxes(det, GT_LABELS, [fb[j] for j in kept], [fl[j] for j in kept],
                              Ks[kept], poses[kept], SIZE, RefineParams())
    np.testing.assert_array_equal(out.boxes[np.argsort(out.proposal)], want)


def test_refine_boxes_of_nothing_is_nothing():
    poses = ring()
    fb, fl = frame_boxes(poses)
    fitted, views, _ = refine_boxes(np.zeros((0, 7)), np.zeros(0, np.int64), fb, fl, K, poses,
                                    SIZE, RefineParams())
    assert fitted.shape == (0, 7) and views.shape == (0,)
    det = detected()
    fitted, views, _ = refine_boxes(det, GT_LABELS, [], [], K, poses[:0], SIZE, RefineParams())
    np.testing.assert_array_equal(fitted, det)
    fitted, views, _ = refine_boxes(det, GT_LABELS, [np.zeros((0, 4))] * len(poses),
                                 [np.zeros(0, np.int64)] * len(poses), K, poses, SIZE,
                                 RefineParams())
    np.testing.assert_array_equal(fitted, det)
    np.testing.assert_array_equal(views, 0)


def test_refine_params_from_mapping_validates_every_key():
    assert RefineParams.from_mapping({}) == RefineParams()
    assert RefineParams.from_mapping({"min_views": 4, "robust_px": 3}).robust_px == 3.0
    with pytest.raises(ValueError, match="unknown parameters \\['min_view'\\]"):
        RefineParams.from_mapping({"min_view": 4})
    with pytest.raises(ValueError, match="refine.fit_yaw must be true or false"):
        RefineParams.from_mapping({"fit_yaw": 1})
    with pytest.raises(ValueError, match="refine.min_views must be a int"):
        RefineParams.from_mapping({"min_views": 2.5})
    with pytest.raises(ValueError, match="refine.max_shift must be positive"):
        RefineParams.from_mapping({"max_shift": -1.0})
    with pytest.raises(ValueError, match="refine.min_iou must be in"):
        RefineParams.from_mapping({"min_iou": 1.5})
    with pytest.raises(ValueError, match="must be an object"):
        RefineParams.from_mapping([1, 2])  # type: ignore[arg-type]


def glue_params(**over) -> GlueParams:
    base = dict(image_size=SIZE, feature_stride=4, point_sampling="scatter", min_spacing=0.04,
                max_points=1000, grid_spacing=0.16, multiview=True, surface_filter=True,
                knn_k=8, voxel_size=0.04, unet_levels=2, num_proposals=16, vote_radius=0.3,
                vote_nsample=8, nms_iou=0.25, score_threshold=0.05, max_detections=16)
    base.update(over)
    return GlueParams(**base)


def test_glue_params_read_the_refinement_from_the_config():
    cfg = {**dataclasses.asdict(glue_params()), "unet_channels": [8, 16],
           "refine": {"min_views": 4}}
    assert GlueParams.from_config(cfg).refine == RefineParams(min_views=4)
    cfg.pop("refine")
    assert GlueParams.from_config(cfg).refine is None
    with pytest.raises(ValueError, match="refine: unknown parameters"):
        GlueParams.from_config({**cfg, "refine": {"views": 4}})


def test_refine_detections_fits_and_merges_the_duplicates_of_one_object():
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    dup = det[0].copy()
    dup[:3] = GT[0, :3] + [0.0, 0.3, -0.05]  # a second detection of the first chair
    boxes = np.vstack([det, dup])
    raw = RawDetections(boxes=boxes, labels=np.array([0, 1, 0, 0]),
                        scores=np.array([0.9, 0.8, 0.7, 0.6], np.float32),
                        class_probs=np.eye(9, dtype=np.float32)[[0, 1, 0, 0]],
                        proposal=np.array([5, 2, 7, 1]))
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    out = refine_detections(raw, fb, fl, Ks, poses, glue_params(refine=RefineParams()))
    np.testing.assert_array_equal(out.proposal, [5, 2, 7])  # the duplicate went
    support = multiview_support(out.boxes, out.labels, *pad_frame_boxes(fb, fl),
                                np.linalg.inv(poses), Ks, SIZE)
    assert (support > 0.5).all() and (support < 1.0).all()  # the 2D boxes are a little smaller
    np.testing.assert_allclose(out.scores, raw.scores[:3] * np.sqrt(support), rtol=1e-6)
    assert (np.linalg.norm(out.boxes[:, :3] - GT[:, :3], axis=1) < 0.06).all()
    kept = refine_detections(raw, fb, fl, Ks, poses,
                             glue_params(refine=RefineParams(rescore=0.0)))
    np.testing.assert_array_equal(kept.scores, raw.scores[:3])
    high = refine_detections(raw, fb, fl, Ks, poses, glue_params(refine=RefineParams()),
                             score_threshold=0.6)
    np.testing.assert_array_equal(high.proposal, out.proposal[out.scores >= 0.6])
    # frames given no boxes (None) take no part; without the refinement nothing changes
    out = refine_detections(raw, [None] * len(poses), [None] * len(poses), Ks, poses,
                            glue_params(refine=RefineParams(rescore=0.0)))
    np.testing.assert_array_equal(out.boxes, raw.boxes)  # unmoved, and apart: all kept
    assert refine_detections(raw, fb, fl, Ks, poses, glue_params()) is raw


@pytest.mark.parametrize("with_hulls", [False, True])
def test_compiled_rects_match_the_numpy_projection(with_hulls):
    """project_rects (compiled) against the numpy projection that rects_jacobian runs, on
    boxes in front of, straddling and behind the cameras (in_front and the NEAR clamp)."""
    from runtime.refine import _project

    rng = np.random.default_rng(3)
    poses = ring()
    w2c = np.linalg.inv(poses)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    boxes = np.concatenate([detected(), GT])
    boxes = np.concatenate([boxes, boxes + [4.0, 0, 0, 0, 0, 0, 0], boxes * [9, 9, 1, 1, 1, 1, 1]])
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, len(boxes))
    hulls = (np.broadcast_to(PANEL, (len(boxes),) + PANEL.shape) if with_hulls else None)
    rects, front = project_rects(boxes, w2c, Ks, hulls)
    ref_rects, ref_front, _ = _project(boxes, w2c, Ks, hulls, jacobian=False)
    np.testing.assert_array_equal(front, ref_front)
    assert front.any() and not front.all()
    np.testing.assert_allclose(rects, ref_rects, rtol=1e-12, atol=1e-9)


def test_rects_jacobian_agrees_with_finite_differences():
    poses = ring()
    w2c = np.linalg.inv(poses)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    boxes = detected()
    rects, jac = rects_jacobian(boxes, w2c, Ks)
    # compiled rects, numpy with the Jacobian: the same arithmetic up to rounding
    np.testing.assert_allclose(rects, project_rects(boxes, w2c, Ks)[0], rtol=1e-12, atol=1e-9)
    step = 1e-6
    for a in range(7):
        moved = boxes.copy()
        moved[:, a] += step
        numeric = (project_rects(moved, w2c, Ks)[0] - rects) / step
        np.testing.assert_allclose(jac[..., a], numeric, atol=1e-3 * np.abs(jac).max())


def test_multiview_support_is_zero_for_a_box_no_frame_bears_out():
    poses = ring()
    fb, fl = frame_boxes(poses)
    w2c = np.linalg.inv(poses)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    ghost = np.array([[0.0, 2.0, 0.45, 0.5, 0.5, 0.9, 0.0]])  # where no object stands
    behind = np.array([[9.0, 0.0, 0.45, 0.5, 0.5, 0.9, 0.0]])  # behind every camera
    support = multiview_support(np.vstack([GT[:1], ghost, behind]), np.array([0, 0, 0]),
                                *pad_frame_boxes(fb, fl), w2c, Ks, SIZE)
    assert support[0] > 0.5 and support[1] < 0.05 and support[2] == 0.0


def test_fit_boxes_kernel_agrees_with_the_numpy_reference():
    from runtime.reference import fit_boxes_reference
    from runtime.refine import match_views

    poses = ring(n=12, radius=2.5)  # near enough that some edges are clipped
    fb, fl = frame_boxes(poses)
    w2c = np.linalg.inv(poses)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    det = detected()
    rects, front = project_rects(det, w2c, Ks)
    targets, edges = match_views(rects, front, GT_LABELS, *pad_frame_boxes(fb, fl), SIZE,
                                 RefineParams())
    assert edges.any(axis=(1, 2)).all() and not edges.all()
    reg = np.array([1e-6] * 3 + [75.0] * 3 + [75.0])
    for steps in (1, 4):
        got = fit_boxes(det, det, targets, edges, w2c, Ks, reg, 2.0, steps)
        want = fit_boxes_reference(det, det, targets, edges, w2c, Ks, reg, 2.0, steps)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    for fit in (fit_boxes, fit_boxes_reference):  # no detection to fit (the bench met one)
        assert fit(det[:0], det[:0], targets[:0], edges[:0], w2c, Ks, reg, 2.0, 4).shape == (0, 7)


def test_a_display_threshold_only_drops_detections_it_never_moves_one():
    """Refining only the detections at or above a display threshold gives exactly the
    detections of refining every candidate and then dropping those below it."""
    poses = ring()
    fb, fl = frame_boxes(poses)
    rng = np.random.default_rng(4)
    boxes = np.vstack([detected(seed=s) for s in range(4)])  # four detections per object
    n = len(boxes)
    labels = np.tile(GT_LABELS, 4)
    raw = RawDetections(boxes=boxes, labels=labels,
                        scores=np.sort(rng.uniform(0.1, 1.0, n))[::-1].astype(np.float32),
                        class_probs=np.eye(9, dtype=np.float32)[labels], proposal=np.arange(n))
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    params = glue_params(refine=RefineParams())
    every = refine_detections(raw, fb, fl, Ks, poses, params)
    for thr in (0.3, 0.5, 0.8):
        shown = refine_detections(raw, fb, fl, Ks, poses, params, score_threshold=thr)
        want = every.scores >= thr
        np.testing.assert_array_equal(shown.proposal, every.proposal[want])
        np.testing.assert_array_equal(shown.boxes, every.boxes[want])
        np.testing.assert_array_equal(shown.scores, every.scores[want])


def test_frames_without_known_boxes_take_no_part_in_the_refinement():
    """A frame given no 2D boxes (None) is left out, as if it were not there; an empty array
    is a frame that saw nothing and lowers the support of what it should have seen."""
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    raw = RawDetections(boxes=det, labels=GT_LABELS,
                        scores=np.array([0.9, 0.8, 0.7], np.float32),
                        class_probs=np.eye(9, dtype=np.float32)[GT_LABELS],
                        proposal=np.arange(3))
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    params = glue_params(refine=RefineParams())
    unknown = [None if j % 3 == 0 else b for j, b in enumerate(fb)]
    out = refine_detections(raw, unknown, fl, Ks, poses, params)
    kept = [j for j in range(len(poses)) if j % 3]
    want = refine_detections(raw, [fb[j] for j in kept], [fl[j] for j in kept], Ks[kept],
                             poses[kept], params)
    np.testing.assert_array_equal(out.boxes, want.boxes)
    np.testing.assert_array_equal(out.scores, want.scores)
    empty = [np.zeros((0, 4)) if j % 3 == 0 else b for j, b in enumerate(fb)]
    none = [np.zeros(0, np.int64) if j % 3 == 0 else lab for j, lab in enumerate(fl)]
    blind = refine_detections(raw, empty, none, Ks, poses, params)
    assert (blind.scores < out.scores).all()


# --- class hulls: silhouettes other than the box's -----------------------------------------

# a panel at the back of its box (a monitor, a chair's back): x in [-0.5, -0.3] of the unit
# frame, the full width and height; its 2D boxes (frame_boxes with hull=PANEL) are far
# smaller than the box's projection
PANEL = np.array([[x, y, z] for x in (-0.5, -0.3) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def hull_params(points: np.ndarray, **kw) -> RefineParams:
    return RefineParams.from_mapping({"hulls": [points.tolist()] * 2, **kw})


def test_corner_hulls_refine_exactly_as_the_boxes():
    from runtime.boxes import UNIT_CORNERS

    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    plain = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, RefineParams())
    hulled = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, hull_params(UNIT_CORNERS))
    for a, b in zip(plain, hulled):
        np.testing.assert_array_equal(a, b)


def test_class_hulls_fit_silhouettes_the_box_corners_miss():
    """Objects seen only as their back panels: fitted with the panel as the class hull the
    centres land within centimetres of the objects; with the box corners they are pulled off
    by decimetres."""
    poses = ring()
    fb, fl = frame_boxes(poses, shrink=1.0, hull=PANEL)
    det = detected(shift=0.2)
    params = dataclasses.replace(hull_params(PANEL), fit_yaw=False)
    with_hull, views, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, params)
    corners, _, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE,
                                 dataclasses.replace(RefineParams(), fit_yaw=False))
    err_hull = np.linalg.norm(with_hull[:, :3] - GT[:, :3], axis=1)
    err_box = np.linalg.norm(corners[:, :3] - GT[:, :3], axis=1)
    assert (views >= 3).all()
    # the sizes stay 15% off (the fit puts them back), which costs the hull fit a few cm
    assert err_hull.max() < 0.05 and err_box.min() > 4 * err_hull.max()


def test_fit_and_jacobian_with_hulls_agree_with_the_references():
    from runtime.reference import fit_boxes_reference
    from runtime.refine import match_views

    rng = np.random.default_rng(2)
    poses = ring(n=12, radius=2.5)
    fb, fl = frame_boxes(poses)
    w2c = np.linalg.inv(poses)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    det = detected()
    hulls = rng.uniform(-0.5, 0.5, size=(len(det), 20, 3))
    rects, jac = rects_jacobian(det, w2c, Ks, hulls)
    step = 1e-6
    for a in range(7):
        moved = det.copy()
        moved[:, a] += step
        numeric = (project_rects(moved, w2c, Ks, hulls)[0] - rects) / step
        np.testing.assert_allclose(jac[..., a], numeric, atol=1e-3 * np.abs(jac).max())
    front = project_rects(det, w2c, Ks, hulls)[1]
    targets, edges = match_views(rects, front, GT_LABELS, *pad_frame_boxes(fb, fl), SIZE,
                                 RefineParams())
    assert edges.any()
    reg = np.array([1e-6] * 3 + [75.0] * 3 + [75.0])
    got = fit_boxes(det, det, targets, edges, w2c, Ks, reg, 2.0, 4, hulls)
    want = fit_boxes_reference(det, det, targets, edges, w2c, Ks, reg, 2.0, 4, hulls)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("hulls, message", [
    ([[[0.0, 0.0, 0.0]] * 3], "points >= 4"),  # too few points
    ([[[0.0, 0.0]] * 8], "shape"),  # not 3D
    ([[[0.0, 0.0, 0.0]] * 8, [[0.0, 0.0, 0.0]] * 6], "same number"),  # ragged
    ([[[0.0, 0.0, 0.9]] * 8], "within"),  # outside the unit frame
    ([[[0.0, float("nan"), 0.0]] * 8], "finite"),
    ("corners", "list per class"),
])
def test_refine_params_refuse_malformed_hulls(hulls, message):
    with pytest.raises(ValueError, match="refine.hulls") as err:
        RefineParams.from_mapping({"hulls": hulls})
    assert message in str(err.value)


def test_a_class_without_a_hull_is_refused():
    from runtime.boxes import UNIT_CORNERS

    poses = ring()
    fb, fl = frame_boxes(poses)
    params = RefineParams.from_mapping({"hulls": [UNIT_CORNERS.tolist()]})  # class 0 only
    with pytest.raises(ValueError, match="class id 1 has no hull"):
        refine_boxes(detected(), GT_LABELS, fb, fl, K, poses, SIZE, params)


def test_keep_size_keeps_that_share_of_the_fitted_size():
    """keep_size 0 puts the detected size back, 1 keeps the fitted one, 0.5 half way; the
    silhouettes (2D boxes of boxes 10% smaller) pull the fitted sizes below the detected."""
    poses = ring()
    fb, fl = frame_boxes(poses)
    det = detected()
    out = {k: refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE,
                           dataclasses.replace(RefineParams(), keep_size=k))[0]
           for k in (0.0, 0.5, 1.0)}
    np.testing.assert_array_equal(out[0.0][:, 3:6], det[:, 3:6])
    assert (out[1.0][:, 3:6] < det[:, 3:6]).all()
    # rounds refit from the blended boxes, so half way holds only roughly
    between = (out[0.5][:, 3:6] < det[:, 3:6]) & (out[0.5][:, 3:6] > out[1.0][:, 3:6] - 0.02)
    assert between.all()
    with pytest.raises(ValueError, match=r"refine.keep_size must be in \[0, 1\]"):
        RefineParams.from_mapping({"keep_size": 1.5})


def test_flip_classes_recover_a_heading_off_by_half_a_turn():
    """Back-panel silhouettes seen by detections turned by pi: fitted from the detected
    heading the panel is placed at the front and the boxes land off; the second fit from half
    a turn that flip_classes asks for matches the frames' boxes better and is kept."""
    poses = ring()
    fb, fl = frame_boxes(poses, shrink=1.0, hull=PANEL)
    det = detected(shift=0.1)
    det[:, 6] += np.pi - 0.15  # the heading off by half a turn (and nothing else)
    plain = dataclasses.replace(hull_params(PANEL), fit_yaw=False)
    flipped = dataclasses.replace(plain, flip_classes=(0, 1))
    fit_plain, _, sup_plain = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, plain)
    fit_flip, _, sup_flip = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, flipped)
    err_plain = np.linalg.norm(fit_plain[:, :3] - GT[:, :3], axis=1)
    err_flip = np.linalg.norm(fit_flip[:, :3] - GT[:, :3], axis=1)
    turn = np.abs((fit_flip[:, 6] - GT[:, 6] + np.pi) % (2 * np.pi) - np.pi)
    assert (sup_flip > sup_plain).all() and (turn < 1e-9).all()
    # without the flip two of the three stay where they were detected (0.1 m off), the
    # third moves away; with it all three come within the few cm the sizes' error leaves
    assert err_flip.max() < 0.06 and (err_plain > 1.5 * err_flip).all()
    # a class not listed keeps its one fit, bit for bit
    only_table = dataclasses.replace(plain, flip_classes=(1,))
    fit_table, _, _ = refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, only_table)
    chairs = GT_LABELS == 0
    np.testing.assert_array_equal(fit_table[chairs], fit_plain[chairs])


def test_quarter_classes_recover_a_heading_off_by_a_quarter_turn():
    """Detections whose heading is a quarter turn off, length and width swapped with it (the
    same ground covered, the back panel on the wrong side): the fits from the other three
    quarters that quarter_classes asks for include the true heading, whose fit meets the
    frames' boxes best (lowest fit_cost) and is kept; flip_classes alone cannot find it."""
    poses = ring()
    fb, fl = frame_boxes(poses, shrink=1.0, hull=PANEL)
    det = detected(shift=0.1)
    det[:, 6] += np.pi / 2 - 0.15  # the heading off by a quarter turn
    det[:, [3, 4]] = det[:, [4, 3]]
    plain = dataclasses.replace(hull_params(PANEL), fit_yaw=False)
    flipped = dataclasses.replace(plain, flip_classes=(0, 1))
    quarter = dataclasses.replace(plain, quarter_classes=(0, 1))
    fits = {name: refine_boxes(det, GT_LABELS, fb, fl, K, poses, SIZE, params)[0]
            for name, params in (("plain", plain), ("flip", flipped), ("quarter", quarter))}
    err = {name: np.linalg.norm(b[:, :3] - GT[:, :3], axis=1) for name, b in fits.items()}
    turn = np.abs((fits["quarter"][:, 6] - GT[:, 6] + np.pi) % (2 * np.pi) - np.pi)
    assert (turn < 1e-9).all()
    np.testing.assert_allclose(fits["quarter"][:, 3:5], det[:, [4, 3]])  # swapped back
    assert err["quarter"].max() < 0.06
    assert (err["plain"] > 1.5 * err["quarter"]).all()
    assert (err["flip"] > 1.5 * err["quarter"]).all()
    w2c = np.linalg.inv(poses)
    pb, pl = pad_frame_boxes(fb, fl)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    hulls = quarter.detection_hulls(GT_LABELS)
    cost = {name: fit_cost(b, GT_LABELS, pb, pl, w2c, Ks, SIZE, quarter, hulls)
            for name, b in fits.items()}
    assert (cost["quarter"] < cost["plain"]).all() and (cost["quarter"] < cost["flip"]).all()


def test_fit_cost_is_the_fits_loss_over_its_edges():
    """Zero for the boxes whose hulls made the frames' boxes, growing as they move, inf for a
    box seen in fewer than min_views frames (it would not be fitted)."""
    poses = ring()
    fb, fl = frame_boxes(poses, shrink=1.0, hull=PANEL)
    params = hull_params(PANEL)
    w2c = np.linalg.inv(poses)
    pb, pl = pad_frame_boxes(fb, fl)
    Ks = np.broadcast_to(K, (len(poses), 3, 3))
    hulls = params.detection_hulls(GT_LABELS)
    costs = []
    for shift in (0.0, 0.05, 0.2):
        moved = GT.copy()
        moved[:, 0] += shift
        costs.append(fit_cost(moved, GT_LABELS, pb, pl, w2c, Ks, SIZE, params, hulls))
    np.testing.assert_allclose(costs[0], 0.0, atol=1e-12)
    assert (costs[1] > 0).all() and (costs[2] > costs[1]).all()
    few = dataclasses.replace(params, min_views=len(poses) + 1)
    assert np.isinf(fit_cost(GT, GT_LABELS, pb, pl, w2c, Ks, SIZE, few, hulls)).all()


@pytest.mark.parametrize("name", ["flip_classes", "quarter_classes"])
@pytest.mark.parametrize("value", ["chair", [-1], [True], [0.5]])
def test_refine_params_refuse_malformed_turn_classes(name, value):
    with pytest.raises(ValueError, match=f"refine.{name} must be a list of class ids"):
        RefineParams.from_mapping({name: value})
