"""Multi-view depth: a photometric plane sweep over each keyframe's posed neighbours, around
the image stage's monocular depth (issue 33, option b). Training-free glue, torch-free; used
by the runtime and by training's feature banks alike.

Per keyframe:

1. **Neighbours** (:func:`choose_neighbours`): at most ``neighbours`` other keyframes whose
   baseline over the prior's median depth is at least ``min_ratio`` (ranked by closeness to
   ``target_ratio``), whose optical axis is within ``max_angle`` degrees and which see half of
   the prior's points.
2. **Cost volume** (:func:`sweep_costs`, a compiled kernel): for each of ``hypotheses`` depths
   ``prior * s`` (``s`` geometric over ``scale_range``) every pixel of the grey network image
   is carried into each neighbour by the poses and sampled there (bilinear); the matching cost
   of a feature cell is 1 - NCC over the cell's pixels and ``margin`` more on every side,
   summed over the neighbours that see the whole window. With ``window_step`` k only every
   k-th row and column of the window is carried and compared (a sparse window pattern, as in
   PatchMatch stereo): k = 2 does a quarter of the warps. Cells under ``min_texture`` get no
   cost, and pixels in no other cell's window are not carried: the decision never trusts
   such a cell (a textureless wall, a dark corner), so matching it is work for nothing.
3. **Decision** (:func:`decide`): a cell takes its best hypothesis (a parabola through the
   best and its two planes) where it is confident: NCC above ``min_ncc``, the best cost
   ``min_margin`` under the best one more than two planes away, not at the range's ends, and
   the grey variance over the window above ``min_texture``. A keyframe with fewer than
   ``min_share`` of its cells confident keeps none (its matching is not to be trusted: wrong
   poses or intrinsics, a textureless view). With ``consistency`` > 0 a newly decided cell
   is kept only where a neighbour confirms it (:func:`consistent_cells`, the geometric check
   of multi-view stereo's fusion): its point, carried into the neighbour, falls on a
   confident cell there within that relative band of its depth. A false match (repeating
   wallpaper, a plane no neighbour sees near the border) seldom lands on the same point from
   two views.
   A plane no neighbour sees costs 2 (the worst), so near the image border, where the true
   plane's window falls outside every neighbour, a cell can take a wrong plane that stays
   inside one; requiring every plane seen removed those and more (val AbsRel 0.073 -> 0.074).
4. **Fusion** (:func:`multiview_depth`): confident cells take the sweep; the others keep the
   prior (``fuse="prior"``), or the prior times the scene's median of sweep / prior over the
   confident cells (``fuse="scene"``: the monocular depth's global scale corrected), or times
   a local factor (``fuse="local"``, :func:`local_ratio`): log(sweep / prior) of the
   keyframe's confident cells spread by a Gaussian of ``fuse_sigma`` cells, shrunk towards the
   scene's factor by ``fuse_strength``. With ``propagate`` > 0 the confident cells of the
   other keyframes, seen from this one (:func:`project_confident`, the nearest per cell), add
   anchors where they lie within that relative band of its own local estimate: a keyframe the
   sweep missed takes its factor from what its neighbours matched. A keyframe without a
   neighbour has no confident cell of its own; where no keyframe has one, the prior stays.
5. **Further passes** (``passes`` > 1): the sweep runs again over the same hypotheses, now
   around the fused depth and only over the cells still unsure (``sweep_costs(...,
   active=)``). Where the prior was off by more than the range, the fill has often brought
   the cell within it. The new confident cells join the earlier ones (which keep their
   depth; ``min_share`` counts both), and the fusion is redone from the prior. Another look
   than the image stage's training leaves many more cells out of the range: on the broad
   synthetic style a third of them, against 4% on val (docs/MODEL.md, "A second pass").
   ``pass_ranges`` gives each pass its own [low, high, hypotheses] instead of ``passes``
   times ``scale_range`` with ``hypotheses``: a pass from 0.3x reaches the near walls and
   furniture that the image stage sees twice as far on other looks. The shipped order sweeps
   a narrow range over every cell first, then the wide one over the cells it left unsure (the
   near objects among them), then the narrow one again: the wide pass, most of the work, then
   runs on part of the cells only.

Pixel convention (``shared/FORMAT.md``): pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)``, its
centre is ``(u + 0.5, v + 0.5)``, and ``K`` maps camera points to those coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

from runtime._jit import inline, kernel
from runtime.glue import is_finite_number
from runtime.parallel import shared_thread_pool
from runtime.visibility import nearest_depths, pixel_projection

__all__ = ["MultiViewDepth", "MultiViewDepthParams", "choose_neighbours", "consistent_cells",
           "decide", "grey_images", "local_ratio", "multiview_depth", "project_confident",
           "sweep_costs", "sweep_costs_reference"]


@dataclass(frozen=True)
class MultiViewDepthParams:
    """The sweep's parameters (the bundle manifest's ``multiview_depth`` section); see the
    module docstring for what each does. Lengths are ratios, angles degrees, margin network
    pixels."""

    neighbours: int = 4
    hypotheses: int = 32
    scale_range: tuple[float, float] = (0.6, 1.6)
    margin: int = 2
    min_ncc: float = 0.6
    min_margin: float = 0.05
    min_texture: float = 2e-4
    min_share: float = 0.1
    fuse: str = "scene"
    min_ratio: float = 0.02
    target_ratio: float = 0.06
    max_angle: float = 30.0
    fuse_sigma: float = 4.0
    fuse_strength: float = 0.01
    propagate: float = 0.0
    window_step: int = 1
    passes: int = 1
    pass_ranges: tuple[tuple[float, float, int], ...] = ()
    consistency: float = 0.0

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "multiview_depth"
                     ) -> MultiViewDepthParams:
        """From a config mapping; unknown keys and values of the wrong type or range raise
        ValueError naming the key."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be an object of plane-sweep parameters, got "
                             f"{data!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown parameters {unknown}; known: {sorted(known)}")
        vals = dict(data)
        for name in ("neighbours", "hypotheses", "margin", "window_step", "passes"):
            if name in vals:
                v = vals[name]
                low = {"margin": 0, "hypotheses": 3}.get(name, 1)
                high = 4 if name in ("window_step", "passes") else 256
                if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
                    raise ValueError(f"{where}.{name} must be an integer in [{low}, {high}], "
                                     f"got {v!r}")
        for name in ("min_ncc", "min_margin", "min_texture", "min_share", "min_ratio",
                     "target_ratio", "max_angle", "fuse_sigma", "fuse_strength", "propagate",
                     "consistency"):
            if name in vals:
                v = vals[name]
                if not is_finite_number(v) or not -1.0 <= v <= 180.0:
                    raise ValueError(f"{where}.{name} must be a finite number, got {v!r}")
                vals[name] = float(v)
        if "scale_range" in vals:
            r = vals["scale_range"]
            if (not isinstance(r, (list, tuple)) or len(r) != 2
                    or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in r)
                    or not 0 < r[0] < r[1] < 100):
                raise ValueError(f"{where}.scale_range must be [low, high] with 0 < low < high, "
                                 f"got {r!r}")
            vals["scale_range"] = (float(r[0]), float(r[1]))
        if "pass_ranges" in vals:
            vals["pass_ranges"] = _pass_ranges(vals["pass_ranges"], where)
            given = sorted({"passes", "scale_range", "hypotheses"} & set(data))
            if vals["pass_ranges"] and given:
                raise ValueError(f"{where}.pass_ranges sets every pass; leave out {given}")
        if vals.get("consistency", 0.0) < 0 or vals.get("consistency", 0.0) >= 1:
            raise ValueError(f"{where}.consistency must be 0 (off) or a relative band below "
                             f"1, got {vals['consistency']!r}")
        if vals.get("fuse", "scene") not in ("scene", "prior", "local"):
            raise ValueError(f"{where}.fuse must be 'scene', 'prior' or 'local', got "
                             f"{vals['fuse']!r}")
        if vals.get("fuse_sigma", 1.0) <= 0 or vals.get("fuse_strength", 1.0) <= 0:
            raise ValueError(f"{where}.fuse_sigma and fuse_strength must be positive")
        if vals.get("propagate", 0.0) < 0:
            raise ValueError(f"{where}.propagate must be 0 (off) or a positive band, got "
                             f"{vals['propagate']!r}")
        return cls(**vals)

    def to_mapping(self) -> dict[str, Any]:
        """The manifest's form (JSON types); with ``pass_ranges`` the three fields it replaces
        are left out."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["scale_range"] = list(self.scale_range)
        out["pass_ranges"] = [list(r) for r in self.pass_ranges]
        if self.pass_ranges:
            for name in ("passes", "scale_range", "hypotheses"):
                del out[name]
        return out

    def scales(self) -> np.ndarray:
        """(S,) float64 the hypotheses' factors on the prior, geometric over scale_range."""
        return np.geomspace(self.scale_range[0], self.scale_range[1], self.hypotheses)

    def pass_scales(self) -> list[np.ndarray]:
        """Each pass's factors on the depth it sweeps around: ``pass_ranges``' when given, else
        :meth:`scales` ``passes`` times."""
        if self.pass_ranges:
            return [np.geomspace(lo, hi, n) for lo, hi, n in self.pass_ranges]
        return [self.scales()] * self.passes


