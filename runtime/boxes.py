"""Geometry of oriented 3D boxes: validation, corners and exact IoU of yaw-rotated boxes.

Boxes follow ``shared/FORMAT.md`` "Oriented 3D boxes": ``(N, 7)`` float
``[x, y, z, dx, dy, dz, yaw]`` in the world frame (right-handed, z up, metres). ``(x, y, z)`` is
the geometric centre, ``(dx, dy, dz)`` the full extents along the box's own axes (metres, > 0)
and ``yaw`` the rotation about world +z in radians, counter-clockwise seen from above, taking
world +x to the box's local +x axis. Corners are ``center + R_z(yaw) @ (±dx/2, ±dy/2, ±dz/2)``;
roll and pitch are zero.

IoU is exact for such boxes: the bird's-eye intersection of two rotated rectangles is the
Sutherland-Hodgman clip of one rectangle by the four edges of the other, its area the shoelace
formula, and the 3D intersection that area times the overlap of the z intervals. The clipping
runs vectorised in numpy over all candidate pairs at once (no Python loop over pairs): polygons
live in fixed-width vertex buffers with a per-pair vertex count. Pairs whose bird's-eye
circumscribed circles (or, in 3D, z intervals) do not overlap are known to have zero
intersection and are never clipped, which makes sparse scenes cheap.

:func:`box_iou_3d_pairs` computes the IoU of given pairs only (the NMS's), by default through a
second exact method that is several times cheaper per pair: the footprints' intersection as an
integral of vertical slices in one box's frame (:func:`_slice_areas`), which agrees with the
clip to about 1e-15 m^2.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["UNIT_CORNERS", "box_corners", "box_iou_3d", "box_iou_3d_pairs", "box_iou_bev",
           "box_points", "move_boxes", "rotation_z", "validate_boxes"]

# Candidate pairs are processed in blocks of about this many (rows of ``a`` times ``len(b)``),
# which bounds the temporary memory at a few tens of MiB whatever N and M are.
_PAIR_BLOCK = 1 << 16

_HALF_PI = 0.5 * np.pi

# Bird's-eye corner signs of a box in its own frame, counter-clockwise seen from above.
_BEV_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2)


def validate_boxes(boxes: ArrayLike, name: str = "boxes") -> NDArray[np.float64]:
    """Check and coerce an array of oriented 3D boxes; the one validator for box arrays.

    Args:
        boxes: (N, 7) array-like ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and
            radians. N may be 0.
        name: what to call the array in error messages.

    Returns:
        (N, 7) float64 C-contiguous copy or view of ``boxes``.

    Raises:
        ValueError: ``boxes`` is not numeric, not of shape (N, 7), has a NaN or inf entry, or a
            size ``dx``, ``dy`` or ``dz`` that is not strictly positive.
    """
    try:
        array = np.ascontiguousarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric (N, 7) array: {error}") from None
    if array.ndim != 2 or array.shape[1] != 7:
        raise ValueError(
            f"{name} must have shape (N, 7) [x, y, z, dx, dy, dz, yaw], got {array.shape}"
        )
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        rows = np.flatnonzero(~finite)
        raise ValueError(f"{name} has NaN or inf values in rows {rows[:5].tolist()}")
    positive = (array[:, 3:6] > 0).all(axis=1)
    if not positive.all():
        row = int(np.flatnonzero(~positive)[0])
        raise ValueError(
            f"{name} must have positive sizes (dx, dy, dz); row {row} has "
            f"{array[row, 3:6].tolist()}"
        )
    return array


UNIT_CORNERS = 0.5 * np.concatenate(
    [
        np.concatenate([_BEV_SIGNS, -np.ones((4, 1))], axis=1),
        np.concatenate([_BEV_SIGNS, np.ones((4, 1))], axis=1),
    ]
)
"""(8, 3) the corners of a box in its unit frame (size 1), in :func:`box_corners`' order."""


