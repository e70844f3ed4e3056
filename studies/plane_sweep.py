"""Does a training-free photometric plane sweep over each keyframe's posed neighbours improve
the monocular depth (issue 33, option b)? Depth errors, monocular against monocular + sweep.

    .venv/bin/python studies/plane_sweep.py models/scatterdet-synth \\
        [--real ../shared/real/redkitchen_150_199] [--val data/synth/val --scenes 8] \\
        [--variants base,win5,...] [--oracle] [--geometry] [--real-focal PX]
        [--prior-scale S] [--out runs/plane_sweep.json]

Every scene's keyframes (``Detector.prepare``, at most 50) go through the bundle's image
encoder; its depth (F, 30, 40) is the prior and is scored against the frames' depth at the
same feature resolution, as ``sdk.evaluate._add_depth`` scores it (``runtime.metrics.
DepthErrors``: AbsRel, RMSE, delta < 1.25), with the median scale ratio sensor / predicted.

The sweep, per keyframe: up to ``neighbours`` other keyframes chosen from the poses (baseline
over the prior's median depth near ``target_ratio`` and at least ``min_ratio``, optical axes
within ``max_angle``, the prior's points mostly in view); for each of ``hypotheses`` depths
``prior * s`` (s geometric over ``scale_range``) every pixel of the grey image (network size,
or the source frames' size) is carried into every neighbour by the poses and sampled there
(``cv2.remap``); the cost is 1 - NCC over a ``window`` square (box filters), averaged over the
neighbours that see the pixel and over each feature cell's pixels. A cell takes the best
hypothesis (parabola between planes) where it is confident: NCC above ``min_ncc``, the best
cost ``min_margin`` under the best one more than two planes away, not at the range's end, and
grey variance over ``min_texture``; elsewhere it keeps the prior (``fuse="prior"``), or the
prior times the scene's median sweep / prior ratio over the confident cells (``"scene"``), or
every cell takes the sweep (``"all"``, winner-take-all). A keyframe without a neighbour keeps
its prior. ``--oracle`` adds rows that sweep around the sensor depth instead of the prediction
(how well the matching itself can do on those frames, its poses and intrinsics as given);
``--geometry`` measures the geometry the sweep relies on: how far optical-flow matches (OpenCV
DIS) lie from where the sensor depth and the poses carry each pixel (:func:`reprojection_check`).

``--prior-scale`` multiplies the prediction first (a prior that is wrong by a global scale),
``--real-focal`` gives the real frames' sweep another focal length (a diagnostic).

Recorded (shared 2-core machine, single thread; the README row has the command): on 8 val
scenes the sweep takes AbsRel 0.097 -> 0.073 (``base``), 0.063 with the scene's scale
(``guarded_scene``), and 0.292 -> 0.071 from a prior 28% too far; on the 50 real frames no
setting helps (0.242 -> 0.242-0.257, winner-take-all 0.399, the scene's scale 0.451): the poses and
the intrinsics do not carry a pixel to its match: around the sensor depth itself the sweep's
confident cells are 0.25 off, and optical flow lies 0.81-1.18 of the parallax from where the
sensor depth and the poses put a pixel (val: 0.09). About 10 s a scene in this numpy / OpenCV form.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.metrics import DepthErrors  # noqa: E402
from runtime.preprocess import resize_depth  # noqa: E402
from runtime.scene import read_scene  # noqa: E402
from sdk.detector import Detector  # noqa: E402


@dataclass(frozen=True)
class Sweep:
    """One setting of the sweep (see the module docstring)."""

    resolution: str = "network"  # or "source": the frames' own pixels
    neighbours: int = 3
    hypotheses: int = 32
    scale_range: tuple[float, float] = (0.6, 1.6)
    window: int = 7
    min_ncc: float = 0.6
    min_margin: float = 0.05
    min_texture: float = 2e-4
    fuse: str = "prior"  # "scene", "all"
    min_ratio: float = 0.02
    target_ratio: float = 0.06
    max_angle: float = 30.0
    spread_angle: float = 0.0  # neighbours' baselines at least this far apart first (degrees)
    min_share: float = 0.0  # a keyframe with fewer confident cells than this share keeps its prior


BASE = Sweep()
VARIANTS: dict[str, Sweep] = {
    "base": BASE,
    "win5": dataclasses.replace(BASE, window=5),
    "win11": dataclasses.replace(BASE, window=11),
    "hyp16": dataclasses.replace(BASE, hypotheses=16),
    "hyp64": dataclasses.replace(BASE, hypotheses=64),
    "nbr2": dataclasses.replace(BASE, neighbours=2),
    "nbr4": dataclasses.replace(BASE, neighbours=4),
    "wide": dataclasses.replace(BASE, scale_range=(0.4, 2.5), hypotheses=48),
    "wta": dataclasses.replace(BASE, fuse="all"),
    "scene_scale": dataclasses.replace(BASE, fuse="scene"),
    "strict": dataclasses.replace(BASE, min_ncc=0.8, min_margin=0.1),
    "far_nbrs": dataclasses.replace(BASE, target_ratio=0.1, min_ratio=0.04),
    "source_res": dataclasses.replace(BASE, resolution="source", window=11),
    "spread": dataclasses.replace(BASE, spread_angle=60.0),
    "near_spread": dataclasses.replace(BASE, spread_angle=60.0, target_ratio=0.03),
    "guarded": dataclasses.replace(BASE, neighbours=4, min_share=0.1),
    "guarded_scene": dataclasses.replace(BASE, neighbours=4, min_share=0.1, fuse="scene"),
}
"""Named settings, each a change from ``base``."""


@dataclass(frozen=True, eq=False)
class SceneDepth:
    """One scene's keyframes. grey_*: (F, H, W) float32 in [0, 1]; K_*: (F, 3, 3) float64 of
    those images, pixels; poses: (F, 4, 4) camera-to-world; mono: (F, h, w) float32 metres,
    the image encoder's depth; sensor: (F, h, w) float32 metres at feature resolution, 0 = none;
    sensor_network: the same at network size (H, W)."""

    name: str
    grey_network: np.ndarray
    K_network: np.ndarray
    grey_source: np.ndarray
    K_source: np.ndarray
    poses: np.ndarray
    mono: np.ndarray
    sensor: np.ndarray
    sensor_network: np.ndarray


def load_scene_depth(detector: Detector, path: Path, max_frames: int,
                     focal: float | None = None) -> SceneDepth:
    """focal: the source frames' fx = fy in pixels in place of their intrinsics' (the sweep's
    only; the image encoder does not see K)."""
    scene = read_scene(path)
    net = detector.prepare(scene, max_frames=max_frames)
    mono = detector.pipeline.encode([net.images]).outputs["depth"]  # (F, h, w)
    fh, fw = mono.shape[1:]
    rgb = net.images  # (F, 3, H, W)
    sensor, sensor_net = [], []
    for f in net.frames:
        d = f.depth_m()
        if d is None:
            raise ValueError(f"{path}: frame {f.frame_id} has no depth to score against")
        sensor.append(resize_depth(d, (fw, fh)))
        sensor_net.append(resize_depth(d, (rgb.shape[3], rgb.shape[2])))
    grey_net = (0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2]).astype(np.float32)
    grey_src = np.stack([cv2.cvtColor(f.color(), cv2.COLOR_RGB2GRAY) for f in net.frames])
    K_src = np.stack([f.K for f in net.frames])
    K_net = net.K_net.copy()
    if focal is not None:
        K_net[:, :2, :2] *= focal / K_src[:, :1, :1]
        K_src[:, 0, 0] = K_src[:, 1, 1] = focal
    return SceneDepth(name=path.name, grey_network=grey_net, K_network=K_net,
                      grey_source=grey_src.astype(np.float32) / 255.0, K_source=K_src,
                      poses=net.poses,
                      mono=mono, sensor=np.stack(sensor), sensor_network=np.stack(sensor_net))


def choose_neighbours(poses: np.ndarray, K: np.ndarray, size: tuple[int, int],
                      depth: np.ndarray, p: Sweep) -> list[np.ndarray]:
    """Per keyframe the indices of at most ``p.neighbours`` others, best first.

    poses: (F, 4, 4) camera-to-world; K: (F, 3, 3) at ``size`` (W, H); depth: (F, h, w) the
    prior, metres. A candidate needs baseline / median prior depth >= ``min_ratio``, optical
    axes within ``max_angle`` degrees and half of an 8 x 6 grid of the prior's points in its
    image; candidates are ranked by |log(ratio / target_ratio)|.
    """
    W, H = size
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    f, h, w = depth.shape
    gy, gx = np.meshgrid((np.arange(6) + 0.5) / 6, (np.arange(8) + 0.5) / 8, indexing="ij")
    out = []
    for i in range(f):
        d = depth[i][(gy * h).astype(int), (gx * w).astype(int)].ravel()
        pix = np.stack([gx.ravel() * W, gy.ravel() * H, np.ones(d.size)], 1)
        pts = (pix @ np.linalg.inv(K[i]).T) * d[:, None]  # (48, 3) camera i
        world = pts @ poses[i, :3, :3].T + poses[i, :3, 3]
        ratio = np.linalg.norm(centres - centres[i], axis=1) / max(float(np.median(depth[i])),
                                                                   1e-3)
        angle = np.degrees(np.arccos(np.clip(axes @ axes[i], -1.0, 1.0)))
        cand = []
        for j in np.flatnonzero((ratio >= p.min_ratio) & (angle <= p.max_angle)):
            if j == i:
                continue
            cam = (world - poses[j, :3, 3]) @ poses[j, :3, :3]  # (48, 3) camera j
            q = cam @ K[j].T
            z = q[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = q[:, 0] / z, q[:, 1] / z
            seen = (z > 0.05) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            if seen.mean() >= 0.5:
                cand.append(j)
        c = np.array(cand, dtype=np.int64)
        out.append(_spread(c[np.argsort(np.abs(np.log(ratio[c] / p.target_ratio)))],
                           centres - centres[i], p.neighbours, p.spread_angle))
    return out


def _spread(ranked: np.ndarray, baselines: np.ndarray, k: int, min_angle: float) -> np.ndarray:
    """At most k of ``ranked`` (best first): greedily those whose baseline direction is at
    least ``min_angle`` degrees from every one taken, then the rest in rank order."""
    taken: list[int] = []
    for j in ranked:
        b = baselines[j] / np.linalg.norm(baselines[j])
        if all(np.degrees(np.arccos(np.clip(b @ baselines[t] / np.linalg.norm(baselines[t]),
                                            -1, 1))) >= min_angle for t in taken):
            taken.append(int(j))
        if len(taken) == k:
            break
    rest = [int(j) for j in ranked if j not in taken]
    return np.array((taken + rest)[:k], dtype=np.int64)


def cost_volume(ref: np.ndarray, others: Sequence[np.ndarray], K: np.ndarray,
                K_others: np.ndarray, pose: np.ndarray, pose_others: np.ndarray,
                prior: np.ndarray, scales: np.ndarray, window: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matching cost of each pixel at each depth hypothesis.

    ref: (H, W) float32 grey; others: neighbours' (H', W') grey; K, K_others: (3, 3), (n, 3, 3);
    pose, pose_others: camera-to-world (4, 4), (n, 4, 4); prior: (H, W) metres; scales: (S,).
    Returns cost (S, H, W) float32, the sum over neighbours of 1 - NCC where the window is in
    the neighbour's image, seen (S, H, W) float32 the number of such neighbours, and the ref's
    grey variance over the window (H, W).
    """
    H, W = ref.shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # (H, W, 3)

    def box(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, -1, (window, window), borderType=cv2.BORDER_REFLECT)

    mean_r = box(ref)
    var_r = box(ref * ref) - mean_r * mean_r
    S = len(scales)
    cost = np.zeros((S, H, W), np.float32)
    seen = np.zeros((S, H, W), np.float32)
    for img, Kj, Pj in zip(others, K_others, pose_others):
        T = np.linalg.inv(Pj) @ pose  # camera ref -> camera j
        A = rays @ (Kj @ T[:3, :3]).T  # (H, W, 3)
        B = Kj @ T[:3, 3]
        h2, w2 = img.shape
        for s, scale in enumerate(scales):
            q = (prior * scale)[..., None] * A + B
            z = q[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (q[..., 0] / z - 0.5).astype(np.float32)
                v = (q[..., 1] / z - 0.5).astype(np.float32)
            inside = ((z > 1e-3) & (u >= 0) & (u <= w2 - 1) & (v >= 0) & (v <= h2 - 1))
            u[~inside] = 0.0
            v[~inside] = 0.0
            warped = cv2.remap(img, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mean_w = box(warped)
            var_w = box(warped * warped) - mean_w * mean_w
            cov = box(ref * warped) - mean_r * mean_w
            ncc = cov / np.sqrt(np.maximum(var_r * var_w, 1e-8))
            ok = box(inside.astype(np.float32)) > 0.99
            cost[s] += np.where(ok, 1.0 - ncc, 0.0)
            seen[s] += ok
    return cost, seen, var_r


def sweep_frame(cost: np.ndarray, seen: np.ndarray, var_r: np.ndarray, prior: np.ndarray,
                scales: np.ndarray, p: Sweep) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's depth and confidence at the prior's resolution.

    cost, seen: (S, H, W) of :func:`cost_volume`; var_r: (H, W); prior: (h, w) metres.
    Returns depth (h, w) float32 metres and confident (h, w) bool.
    """
    h, w = prior.shape
    S = len(scales)

    def small(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)

    c = np.stack([small(cost[s]) for s in range(S)])
    n = np.stack([small(seen[s]) for s in range(S)])
    mean = np.where(n > 0.5, c / np.maximum(n, 1e-6), 2.0)  # (S, h, w)
    best = np.argmin(mean, axis=0)
    c_best = np.take_along_axis(mean, best[None], 0)[0]
    far = np.abs(np.arange(S)[:, None, None] - best[None]) > 2
    c_far = np.where(far, mean, 9.0).min(axis=0)
    b = np.clip(best, 1, S - 2)
    cm, c0, cp = (np.take_along_axis(mean, (b + k)[None], 0)[0] for k in (-1, 0, 1))
    den = cm - 2 * c0 + cp
    off = np.clip(np.where(den > 1e-6, 0.5 * (cm - cp) / np.maximum(den, 1e-6), 0.0), -0.5, 0.5)
    log_s = np.log(scales)
    depth = prior * np.exp(log_s[b] + off * (log_s[1] - log_s[0]))
    confident = ((1.0 - c_best > p.min_ncc) & (c_far - c_best > p.min_margin) & (best > 0)
                 & (best < S - 1) & (small(var_r.astype(np.float32)) > p.min_texture))
    return depth.astype(np.float32), confident


def sweep_scene(sc: SceneDepth, p: Sweep, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                        list[np.ndarray]]:
    """Fused depth (F, h, w) float32 metres, confident (F, h, w) bool and the neighbours."""
    grey, K = ((sc.grey_network, sc.K_network) if p.resolution == "network"
               else (sc.grey_source, sc.K_source))
    H, W = grey.shape[1:]
    nbrs = choose_neighbours(sc.poses, K, (W, H), prior, p)
    scales = np.geomspace(*p.scale_range, p.hypotheses)
    sweep = prior.copy()
    conf = np.zeros(prior.shape, bool)
    for i, nb in enumerate(nbrs):
        if len(nb) == 0:
            continue
        up = cv2.resize(prior[i], (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float64)
        cost, seen, var_r = cost_volume(grey[i], [grey[j] for j in nb], K[i], K[nb],
                                        sc.poses[i], sc.poses[nb], up, scales, p.window)
        sweep[i], conf[i] = sweep_frame(cost, seen, var_r, prior[i], scales, p)
        if conf[i].mean() < p.min_share:
            conf[i] = False
    if p.fuse == "all":
        return sweep, np.ones_like(conf), nbrs
    fallback = prior
    if p.fuse == "scene" and conf.any():
        fallback = prior * float(np.median(sweep[conf] / prior[conf]))
    return np.where(conf, sweep, fallback).astype(np.float32), conf, nbrs


def reprojection_check(sc: SceneDepth, gap: int, focal_scale: float = 1.0
                       ) -> tuple[float, float]:
    """How well the poses and the sensor depth predict where a pixel moves, over the pairs of
    keyframes ``gap`` apart, at network size: DIS optical flow (forward-backward consistent
    within 0.5 px) against the flow that the sensor depth and the poses give (fx, fy times
    ``focal_scale``). Returns the median of |flow - predicted| (network pixels) and the median
    of that over the predicted parallax (the part of the predicted flow due to the
    translation), about the relative depth error a sweep on those pairs would make."""
    dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grey = np.clip(sc.grey_network * 255, 0, 255).astype(np.uint8)
    K = sc.K_network.copy()
    K[:, :2, :2] *= focal_scale
    H, W = grey.shape[1:]
    ys, xs = np.mgrid[0:H, 0:W]
    res, rel = [], []
    for i in range(len(grey) - gap):
        j = i + gap
        fw = np.asarray(dis.calc(grey[i], grey[j], np.zeros((H, W, 2), np.float32)))
        bw = np.asarray(dis.calc(grey[j], grey[i], np.zeros((H, W, 2), np.float32)))
        x2, y2 = xs + fw[..., 0], ys + fw[..., 1]
        back = cv2.remap(bw, x2.astype(np.float32), y2.astype(np.float32), cv2.INTER_LINEAR)
        d = sc.sensor_network[i]
        ok = ((np.hypot(fw[..., 0] + back[..., 0], fw[..., 1] + back[..., 1]) < 0.5)
              & (x2 > 0) & (x2 < W - 1) & (y2 > 0) & (y2 < H - 1) & (d > 0))
        rays = np.stack([xs[ok] + 0.5, ys[ok] + 0.5, np.ones(ok.sum())], 1) @ np.linalg.inv(
            K[i]).T
        T = np.linalg.inv(sc.poses[j]) @ sc.poses[i]
        q = (rays * d[ok][:, None]) @ (K[j] @ T[:3, :3]).T + K[j] @ T[:3, 3]
        r = rays @ (K[j] @ T[:3, :3]).T  # the same rays at infinity: rotation only
        pred = q[:, :2] / q[:, 2:]
        parallax = np.linalg.norm(pred - r[:, :2] / r[:, 2:], axis=1)
        err = np.linalg.norm(np.stack([x2[ok] + 0.5, y2[ok] + 0.5], 1) - pred, axis=1)
        res.append(err)
        rel.append(err / np.maximum(parallax, 1e-6))
    if not res:
        return float("nan"), float("nan")
    return float(np.median(np.concatenate(res))), float(np.median(np.concatenate(rel)))


CHECK_GAPS = {"real": (1, 3, 10, 20), "val": (1, 3)}
"""Keyframe index gaps whose pairs :func:`reprojection_check` measures (``--geometry``): the
val keyframes 10 apart no longer see the same surfaces; the real ones, at 30 frames a second,
move 5 mm a frame (real gap 10: 4.6 cm and 6 degrees; val gap 1: about 10 cm and 6 degrees)."""

FOCAL_SCALES = (1.0, 0.95, 0.9, 0.85)
"""Focal scales of the real frames' check (``--geometry``, gap 10)."""


class Score:
    """DepthErrors (its median scale ratio sensor / predicted too) and the confident share."""

    def __init__(self) -> None:
        self.errors = DepthErrors()
        self.on_confident = DepthErrors()  # the row's depth on its confident cells
        self.prior_on_confident = DepthErrors()  # the prior on the same cells
        self.confident = 0
        self.cells = 0

    def add(self, depth: np.ndarray, sensor: np.ndarray, confident: np.ndarray | None,
            prior: np.ndarray | None = None) -> None:
        for d, g in zip(depth, sensor):
            self.errors.add(d, g)
        if confident is not None and prior is not None:
            g = np.where(confident, sensor, 0.0)
            for d, q, gg in zip(depth, prior, g):
                self.on_confident.add(d, gg)
                self.prior_on_confident.add(q, gg)
        if confident is not None:
            self.confident += int(confident.sum())
            self.cells += confident.size

    def summary(self) -> dict[str, Any]:
        s = self.errors.summary()
        return {"abs_rel": s["abs_rel"], "rmse": s["rmse"], "delta1": s["delta1"],
                "scale": s["scale"],
                "confident": self.confident / self.cells if self.cells else None,
                "abs_rel_confident": self.on_confident.summary()["abs_rel"],
                "prior_abs_rel_confident": self.prior_on_confident.summary()["abs_rel"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--real", type=Path, action="append",
                    help="a real scene with depth frames (default ../shared/real/"
                    "redkitchen_150_199); repeatable")
    ap.add_argument("--val", type=Path, default=ROOT / "data/synth/val")
    ap.add_argument("--scenes", type=int, default=8, help="first N val scenes (0: none)")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--variants", default="base", help=f"comma-separated of {list(VARIANTS)}")
    ap.add_argument("--oracle", action="store_true",
                    help="also sweep around the sensor depth")
    ap.add_argument("--geometry", action="store_true",
                    help="measure how well the poses and the sensor depth predict the optical "
                    "flow (reprojection_check)")
    ap.add_argument("--real-focal", type=float, metavar="PX",
                    help="the real frames' fx = fy (source pixels) for the sweep instead of "
                    "their intrinsics' (a diagnostic: see the README row)")
    ap.add_argument("--prior-scale", type=float, default=1.0,
                    help="multiply the monocular depth by this (e.g. 1.28: a prior 28%% too "
                    "far, as on the issue's other real frames)")
    ap.add_argument("--out", type=Path, help="JSON of every row")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    real = args.real or [ROOT.parent / "shared/real/redkitchen_150_199"]
    val = sorted(p for p in args.val.iterdir() if (p / "depth").is_dir())[:args.scenes]
    detector = Detector(args.bundle, threads=1)
    rows: dict[tuple[str, str], Score] = {}
    ms: dict[tuple[str, str], list[float]] = {}
    epi: dict[str, list[tuple[float, float]]] = {}
    for group, paths in (("real", real), ("val", val)):
        for path in paths:
            sc = load_scene_depth(detector, path, args.frames,
                                  args.real_focal if group == "real" else None)
            mono = sc.mono * np.float32(args.prior_scale)
            rows.setdefault((group, "monocular"), Score()).add(mono, sc.sensor, None)
            priors = [("", mono)]
            if args.oracle:
                priors.append(("oracle ", np.where(sc.sensor > 0, sc.sensor,
                                                   np.median(sc.sensor[sc.sensor > 0]))))
            for tag, prior in priors:
                for name in names:
                    t0 = time.perf_counter()
                    fused, conf, _ = sweep_scene(sc, VARIANTS[name], prior)
                    took = (time.perf_counter() - t0) * 1e3
                    key = (group, tag + name)
                    rows.setdefault(key, Score()).add(fused, sc.sensor, conf, prior)
                    ms.setdefault(key, []).append(took)
            if args.geometry:
                for gap in CHECK_GAPS[group]:
                    epi.setdefault(f"{group} gap {gap}", []).append(reprojection_check(sc, gap))
                for fs in FOCAL_SCALES[1:] if group == "real" else ():
                    epi.setdefault(f"{group} gap 10 focal x{fs}", []).append(
                        reprojection_check(sc, 10, fs))
            print(f"{group} {sc.name}: done", flush=True)
    table = []
    print("| set | depth | AbsRel | RMSE (m) | delta<1.25 | median sensor/pred | confident | "
          "AbsRel confident (prior there) | ms / scene |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for (group, name), score in rows.items():
        s = score.summary()
        t = float(np.median(ms[(group, name)])) if (group, name) in ms else None
        table.append({"set": group, "depth": name, **s, "ms_per_scene": t})
        share = "" if s["confident"] is None else f"{s['confident']:.2f}"
        on = ("" if s["abs_rel_confident"] is None else
              f"{s['abs_rel_confident']:.3f} ({s['prior_abs_rel_confident']:.3f})")
        print(f"| {group} | {name} | {s['abs_rel']:.3f} | {s['rmse']:.3f} | {s['delta1']:.3f} | "
              f"{s['scale']:.3f} | {share} | {on} | {'' if t is None else f'{t:.0f}'} |")
    for what, vals in epi.items():
        px, rel = np.median(np.array(vals), axis=0)
        print(f"{what}: flow against the sensor depth's reprojection: median {px:.2f} network "
              f"px, {rel:.2f} of the parallax")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"rows": table, "reprojection": {
            g: np.median(np.array(v), axis=0).tolist() for g, v in epi.items()},
            "variants": {n: dataclasses.asdict(VARIANTS[n]) for n in names}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