def _pass_ranges(value: Any, where: str) -> tuple[tuple[float, float, int], ...]:
    """``pass_ranges`` checked: at most 4 of [low, high, hypotheses], 0 < low < high < 100 and
    hypotheses an integer in [3, 256]."""
    bad = ValueError(f"{where}.pass_ranges must be a list of at most 4 [low, high, "
                     f"hypotheses] with 0 < low < high < 100 and hypotheses an integer in "
                     f"[3, 256], got {value!r}")
    if not isinstance(value, (list, tuple)) or len(value) > 4:
        raise bad
    out = []
    for r in value:
        if (not isinstance(r, (list, tuple)) or len(r) != 3
                or not all(is_finite_number(v) for v in r[:2])
                or isinstance(r[2], bool) or not isinstance(r[2], int)
                or not 0 < r[0] < r[1] < 100 or not 3 <= r[2] <= 256):
            raise bad
        out.append((float(r[0]), float(r[1]), int(r[2])))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class MultiViewDepth:
    """The fused depth of F keyframes and where the sweep decided it.

    depth: (F, h, w) float32 metres at feature resolution; confident: (F, h, w) bool, cells
    whose depth is the sweep's; neighbours: (F, n) int64 the keyframes each was matched
    against, -1 padding; scale: the factor on the prior of the cells that are not confident
    (1.0 with ``fuse="prior"`` or no confident cell).
    """

    depth: np.ndarray
    confident: np.ndarray
    neighbours: np.ndarray
    scale: float


def grey_images(images: np.ndarray) -> np.ndarray:
    """(F, H, W) float32 luma (BT.601) of (F, 3, H, W) float32 RGB in [0, 1]."""
    imgs = np.asarray(images, dtype=np.float32)
    return (0.299 * imgs[:, 0] + 0.587 * imgs[:, 1] + 0.114 * imgs[:, 2]).astype(np.float32)