def box_corners(boxes: ArrayLike) -> NDArray[np.float64]:
    """Corners of oriented 3D boxes.

    Args:
        boxes: (N, 7) ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.

    Returns:
        (N, 8, 3) float64 corners in the world frame, metres. Corners 0-3 are the bottom face
        (z = z_c - dz/2) and 4-7 the top face in the same order; within a face the box-frame
        signs of (x, y) are (+, +), (-, +), (-, -), (+, -), counter-clockwise seen from above.
        Edges are (i, (i + 1) % 4) and (i + 4, (i + 1) % 4 + 4) for the two faces and (i, i + 4)
        for the verticals.

    Raises:
        ValueError: ``boxes`` fails :func:`validate_boxes`.
    """
    return box_points(boxes, UNIT_CORNERS)


def box_points(boxes: ArrayLike, unit_points: ArrayLike) -> NDArray[np.float64]:
    """Points given in the boxes' unit frame (size 1, centre 0), placed in the world.

    Args:
        boxes: (N, 7) ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        unit_points: (T, 3) the same points for every box, or (N, T, 3) per box.

    Returns:
        (N, T, 3) float64 world points, metres (``runtime.meshing.unit_to_world`` of every box
        at once; :data:`UNIT_CORNERS` gives :func:`box_corners`).

    Raises:
        ValueError: ``boxes`` fails :func:`validate_boxes`.
    """
    array = validate_boxes(boxes)
    unit = np.asarray(unit_points, dtype=np.float64)
    if unit.ndim == 2:
        unit = unit[None]
    local = unit * array[:, None, 3:6]  # (N, T, 3) box frame
    cos, sin = np.cos(array[:, 6:7]), np.sin(array[:, 6:7])  # (N, 1) each
    points = np.empty_like(local)
    points[..., 0] = cos * local[..., 0] - sin * local[..., 1] + array[:, 0:1]
    points[..., 1] = sin * local[..., 0] + cos * local[..., 1] + array[:, 1:2]
    points[..., 2] = local[..., 2] + array[:, 2:3]
    return points


def rotation_z(angle: float) -> NDArray[np.float64]:
    """(4, 4) turn of the world about +z by ``angle`` radians, counter-clockwise from above."""
    c, s = np.cos(angle), np.sin(angle)
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]
    return M


def move_boxes(boxes: ArrayLike, motion: ArrayLike) -> NDArray[np.float64]:
    """Oriented boxes (N, 7) carried by a (4, 4) world motion that keeps z up (a turn about z,
    a shift, maybe a mirror of a horizontal axis): the centre moves, the yaw follows the box's
    +x axis (kept in [0, 2 pi)); sizes stay."""
    M = np.asarray(motion, dtype=np.float64)
    out = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy()
    out[:, :3] = out[:, :3] @ M[:3, :3].T + M[:3, 3]
    axis = np.stack([np.cos(out[:, 6]), np.sin(out[:, 6])], axis=1) @ M[:2, :2].T
    out[:, 6] = np.remainder(np.arctan2(axis[:, 1], axis[:, 0]), 2 * np.pi)
    return out


def box_iou_bev(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Bird's-eye IoU of every pair of oriented boxes: rotated-rectangle area IoU in the xy plane.

    Args:
        a: (N, 7) boxes ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        b: (M, 7) boxes, same format.

    Returns:
        (N, M) float64 in [0, 1]: intersection area over union area of the footprints; z, dz
        are ignored. Empty (N, M) when N or M is 0.

    Raises:
        ValueError: ``a`` or ``b`` fails :func:`validate_boxes`.
    """
    boxes_a, boxes_b = validate_boxes(a, "a"), validate_boxes(b, "b")
    inter = _intersections(boxes_a, boxes_b, use_z=False)  # (N, M) m^2
    area_a = boxes_a[:, 3] * boxes_a[:, 4]
    area_b = boxes_b[:, 3] * boxes_b[:, 4]
    return _ratio(inter, area_a, area_b)


def box_iou_3d(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """3D IoU of every pair of yaw-rotated boxes, exact.

    The intersection volume is the bird's-eye intersection area of the two rotated rectangles
    times the overlap of their z intervals; the union is the sum of volumes minus it.

    Args:
        a: (N, 7) boxes ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        b: (M, 7) boxes, same format.

    Returns:
        (N, M) float64 in [0, 1]. Empty (N, M) when N or M is 0.

    Raises:
        ValueError: ``a`` or ``b`` fails :func:`validate_boxes`.
    """
    boxes_a, boxes_b = validate_boxes(a, "a"), validate_boxes(b, "b")
    inter = _intersections(boxes_a, boxes_b, use_z=True)  # (N, M) m^3
    volume_a = boxes_a[:, 3] * boxes_a[:, 4] * boxes_a[:, 5]
    volume_b = boxes_b[:, 3] * boxes_b[:, 4] * boxes_b[:, 5]
    return _ratio(inter, volume_a, volume_b)


def box_iou_3d_pairs(a: ArrayLike, b: ArrayLike, *, clip: bool = False) -> NDArray[np.float64]:
    """3D IoU of matching rows, ``a[p]`` with ``b[p]``: the diagonal of :func:`box_iou_3d`, for
    callers that know which few pairs they need (the NMS after its bird's-eye pre-check).

    By default the footprints' intersection is integrated over vertical slices in the frame of
    each pair's ``b`` box (:func:`_slice_areas`: exact in exact arithmetic, within about 1e-15
    m^2 of the polygon clip, several times faster per pair). ``clip=True`` uses the very
    Sutherland-Hodgman arithmetic of :func:`box_iou_3d` instead, for a comparison that must come
    out as :func:`box_iou_3d`'s would (the NMS decides near-ties of its threshold with it).

    Args:
        a: (P, 7) boxes ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        b: (P, 7) boxes, same format.
        clip: polygon clipping instead of slice integration.

    Returns:
        (P,) float64 in [0, 1]; empty when P is 0.

    Raises:
        ValueError: ``a`` or ``b`` fails :func:`validate_boxes`, or their lengths differ.
    """
    boxes_a, boxes_b = validate_boxes(a, "a"), validate_boxes(b, "b")
    if len(boxes_a) != len(boxes_b):
        raise ValueError(f"a and b must hold as many boxes, got {len(boxes_a)} and "
                         f"{len(boxes_b)}")
    top_a, bottom_a = boxes_a[:, 2] + 0.5 * boxes_a[:, 5], boxes_a[:, 2] - 0.5 * boxes_a[:, 5]
    top_b, bottom_b = boxes_b[:, 2] + 0.5 * boxes_b[:, 5], boxes_b[:, 2] - 0.5 * boxes_b[:, 5]
    z_overlap = np.minimum(top_a, top_b) - np.maximum(bottom_a, bottom_b)  # (P,) metres
    inter = np.zeros(len(boxes_a), dtype=np.float64)  # (P,) m^3
    live = np.flatnonzero(z_overlap > 0)  # (Q,) pairs whose z intervals overlap
    if live.size:
        la, lb = boxes_a[live], boxes_b[live]
        if clip:
            subject = (la[:, 0:2] - lb[:, 0:2])[:, None, :] + _bev_offsets(la)  # (Q, 4, 2)
            area = _clipped_area(subject, _bev_offsets(lb))  # (Q,) m^2
        else:
            area = _slice_areas(la, lb)
        inter[live] = area * z_overlap[live]
    volume_a = boxes_a[:, 3] * boxes_a[:, 4] * boxes_a[:, 5]
    volume_b = boxes_b[:, 3] * boxes_b[:, 4] * boxes_b[:, 5]
    return np.clip(inter / (volume_a + volume_b - inter), 0.0, 1.0)


def _slice_areas(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P,) bird's-eye intersection areas (m^2) of the footprints of boxes ``a[p]`` and
    ``b[p]`` ((P, 7) each), integrated over vertical slices in the frame of ``b[p]``.

    In that frame ``b`` is the axis-aligned ``[-hx, hx] x [-hy, hy]`` and ``a`` a rectangle
    turned by ``phi``, brought into [-pi/4, pi/4] by quarter turns (which swap its extents)
    and made ``>= 0`` by mirroring y (``b`` is symmetric). The length of the slice ``x = const``
    of the intersection is ``g(x) = max(0, min(top_a(x), hy) - max(bot_a(x), -hy))``, where
    ``top_a`` / ``bot_a`` bound ``a``'s slice by its two pairs of parallel edges. ``g`` is
    piecewise linear, with kinks (and, for edges parallel to y, jumps) only at ``a``'s corners
    and where ``a``'s edges cross ``y = +-hy``; those 12 abscissae, clamped to the common x
    range and sorted, split it into linear pieces, and the midpoint rule is exact on each.
    Fixed-width arrays and no per-pair branching: several times cheaper than clipping.
    A slope of zero is replaced by 1e-300, which turns the edges parallel to y into bounds of
    +-1e300 times a non-zero number inside every piece of positive width (their corners are
    breakpoints), so no case is special.
    """
    yaw_b = b[:, 6]
    cos_b, sin_b = np.cos(yaw_b), np.sin(yaw_b)
    d_x, d_y = a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]
    cx = cos_b * d_x + sin_b * d_y  # (P,) a's centre in b's frame, metres
    cy = cos_b * d_y - sin_b * d_x
    turn = a[:, 6] - yaw_b
    quarters = np.round(turn / _HALF_PI)
    phi = turn - quarters * _HALF_PI  # (P,) in [-pi/4, pi/4]
    odd = (quarters % 2) != 0  # a quarter turn swaps a's extents
    ea = 0.5 * np.where(odd, a[:, 4], a[:, 3])  # (P,) a's half extent along its own u axis
    eb = 0.5 * np.where(odd, a[:, 3], a[:, 4])  # along v
    hx, hy = 0.5 * b[:, 3], 0.5 * b[:, 4]
    cos, sin = np.cos(phi), np.sin(phi)  # cos >= 0.707
    cy = np.where(sin < 0, -cy, cy)  # mirror y so that phi >= 0
    sin = np.maximum(np.abs(sin), 1e-300)
    reach_u, reach_v = cos * ea, sin * eb  # x offsets of the corners from a's centre
    left = np.maximum(cx - reach_u - reach_v, -hx)  # (P,) the common x range
    right = np.maximum(np.minimum(cx + reach_u + reach_v, hx), left)
    tan, cot = sin / cos, cos / sin
    xs = np.empty((len(a), 12))  # (P, 12) breakpoints
    xs[:, 0], xs[:, 1] = cx + reach_u - reach_v, cx + reach_u + reach_v  # corners
    xs[:, 2], xs[:, 3] = cx - reach_u - reach_v, cx - reach_u + reach_v
    for k, (u, y) in enumerate(((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))):
        # edge u = +-ea meets y = +-hy at v = (y hy - cy - sin u ea) / cos
        xs[:, 4 + k] = cx + u * reach_u - tan * (y * hy - cy - u * sin * ea)
        # edge v = +-eb meets y = +-hy at u = (y hy - cy - cos v eb) / sin
        xs[:, 8 + k] = cx + cot * (y * hy - cy - u * cos * eb) - u * reach_v
    np.clip(xs, left[:, None], right[:, None], out=xs)
    xs.sort(axis=1)
    width = xs[:, 1:] - xs[:, :-1]  # (P, 11) metres
    dx = 0.5 * (xs[:, 1:] + xs[:, :-1]) - cx[:, None]  # (P, 11) midpoints from a's centre
    # a's slice at dx: |cos dx + sin dy| <= ea and |-sin dx + cos dy| <= eb, dy = y - cy
    along_v, half_v = tan[:, None] * dx, (eb / cos)[:, None]
    along_u, half_u = cot[:, None] * dx, (ea / sin)[:, None]
    top = np.minimum(np.minimum(along_v + half_v, half_u - along_u) + cy[:, None], hy[:, None])
    bottom = np.maximum(np.maximum(along_v - half_v, -half_u - along_u) + cy[:, None],
                        -hy[:, None])
    length = np.maximum(top - bottom, 0.0)  # (P, 11) metres
    area: NDArray[np.float64] = (length * width).sum(axis=1)
    return area