def choose_neighbours(poses: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                      depth: np.ndarray, params: MultiViewDepthParams) -> np.ndarray:
    """(F, n) int64: per keyframe at most ``params.neighbours`` others, best first, -1 after.

    poses: (F, 4, 4) camera-to-world; K: (F, 3, 3) intrinsics at ``image_size`` (W, H),
    pixels; depth: (F, h, w) the prior, metres. A candidate needs a baseline over the median
    prior depth of at least ``min_ratio``, an optical axis within ``max_angle`` degrees and
    half of an 8 x 6 grid of the prior's points in its image; candidates are ranked by
    |log(ratio / target_ratio)|.
    """
    W, H = image_size
    f, h, w = depth.shape
    n = params.neighbours
    out = np.full((f, n), -1, np.int64)
    if f < 2:
        return out
    gy, gx = np.meshgrid((np.arange(6) + 0.5) / 6, (np.arange(8) + 0.5) / 8, indexing="ij")
    d = depth[:, (gy * h).astype(int), (gx * w).astype(int)].reshape(f, -1)  # (F, 48)
    pix = np.stack([gx.ravel() * W, gy.ravel() * H, np.ones(gx.size)], 1)  # (48, 3)
    rays = pix @ np.linalg.inv(K).transpose(0, 2, 1)  # (F, 48, 3) camera
    world = (rays * d[..., None]) @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    rel = world[:, None] - poses[None, :, None, :3, 3]  # (F_i, F_j, 48, 3)
    q = rel @ (poses[:, :3, :3] @ K.transpose(0, 2, 1))[None]  # camera j's pixels
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = q[..., 0] / z, q[..., 1] / z
    seen = ((z > 0.05) & (u >= 0) & (u < W) & (v >= 0) & (v < H)).mean(axis=2)  # (F, F)
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    med = np.maximum(np.median(depth.reshape(f, -1), axis=1), 1e-3)
    ratio = np.linalg.norm(centres[:, None] - centres[None], axis=2) / med[:, None]
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    ok = (ratio >= params.min_ratio) & (angle <= params.max_angle) & (seen >= 0.5)
    np.fill_diagonal(ok, False)
    with np.errstate(divide="ignore"):
        rank = np.where(ok, np.abs(np.log(ratio / params.target_ratio)), np.inf)
    order = np.argsort(rank, axis=1, kind="stable")[:, :n]
    good = np.take_along_axis(ok, order, 1)
    out[:, :order.shape[1]] = np.where(good, order, -1)
    return out


@kernel
def _sweep_kernel(grey: np.ndarray, prior_up: np.ndarray, M: np.ndarray, B: np.ndarray,
                  nbrs: np.ndarray, scales: np.ndarray, cell: int, margin: int, step: int,
                  min_texture: float, active: np.ndarray, i0: int, i1: int, cost: np.ndarray,
                  seen: np.ndarray, texture: np.ndarray) -> None:
    """Keyframes i0..i1-1 of :func:`sweep_costs` into cost, seen, texture (zeros given)."""
    F, H, W = grey.shape
    h, w = H // cell, W // cell
    S = scales.shape[0]
    n = nbrs.shape[1]
    warped = np.empty((H, W), np.float32)
    inside = np.zeros((H, W), np.bool_)  # only the sampled pixels are ever set
    need = np.zeros((H, W), np.bool_)  # in the window of a cell that gets a cost
    todo = np.zeros((h, w), np.bool_)
    # per image row the columns [row_lo, row_hi) that hold every needed pixel; only those
    # are carried and summed (a row outside every window is skipped: no cell reads it)
    row_lo = np.empty(H, np.int64)
    row_hi = np.empty(H, np.int64)
    ax = np.empty((H, W), np.float64)
    uu = np.empty(W, np.float64)
    vv = np.empty(W, np.float64)
    zz = np.empty(W, np.float64)
    ay = np.empty((H, W), np.float64)
    az = np.empty((H, W), np.float64)
    sr = np.empty((h, w), np.float64)
    srr = np.empty((h, w), np.float64)
    cnt = np.empty((h, w), np.float64)
    p_w = np.zeros(W + 1, np.float64)
    p_ww = np.zeros(W + 1, np.float64)
    p_rw = np.zeros(W + 1, np.float64)
    p_in = np.zeros(W + 1, np.float64)
    # the rows off the sampled ones are never written and must add nothing
    r_w = np.zeros((H, w), np.float64)
    r_ww = np.zeros((H, w), np.float64)
    r_rw = np.zeros((H, w), np.float64)
    r_in = np.zeros((H, w), np.float64)
    for i in range(i0, i1):
        ref = grey[i]
        for cy in range(h):
            for cx in range(w):
                y0, y1 = max(cy * cell - margin, 0), min(cy * cell + cell + margin, H)
                x0, x1 = max(cx * cell - margin, 0), min(cx * cell + cell + margin, W)
                a = 0.0
                b = 0.0
                m = 0
                # the window's rows and columns that are multiples of step
                for y in range(y0 + (-y0) % step, y1, step):
                    for x in range(x0 + (-x0) % step, x1, step):
                        r = ref[y, x]
                        a += r
                        b += r * r
                        m += 1
                sr[cy, cx] = a
                srr[cy, cx] = b
                cnt[cy, cx] = m
                texture[i, cy, cx] = b / m - (a / m) * (a / m)
                todo[cy, cx] = texture[i, cy, cx] >= min_texture and active[i, cy, cx]
        need[:, :] = False
        row_lo[:] = W
        row_hi[:] = 0
        for cy in range(h):
            for cx in range(w):
                if todo[cy, cx]:
                    y0, y1 = max(cy * cell - margin, 0), min(cy * cell + cell + margin, H)
                    x0, x1 = max(cx * cell - margin, 0), min(cx * cell + cell + margin, W)
                    need[y0:y1, x0:x1] = True
                    for y in range(y0, y1):
                        row_lo[y] = min(row_lo[y], x0)
                        row_hi[y] = max(row_hi[y], x1)
        for k in range(n):
            j = nbrs[i, k]
            if j < 0:
                continue
            img = grey[j]
            b0, b1, b2 = B[i, k, 0], B[i, k, 1], B[i, k, 2]
            for y in range(0, H, step):
                py = y + 0.5
                for x in range(row_lo[y] + (-row_lo[y]) % step, row_hi[y], step):
                    px = x + 0.5
                    d = prior_up[i, y, x]
                    ax[y, x] = d * (M[i, k, 0, 0] * px + M[i, k, 0, 1] * py + M[i, k, 0, 2])
                    ay[y, x] = d * (M[i, k, 1, 0] * px + M[i, k, 1, 1] * py + M[i, k, 1, 2])
                    az[y, x] = d * (M[i, k, 2, 0] * px + M[i, k, 2, 1] * py + M[i, k, 2, 2])
            for s in range(S):
                sc = scales[s]
                for y in range(0, H, step):
                    # the row's projections first (no branch: the compiler vectorises it),
                    # then its samples
                    xa = row_lo[y] + (-row_lo[y]) % step
                    xb = row_hi[y]
                    for x in range(xa, xb, step):
                        qz = sc * az[y, x] + b2
                        rz = 1.0 / qz
                        uu[x] = (sc * ax[y, x] + b0) * rz - 0.5
                        vv[x] = (sc * ay[y, x] + b1) * rz - 0.5
                        zz[x] = qz
                    for x in range(xa, xb, step):
                        u = uu[x]
                        v = vv[x]
                        if not (need[y, x] and zz[x] > 1e-3 and u >= 0.0 and u <= W - 1
                                and v >= 0.0 and v <= H - 1):
                            inside[y, x] = False
                            continue
                        ui = min(int(u), W - 2)
                        vi = min(int(v), H - 2)
                        fu = np.float32(u - ui)
                        fv = np.float32(v - vi)
                        # unsigned indices: no wrap-around test per load (u, v >= 0 here)
                        c0, c1 = np.uint64(ui), np.uint64(ui + 1)
                        r0, r1 = np.uint64(vi), np.uint64(vi + 1)
                        warped[y, x] = ((1 - fv) * ((1 - fu) * img[r0, c0] + fu * img[r0, c1])
                                        + fv * ((1 - fu) * img[r1, c0] + fu * img[r1, c1]))
                        inside[y, x] = True
                # window sums, separably: per sampled row the prefix sums of the warped image,
                # its square, its product with the reference and the inside count (over the
                # sampled columns), differenced at each cell column's window; then each
                # cell's sampled rows added (the other rows' sums stay zero)
                for y in range(0, H, step):
                    lo, hi = row_lo[y], row_hi[y]
                    if hi <= lo:
                        continue
                    a1 = 0.0
                    a2 = 0.0
                    a3 = 0.0
                    a4 = 0.0
                    p_w[lo] = 0.0
                    p_ww[lo] = 0.0
                    p_rw[lo] = 0.0
                    p_in[lo] = 0.0
                    for x in range(lo, hi):
                        if inside[y, x]:  # False off the sampled columns (never set)
                            q = warped[y, x]
                            a1 += q
                            a2 += q * q
                            a3 += ref[y, x] * q
                            a4 += 1.0
                        p_w[x + 1] = a1
                        p_ww[x + 1] = a2
                        p_rw[x + 1] = a3
                        p_in[x + 1] = a4
                    for cx in range(w):
                        x0, x1 = max(cx * cell - margin, 0), min(cx * cell + cell + margin, W)
                        if x0 < lo or x1 > hi:
                            continue  # no cell that gets a cost reads this window's row
                        r_w[y, cx] = p_w[x1] - p_w[x0]
                        r_ww[y, cx] = p_ww[x1] - p_ww[x0]
                        r_rw[y, cx] = p_rw[x1] - p_rw[x0]
                        r_in[y, cx] = p_in[x1] - p_in[x0]
                for cy in range(h):
                    y0, y1 = max(cy * cell - margin, 0), min(cy * cell + cell + margin, H)
                    for cx in range(w):
                        if not todo[cy, cx]:
                            continue
                        m = cnt[cy, cx]
                        n_in = 0.0
                        for y in range(y0, y1):
                            n_in += r_in[y, cx]
                        if n_in < m - 0.5:
                            continue
                        sw = 0.0
                        sww = 0.0
                        srw = 0.0
                        for y in range(y0, y1):
                            sw += r_w[y, cx]
                            sww += r_ww[y, cx]
                            srw += r_rw[y, cx]
                        cov = srw - sr[cy, cx] * sw / m
                        var_r = srr[cy, cx] - sr[cy, cx] * sr[cy, cx] / m
                        var_w = max(sww - sw * sw / m, 0.0)
                        den = math.sqrt(max(var_r * var_w, 1e-12))
                        cost[i, s, cy, cx] += 1.0 - cov / den
                        seen[i, s, cy, cx] += 1.0