def _ratio(
    inter: NDArray[np.float64], size_a: NDArray[np.float64], size_b: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Intersection over union from (N, M) intersections and (N,), (M,) areas or volumes."""
    union = size_a[:, None] + size_b[None, :] - inter  # (N, M), > 0 since sizes are positive
    # Rounding can put the clipped area a few ulps above the smaller box; IoU stays in [0, 1].
    return np.clip(inter / union, 0.0, 1.0)


def _bev_offsets(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 4, 2) bird's-eye corners of (N, 7) boxes relative to their centres, counter-clockwise."""
    local = 0.5 * _BEV_SIGNS[None, :, :] * boxes[:, None, 3:5]  # (N, 4, 2)
    cos, sin = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])  # (N, 1) each
    return np.stack(
        [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1]],
        axis=-1,
    )


def _intersections(
    a: NDArray[np.float64], b: NDArray[np.float64], *, use_z: bool
) -> NDArray[np.float64]:
    """(N, M) bird's-eye intersection areas (m^2), or volumes (m^3) when ``use_z``.

    Pairs whose circumscribed bird's-eye circles (or z intervals) are disjoint get 0 without
    clipping; the rest are clipped block by block.
    """
    n, m = len(a), len(b)
    out = np.zeros((n, m), dtype=np.float64)
    if n == 0 or m == 0:
        return out
    offsets_a, offsets_b = _bev_offsets(a), _bev_offsets(b)  # (N, 4, 2), (M, 4, 2)
    radius_a = 0.5 * np.hypot(a[:, 3], a[:, 4])  # (N,)
    radius_b = 0.5 * np.hypot(b[:, 3], b[:, 4])  # (M,)
    top_a, bottom_a = a[:, 2] + 0.5 * a[:, 5], a[:, 2] - 0.5 * a[:, 5]  # (N,) metres
    top_b, bottom_b = b[:, 2] + 0.5 * b[:, 5], b[:, 2] - 0.5 * b[:, 5]  # (M,) metres
    rows_per_block = max(1, _PAIR_BLOCK // m)
    for start in range(0, n, rows_per_block):
        block = slice(start, min(n, start + rows_per_block))
        delta = a[block, None, 0:2] - b[None, :, 0:2]  # (r, M, 2) centre of a minus centre of b
        reach = radius_a[block, None] + radius_b[None, :]  # (r, M)
        candidate = np.einsum("ijk,ijk->ij", delta, delta) < reach * reach  # (r, M)
        z_overlap = np.minimum(top_a[block, None], top_b[None, :]) - np.maximum(
            bottom_a[block, None], bottom_b[None, :]
        )  # (r, M) metres, <= 0 when the z intervals are disjoint
        if use_z:
            candidate &= z_overlap > 0
        rows, cols = np.nonzero(candidate)  # (P,) each
        if rows.size == 0:
            continue
        # Work in the frame centred on each pair's box b, which keeps coordinates small.
        subject = delta[rows, cols][:, None, :] + offsets_a[block][rows]  # (P, 4, 2)
        inter = _clipped_area(subject, offsets_b[cols])  # (P,) m^2
        if use_z:
            inter = inter * z_overlap[rows, cols]
        out[start + rows, cols] = inter
    return out


def _clipped_area(subject: NDArray[np.float64], clip: NDArray[np.float64]) -> NDArray[np.float64]:
    """Areas of P convex quadrilaterals clipped by P others (Sutherland-Hodgman, vectorised).

    Polygons travel in (P, V, 2) buffers with (P,) vertex counts; the slots after the last
    valid vertex repeat the first one, so every buffer is the closed polygon plus zero-length
    edges and the next vertex of slot i is always slot i + 1 (cyclically).

    Args:
        subject: (P, 4, 2) float64 vertices, counter-clockwise.
        clip: (P, 4, 2) float64 vertices, counter-clockwise, convex.

    Returns:
        (P,) float64 areas of the intersections, in the units of the inputs squared.
    """
    polygon = subject
    count = np.full(len(subject), 4, dtype=np.int64)  # (P,) valid vertices per polygon
    for k in range(4):
        polygon, count = _clip_by_edge(polygon, count, clip[:, k], clip[:, (k + 1) % 4])
    vertex_next = np.roll(polygon, -1, axis=1)  # (P, V, 2)
    cross = polygon[..., 0] * vertex_next[..., 1] - polygon[..., 1] * vertex_next[..., 0]
    area: NDArray[np.float64] = np.abs(0.5 * cross.sum(axis=1))  # padding adds zero-length edges
    return area


def _clip_by_edge(
    polygon: NDArray[np.float64],
    count: NDArray[np.int64],
    start: NDArray[np.float64],
    end: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Keep the part of each polygon left of the directed line ``start -> end``.

    Args:
        polygon: (P, V, 2) vertex buffers; vertices ``[:count]`` of each row are valid, in
            order, and the slots after them repeat vertex 0.
        count: (P,) int64 number of valid vertices per polygon.
        start: (P, 2) a point of each clipping line.
        end: (P, 2) a second point; the kept half-plane is to the left of start -> end.

    Returns:
        (P, W, 2) clipped vertex buffers in the same layout and their (P,) counts; W is the
        largest count, so no vertex is ever dropped. Empty polygons are all zeros.
    """
    n_pairs, width = polygon.shape[0], polygon.shape[1]
    if width == 0:  # every polygon is already empty
        return polygon, count
    valid = np.arange(width)[None, :] < count[:, None]  # (P, V)
    direction = end - start  # (P, 2)
    relative = polygon - start[:, None, :]  # (P, V, 2)
    # z of direction x relative: >= 0 on the left of the line (inside), < 0 on the right.
    side = direction[:, None, 0] * relative[..., 1] - direction[:, None, 1] * relative[..., 0]
    side_next = np.roll(side, -1, axis=1)  # (P, V) of the next vertex, thanks to the padding
    vertex_next = np.roll(polygon, -1, axis=1)  # (P, V, 2)
    inside = side >= 0
    crosses = valid & (inside != (side_next >= 0))  # edge vertex -> next vertex crosses the line
    # When crossing, side and side_next have opposite signs so the denominator is non-zero.
    t = side / np.where(crosses, side - side_next, 1.0)  # (P, V)
    crossing = polygon + t[..., None] * (vertex_next - polygon)  # (P, V, 2)
    # Each vertex emits itself if inside, then the crossing point of its outgoing edge if any.
    candidates = np.stack([polygon, crossing], axis=2).reshape(n_pairs, 2 * width, 2)
    emitted = np.stack([valid & inside, crosses], axis=2).reshape(n_pairs, 2 * width)
    new_count = emitted.sum(axis=1)  # (P,)
    new_width = int(new_count.max()) if n_pairs else 0
    first = candidates[np.arange(n_pairs), np.argmax(emitted, axis=1)]  # (P, 2)
    first[new_count == 0] = 0.0
    clipped = np.repeat(first[:, None, :], new_width, axis=1)  # (P, W, 2) padded with vertex 0
    position = np.cumsum(emitted, axis=1) - 1  # (P, 2V) slot of each emitted vertex
    rows = np.nonzero(emitted)[0]
    clipped[rows, position[emitted]] = candidates[emitted]
    return clipped, new_count