def _warp_matrices(K: np.ndarray, poses: np.ndarray, nbrs: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(F, n, 3, 3) M and (F, n, 3) B: keyframe i's pixel (x, y, 1) at depth d lands at
    ``d * M @ (x, y, 1) + B`` in neighbour k's homogeneous pixels (zeros for padding)."""
    f, n = nbrs.shape
    M = np.zeros((f, n, 3, 3))
    B = np.zeros((f, n, 3))
    Kinv = np.linalg.inv(K)
    inv = np.linalg.inv(poses)
    for i in range(f):
        for k in range(n):
            j = nbrs[i, k]
            if j < 0:
                continue
            T = inv[j] @ poses[i]  # camera i -> camera j
            M[i, k] = K[j] @ T[:3, :3] @ Kinv[i]
            B[i, k] = K[j] @ T[:3, 3]
    return M, B


def _check_inputs(grey: np.ndarray, prior_up: np.ndarray, K: np.ndarray, poses: np.ndarray,
                  nbrs: np.ndarray, cell: int, step: int) -> None:
    f, H, W = grey.shape
    if prior_up.shape != (f, H, W):
        raise ValueError(f"prior_up must have shape {(f, H, W)}, got {prior_up.shape}")
    if K.shape != (f, 3, 3) or poses.shape != (f, 4, 4):
        raise ValueError(f"K and poses must have shapes ({f}, 3, 3) and ({f}, 4, 4), got "
                         f"{K.shape} and {poses.shape}")
    if nbrs.ndim != 2 or nbrs.shape[0] != f or (nbrs >= f).any():
        raise ValueError(f"nbrs must be (F, n) indices below F={f} (-1 padding), got "
                         f"shape {nbrs.shape}")
    if cell < 1 or H % cell or W % cell or H < 2 * cell or W < 2 * cell:
        raise ValueError(f"the image {W}x{H} must be a multiple of the cell size {cell}")
    if not 1 <= step <= cell:
        raise ValueError(f"the window step must be in [1, the cell size {cell}], got {step}")


def sweep_costs(grey: np.ndarray, prior_up: np.ndarray, K: np.ndarray, poses: np.ndarray,
                nbrs: np.ndarray, scales: np.ndarray, cell: int, margin: int,
                threads: int = 1, step: int = 1, min_texture: float | None = None,
                active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cost volume of F keyframes at feature resolution (compiled).

    grey: (F, H, W) float32 network images in [0, 1]; prior_up: (F, H, W) metres, the prior
    at network size; K: (F, 3, 3) network intrinsics, pixels; poses: (F, 4, 4)
    camera-to-world; nbrs: (F, n) of :func:`choose_neighbours`; scales: (S,) factors on the
    prior; cell: network pixels per feature cell; margin: pixels the window reaches beyond;
    threads: keyframes in spans, two a thread, over this many threads (the kernel leaves the
    GIL; the result is the same); step: the window's pixels taken, every ``step``-th row and
    column of the image (1: all; 2 a quarter of the warps, as sparse window patterns in
    PatchMatch stereo); min_texture: cells whose texture is below it get no cost (cost and
    seen stay 0), and pixels in no other cell's window are not warped: :func:`decide` never
    trusts such a cell, so its matching is work for nothing (None: every cell); active:
    (F, h, w) bool, the cells to match (None: all), the others handled as those under
    min_texture (a later pass matches only the cells the earlier ones left unsure). Returns
    cost (F, S, h, w) float32 the sum over the neighbours that see the whole window of 1 -
    NCC, seen (F, S, h, w) float32 their number, texture (F, h, w) float32 the grey variance
    over each window (all over the pixels taken).
    """
    g = np.ascontiguousarray(grey, np.float32)
    p = np.ascontiguousarray(prior_up)  # float32 (the runtime's) or float64, as given
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float64)
    K = np.asarray(K, np.float64)
    poses = np.asarray(poses, np.float64)
    nb = np.ascontiguousarray(nbrs, np.int64)
    _check_inputs(g, p, K, poses, nb, cell, step)
    M, B = _warp_matrices(K, poses, nb)
    f, H, W = g.shape
    h, w = H // cell, W // cell
    sc = np.ascontiguousarray(scales, np.float64)
    cost = np.zeros((f, len(sc), h, w), np.float32)
    seen = np.zeros((f, len(sc), h, w), np.float32)
    texture = np.zeros((f, h, w), np.float32)
    act = _active_cells(active, (f, h, w))
    span_len = max(1, math.ceil(f / (2 * max(threads, 1))))  # two spans per thread
    chunks = [(a, min(a + span_len, f)) for a in range(0, f, span_len)]

    skip = -1.0 if min_texture is None else float(min_texture)

    def run(span: tuple[int, int]) -> None:
        _sweep_kernel(g, p, M, B, nb, sc, int(cell), int(margin), int(step), skip, act,
                      span[0], span[1], cost, seen, texture)

    if threads > 1 and len(chunks) > 1:
        list(shared_thread_pool("scatterdet-sweep", threads).map(run, chunks))
    else:
        for span in chunks:
            run(span)
    return cost, seen, texture


def _active_cells(active: np.ndarray | None, shape: tuple[int, int, int]) -> np.ndarray:
    """The (F, h, w) bool mask of the cells to match (all of them for None)."""
    if active is None:
        return np.ones(shape, np.bool_)
    act = np.ascontiguousarray(active, np.bool_)
    if act.shape != shape:
        raise ValueError(f"active must have the cost grid's shape {shape}, got {act.shape}")
    return act


def sweep_costs_reference(grey: np.ndarray, prior_up: np.ndarray, K: np.ndarray,
                          poses: np.ndarray, nbrs: np.ndarray, scales: np.ndarray, cell: int,
                          margin: int, step: int = 1, min_texture: float | None = None,
                          active: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sweep_costs` in plain numpy (the tests' reference; slow)."""
    g = np.asarray(grey, np.float64)
    f, H, W = g.shape
    _check_inputs(g, prior_up, K, poses, nbrs, cell, step)
    h, w = H // cell, W // cell
    S = len(scales)
    act = _active_cells(active, (f, h, w))
    M, B = _warp_matrices(np.asarray(K, np.float64), np.asarray(poses, np.float64), nbrs)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs)], -1)  # (H, W, 3)

    def taken(lo: int, hi: int) -> slice:  # the multiples of step in [lo, hi)
        return slice(-(-lo // step) * step, hi, step)

    windows = [(cy, cx, taken(max(cy * cell - margin, 0), min(cy * cell + cell + margin, H)),
                taken(max(cx * cell - margin, 0), min(cx * cell + cell + margin, W)))
               for cy in range(h) for cx in range(w)]
    cost = np.zeros((f, S, h, w), np.float32)
    seen = np.zeros((f, S, h, w), np.float32)
    texture = np.zeros((f, h, w), np.float32)
    for i in range(f):
        for cy, cx, sy, sx in windows:
            texture[i, cy, cx] = g[i][sy, sx].var()
        for k, j in enumerate(nbrs[i]):
            if j < 0:
                continue
            a = pix @ M[i, k].T  # (H, W, 3)
            for s, sc in enumerate(scales):
                q = (prior_up[i] * sc)[..., None] * a + B[i, k]
                z = q[..., 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    u = q[..., 0] / z - 0.5
                    v = q[..., 1] / z - 0.5
                ok = (z > 1e-3) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
                ui = np.clip(np.where(ok, u, 0).astype(int), 0, W - 2)
                vi = np.clip(np.where(ok, v, 0).astype(int), 0, H - 2)
                fu, fv = np.where(ok, u, 0) - ui, np.where(ok, v, 0) - vi
                img = g[j]
                warped = ((1 - fv) * ((1 - fu) * img[vi, ui] + fu * img[vi, ui + 1])
                          + fv * ((1 - fu) * img[vi + 1, ui] + fu * img[vi + 1, ui + 1]))
                for cy, cx, sy, sx in windows:
                    if not ok[sy, sx].all() or not act[i, cy, cx] or (
                            min_texture is not None and texture[i, cy, cx] < min_texture):
                        continue
                    r, q2 = g[i][sy, sx].ravel(), warped[sy, sx].ravel()
                    cov = ((r - r.mean()) * (q2 - q2.mean())).sum()
                    den = math.sqrt(max(((r - r.mean()) ** 2).sum()
                                        * ((q2 - q2.mean()) ** 2).sum(), 1e-12))
                    cost[i, s, cy, cx] += 1.0 - cov / den
                    seen[i, s, cy, cx] += 1.0
    return cost, seen, texture


def decide(cost: np.ndarray, seen: np.ndarray, texture: np.ndarray, prior: np.ndarray,
           scales: np.ndarray, params: MultiViewDepthParams, already: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's depth and where it is confident.

    cost, seen: (F, S, h, w) of :func:`sweep_costs`; texture: (F, h, w); prior: (F, h, w)
    metres; scales: (S,); already: (F, h, w) bool, cells an earlier pass made confident,
    which count towards ``min_share`` (None: none). Returns depth (F, h, w) float32 metres
    (the parabola's minimum between the best plane's neighbours) and confident (F, h, w)
    bool (see the module docstring; a keyframe under ``min_share`` confident cells, those
    of ``already`` included, has no new one).
    """
    f, S, h, w = cost.shape
    if seen.shape != cost.shape or texture.shape != (f, h, w) or prior.shape != (f, h, w) \
            or len(scales) != S or S < 3:
        raise ValueError(f"decide needs cost and seen (F, S, h, w) with S >= 3 the number of "
                         f"scales ({len(scales)}), texture and prior (F, h, w); got "
                         f"{cost.shape}, {seen.shape}, {texture.shape}, {prior.shape}")
    depth = np.empty((f, h, w), np.float32)
    confident = np.empty((f, h, w), np.bool_)
    _decide_kernel(np.ascontiguousarray(cost, np.float32), np.ascontiguousarray(seen, np.float32),
                   np.ascontiguousarray(texture, np.float32),
                   np.ascontiguousarray(prior, np.float32), np.log(np.asarray(scales, np.float64)),
                   np.float32(params.min_ncc), np.float32(params.min_margin),
                   np.float32(params.min_texture), depth, confident)
    total = confident if already is None else confident | already
    weak = total.reshape(len(confident), -1).mean(axis=1) < params.min_share
    confident[weak] = False
    return depth, confident


@kernel
def _decide_kernel(cost: np.ndarray, seen: np.ndarray, texture: np.ndarray, prior: np.ndarray,
                   log_s: np.ndarray, min_ncc: np.float32, min_margin: np.float32,
                   min_texture: np.float32, depth: np.ndarray, confident: np.ndarray) -> None:
    """:func:`decide` per cell into depth and confident (min_share aside), in float32 as the
    cost is: the mean cost per plane (2 where no neighbour saw it), the best (the first of
    equal ones), the best more than two planes away, and the parabola through the best and its
    two planes (clamped one plane in from the ends)."""
    f, S, h, w = cost.shape
    mean = np.empty((S, h, w), np.float32)
    two = np.float32(2.0)
    one = np.float32(1.0)
    half = np.float32(0.5)
    tiny = np.float32(1e-6)
    step = log_s[1] - log_s[0]
    for i in range(f):
        for s in range(S):
            for y in range(h):
                for x in range(w):
                    n = seen[i, s, y, x]
                    m = cost[i, s, y, x] / max(n, one)
                    mean[s, y, x] = m if n > 0 else two
        for y in range(h):
            for x in range(w):
                best = 0
                for s in range(1, S):
                    if mean[s, y, x] < mean[best, y, x]:
                        best = s
                c_best = mean[best, y, x]
                c_far = np.float32(9.0)
                for s in range(S):
                    if abs(s - best) > 2 and mean[s, y, x] < c_far:
                        c_far = mean[s, y, x]
                b = min(max(best, 1), S - 2)
                cm, c0, cp = mean[b - 1, y, x], mean[b, y, x], mean[b + 1, y, x]
                den = cm - two * c0 + cp
                off = half * (cm - cp) / max(den, tiny) if den > tiny else np.float32(0.0)
                off = min(max(off, -half), half)
                depth[i, y, x] = np.float32(np.float64(prior[i, y, x])
                                            * math.exp(log_s[b] + np.float64(off) * step))
                confident[i, y, x] = (one - c_best > min_ncc and c_far - c_best > min_margin
                                      and 0 < best < S - 1 and texture[i, y, x] > min_texture)


def multiview_depth(depth: np.ndarray, images: np.ndarray, K_net: np.ndarray,
                    poses: np.ndarray, params: MultiViewDepthParams, threads: int = 1
                    ) -> MultiViewDepth:
    """The monocular depth of F keyframes refined by the plane sweep over their neighbours.

    depth: (F, h, w) float32 metres, the image stage's, at feature resolution; images: (F, 3,
    H, W) float32 RGB in [0, 1] at network size (H, W the same multiple of h, w); K_net:
    (F, 3, 3) (or one (3, 3)) network intrinsics, pixels; poses: (F, 4, 4) camera-to-world;
    threads: see :func:`sweep_costs`.
    """
    prior = np.asarray(depth, np.float32)
    f, h, w = prior.shape
    imgs = np.asarray(images, np.float32)
    H, W = imgs.shape[2:]
    stride = H // h
    if imgs.shape[:2] != (f, 3) or H % h or W % w or W // w != stride:
        raise ValueError(f"images (F, 3, H, W) must match depth {prior.shape} by an integer "
                         f"stride, got {imgs.shape}")
    K = np.asarray(K_net, np.float64)
    if K.shape == (3, 3):
        K = np.repeat(K[None], f, axis=0)
    P = np.asarray(poses, np.float64)
    if K.shape != (f, 3, 3) or P.shape != (f, 4, 4):
        raise ValueError(f"K_net and poses must have shapes ({f}, 3, 3) (or (3, 3)) and ({f}, "
                         f"4, 4), got {K.shape} and {P.shape}")
    nbrs = choose_neighbours(P, K, (W, H), prior, params)
    confident = np.zeros(prior.shape, bool)
    if not (nbrs >= 0).any():
        return MultiViewDepth(prior.copy(), confident, nbrs, 1.0)
    safe = np.where(np.isfinite(prior) & (prior > 0), prior, 0.0).astype(np.float32)
    grey = grey_images(imgs)
    # decide trusts a cell only where its float32 texture exceeds min_texture; the margin
    # under it covers that rounding, so no cell decide could trust is skipped
    skip = params.min_texture - 1e-6 * abs(params.min_texture)
    swept = np.zeros(prior.shape, np.float32)  # read only where confident
    fused, scale, centre = prior.copy(), 1.0, safe
    for scales in params.pass_scales():
        # the first pass sweeps around the prior; each later one around the fused depth,
        # over the cells still unsure: where the prior was off by more than the range, the
        # fill has brought many within it
        centre_up = np.stack([cv2.resize(d, (W, H), interpolation=cv2.INTER_LINEAR)
                              for d in centre])
        cost, seen, texture = sweep_costs(grey, centre_up, K, P, nbrs, scales, stride,
                                          params.margin, threads, params.window_step, skip,
                                          active=~confident)
        again, more = decide(cost, seen, texture, centre, scales, params, already=confident)
        more &= ~confident & (safe > 0)
        if params.consistency > 0:
            more = consistent_cells(np.where(more, again, swept), more, confident | more, K,
                                    P, nbrs, stride, params.consistency)
        if not more.any():
            if params.pass_ranges:
                continue  # a later pass has another range
            break
        swept = np.where(more, again, swept).astype(np.float32)
        confident = confident | more
        fused, scale = _fuse(prior, safe, swept, confident, K, P, stride, params)
        centre = np.where(safe > 0, fused, 0.0).astype(np.float32)
    return MultiViewDepth(fused, confident, nbrs, scale)


def consistent_cells(depth: np.ndarray, candidates: np.ndarray, confident: np.ndarray,
                     K: np.ndarray, poses: np.ndarray, nbrs: np.ndarray, cell: int,
                     band: float) -> np.ndarray:
    """(F, h, w) bool: the candidate cells that one of their neighbours confirms, the
    geometric check of multi-view stereo's fusion. A candidate's centre at its depth is carried
    into each neighbour it was matched against; it is confirmed where it lands on a confident
    cell of that neighbour whose depth is within ``band`` (relative) of the point's.

    depth: (F, h, w) metres, every candidate's and every confident cell's; candidates,
    confident: (F, h, w) bool (the candidates among the confident); K: (F, 3, 3) network
    intrinsics; poses: (F, 4, 4) camera-to-world; nbrs: (F, n) of :func:`choose_neighbours`;
    cell: network pixels per feature cell.
    """
    keep = np.zeros(candidates.shape, np.bool_)
    A, b = pixel_projection(K, poses)
    _consistent_kernel(np.ascontiguousarray(depth, np.float32),
                       np.ascontiguousarray(candidates, np.bool_),
                       np.ascontiguousarray(confident, np.bool_),
                       np.linalg.inv(np.asarray(K, np.float64)), np.asarray(poses, np.float64),
                       A, b, np.ascontiguousarray(nbrs, np.int64), int(cell), float(band), keep)
    return keep


@kernel
def _consistent_kernel(depth: np.ndarray, candidates: np.ndarray, confident: np.ndarray,
                       K_inv: np.ndarray, poses: np.ndarray, A: np.ndarray, b: np.ndarray,
                       nbrs: np.ndarray, cell: int, band: float, keep: np.ndarray) -> None:
    """:func:`consistent_cells` into keep (F, h, w), False given; A, b of
    ``runtime.visibility.pixel_projection``."""
    f, h, w = depth.shape
    for i in range(f):
        for y in range(h):
            for x in range(w):
                if not candidates[i, y, x]:
                    continue
                w0, w1, w2 = _lift(K_inv, poses, i, x, y, cell, depth[i, y, x])
                for k in range(nbrs.shape[1]):
                    j = nbrs[i, k]
                    if j < 0:
                        continue
                    Aj = A[j]
                    z = Aj[2, 0] * w0 + Aj[2, 1] * w1 + Aj[2, 2] * w2 + b[j, 2]
                    if not z > 1e-3:
                        continue
                    q0 = Aj[0, 0] * w0 + Aj[0, 1] * w1 + Aj[0, 2] * w2 + b[j, 0]
                    q1 = Aj[1, 0] * w0 + Aj[1, 1] * w1 + Aj[1, 2] * w2 + b[j, 1]
                    cu = math.floor(q0 / z / cell)
                    cv = math.floor(q1 / z / cell)
                    if not (0 <= cu < w and 0 <= cv < h):
                        continue
                    there = np.float64(depth[j, cv, cu])
                    if confident[j, cv, cu] and abs(z - there) < band * there:
                        keep[i, y, x] = True
                        break


def _fuse(prior: np.ndarray, safe: np.ndarray, swept: np.ndarray, confident: np.ndarray,
          K: np.ndarray, P: np.ndarray, stride: int, params: MultiViewDepthParams
          ) -> tuple[np.ndarray, float]:
    """The fused depth (F, h, w) float32 of :func:`multiview_depth` (the module docstring's
    step 4) and the scene's factor, from the sweep's depth and where it is confident."""
    scale = 1.0
    if params.fuse != "prior" and confident.any():
        scale = float(np.median(swept[confident] / safe[confident]))
    if params.fuse == "local" and confident.any():
        guide, known = swept, confident
        if params.propagate > 0:
            # other keyframes' confident cells seen from this one, where they agree with
            # its own estimate within the band: more anchors for its local scale
            own = prior * local_ratio(swept, safe, confident, scale, params.fuse_sigma,
                                      params.fuse_strength)
            seen_depth = project_confident(swept, confident, K, P, stride)
            band = math.log1p(params.propagate)
            with np.errstate(divide="ignore", invalid="ignore"):
                agree = (np.isfinite(seen_depth) & ~confident & (own > 0)
                         & (np.abs(np.log(seen_depth / own)) < band))
            guide = np.where(agree, seen_depth, swept).astype(np.float32)
            known = confident | agree
        fill = prior * local_ratio(guide, safe, known, scale, params.fuse_sigma,
                                   params.fuse_strength)
    else:
        fill = prior * np.float32(scale)
    return np.where(confident, swept, fill).astype(np.float32), scale


def local_ratio(swept: np.ndarray, prior: np.ndarray, confident: np.ndarray, scale: float,
                sigma: float, strength: float) -> np.ndarray:
    """(F, h, w) float32 the factor on the prior of every cell from its confident neighbours
    in the same keyframe: the normalised convolution of log(sweep / prior) over the confident
    cells with a Gaussian of ``sigma`` cells, shrunk towards the scene's ``scale`` as if that
    were ``strength`` of a window's worth of confident cells (the factor is the scene's far
    from any confident cell)."""
    safe = np.where(confident, prior, 1.0)
    log_r = np.where(confident, np.log(np.maximum(swept, 1e-6) / safe), 0.0).astype(np.float32)
    c = confident.astype(np.float32)
    f, h, w = prior.shape
    # every keyframe in one blur: stacked with zero rows between them wider than the kernel's
    # reach (OpenCV's float kernel spans 4 sigma each side), which is what the border gives
    # each alone
    gap = math.ceil(4 * sigma) + 2
    num = _blur_stacked(log_r * c, sigma, gap)
    den = _blur_stacked(c, sigma, gap)
    return np.exp((num + strength * math.log(scale)) / (den + strength)).astype(np.float32)


def _blur_stacked(maps: np.ndarray, sigma: float, gap: int) -> np.ndarray:
    """(F, h, w) float32: each map blurred by a Gaussian of ``sigma`` cells with zeros beyond
    its border, all in one call (the maps stacked with ``gap`` zero rows between them)."""
    f, h, w = maps.shape
    tall = np.zeros((f, h + gap, w), np.float32)
    tall[:, :h] = maps
    out = cv2.GaussianBlur(tall.reshape(f * (h + gap), w), (0, 0), sigma,
                           borderType=cv2.BORDER_CONSTANT)
    return out.reshape(f, h + gap, w)[:, :h]


def project_confident(depth: np.ndarray, confident: np.ndarray, K: np.ndarray,
                      poses: np.ndarray, cell: int) -> np.ndarray:
    """(F, h, w) float32: per keyframe and feature cell the nearest depth at which the other
    keyframes' confident cells (their centres at ``depth``, lifted by K and the poses) are
    seen in it; inf where none falls. depth, confident: (F, h, w); K: (F, 3, 3) network
    intrinsics; poses: (F, 4, 4) camera-to-world; cell: network pixels per cell."""
    f, h, w = depth.shape
    points, source, _, _ = _cell_points(depth, confident, K, poses, cell)
    if not len(points):
        return np.full((f, h, w), np.inf, np.float32)
    return nearest_depths(points, source, K, poses, (f, h, w), cell)


def _cell_points(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, poses: np.ndarray,
                 cell: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The centres of the cells in ``mask`` lifted to the world at their ``depth``: points
    (N, 3) float64 and their keyframe, row and column (N,) int64 each, keyframe by keyframe in
    C order. depth, mask: (F, h, w); K: (F, 3, 3) network intrinsics; poses: (F, 4, 4)
    camera-to-world; cell: network pixels per cell."""
    fi, ys, xs = np.nonzero(mask)
    points = np.empty((len(fi), 3), np.float64)
    _lift_kernel(np.ascontiguousarray(depth, np.float32), fi.astype(np.int64),
                 ys.astype(np.int64), xs.astype(np.int64),
                 np.linalg.inv(np.asarray(K, np.float64)), np.asarray(poses, np.float64),
                 int(cell), points)
    return points, fi.astype(np.int64), ys, xs


@inline
def _lift(K_inv: np.ndarray, poses: np.ndarray, i: int, x: int, y: int, cell: int,
          depth: float) -> tuple[float, float, float]:
    """The world point of keyframe i's cell (y, x) centre at ``depth`` along the optical axis
    (K_inv: (F, 3, 3) the network intrinsics inverted; poses: (F, 4, 4) camera-to-world)."""
    d = np.float64(depth)
    px, py = (x + 0.5) * cell, (y + 0.5) * cell
    Ki = K_inv[i]
    c0 = (px * Ki[0, 0] + py * Ki[0, 1] + Ki[0, 2]) * d
    c1 = (px * Ki[1, 0] + py * Ki[1, 1] + Ki[1, 2]) * d
    c2 = (px * Ki[2, 0] + py * Ki[2, 1] + Ki[2, 2]) * d
    T = poses[i]
    return (c0 * T[0, 0] + c1 * T[0, 1] + c2 * T[0, 2] + T[0, 3],
            c0 * T[1, 0] + c1 * T[1, 1] + c2 * T[1, 2] + T[1, 3],
            c0 * T[2, 0] + c1 * T[2, 1] + c2 * T[2, 2] + T[2, 3])


@kernel
def _lift_kernel(depth: np.ndarray, fi: np.ndarray, ys: np.ndarray, xs: np.ndarray,
                 K_inv: np.ndarray, poses: np.ndarray, cell: int, out: np.ndarray) -> None:
    """:func:`_cell_points`' points into out (N, 3)."""
    for n in range(len(fi)):
        i, y, x = fi[n], ys[n], xs[n]
        out[n, 0], out[n, 1], out[n, 2] = _lift(K_inv, poses, i, x, y, cell, depth[i, y, x])
