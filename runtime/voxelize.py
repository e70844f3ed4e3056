"""Voxelisation and the sparse-conv "rulebook" of the sparse U-Net (paper Sec. 3.3).

The backbone runs as gather + matmul over index maps computed here, so that stock
onnxruntime (no custom operators) runs it. Conventions, shared with ``train/`` and ``export/``:

- A voxel's integer coordinates are ``floor(point / voxel_size)`` (world frame).
- Level 0 is the input voxel set; level ``l + 1`` holds ``unique(floor(coords_l / 2))``,
  sorted lexicographically by (x, y, z).
- ``neighbours[v, j]`` is the voxel at ``coords[v] + NEIGHBOUR_OFFSETS[j]`` (the 27 offsets in
  ``itertools.product((-1, 0, 1), repeat=3)`` order, ``j = 13`` is the voxel itself), or ``V``
  where there is none: the caller appends one zero row to its (V, C) feature matrix, so a
  3x3x3 submanifold convolution is ``sum_j feats_padded[neighbours[:, j]] @ W[j]``, i.e. a
  correlation ``out[x] = sum_o in[x + o] W[o]``.
- ``down[p, j]`` is the level-l child of level-(l+1) voxel ``p`` at ``2 * coords[p] +
  CHILD_OFFSETS[j]`` (``itertools.product((0, 1), repeat=3)`` order) or ``V_l`` where missing;
  ``up_parent[v]`` and ``up_offset[v]`` give each level-l voxel its parent and its offset index
  in that parent (so ``down[up_parent[v], up_offset[v]] == v``).

Lookups encode coordinates as int64 keys (21 bits per axis) and use ``np.searchsorted`` on
sorted keys; there is no Python loop over voxels. Torch-free.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from runtime._jit import kernel
from runtime.hashing import EMPTY, find_slot, table_bits
from runtime.sampling import as_points

__all__ = [
    "CHILD_OFFSETS",
    "NEIGHBOUR_OFFSETS",
    "UNetLevel",
    "UNetMaps",
    "UNetTransition",
    "Voxels",
    "build_unet_maps",
    "scatter_mean",
    "voxelize",
]

NEIGHBOUR_OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)
"""(27, 3) int64 offsets of the 3x3x3 neighbourhood; row 13 is (0, 0, 0)."""

CHILD_OFFSETS = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.int64)
"""(8, 3) int64 offsets of a voxel's children at the next finer level; index = 4x + 2y + z."""

_BITS = 21
_BIAS = 1 << (_BITS - 1)
COORD_LIMIT = _BIAS - 2
"""Largest |coordinate| accepted (so that coordinate +- 1 still encodes); 41.9 km at 0.04 m."""


@dataclass(frozen=True, eq=False)
class Voxels:
    """Unique voxels of a point set.

    coords: (V, 3) int32 voxel coordinates ``floor(point / voxel_size)``, world frame, sorted
        lexicographically by (x, y, z).
    point_to_voxel: (P,) int64 row of ``coords`` holding each point.
    """

    coords: np.ndarray
    point_to_voxel: np.ndarray


@dataclass(frozen=True, eq=False)
class UNetLevel:
    """One resolution level of the U-Net.

    coords: (V_l, 3) int32 voxel coordinates at this level (voxel size ``2**l`` times level 0's).
    neighbours: (V_l, 27) int64 index of the voxel at ``coords + NEIGHBOUR_OFFSETS[j]``,
        ``V_l`` where none exists.
    """

    coords: np.ndarray
    neighbours: np.ndarray


@dataclass(frozen=True, eq=False)
class UNetTransition:
    """The maps between level l (fine) and level l + 1 (coarse).

    down: (V_{l+1}, 8) int64 level-l index of the child at ``2 * parent + CHILD_OFFSETS[j]``,
        ``V_l`` where missing (pad level l's features with one zero row).
    up_parent: (V_l,) int64 level-(l+1) index of each level-l voxel's parent.
    up_offset: (V_l,) int64 in 0..7, that voxel's child offset index in its parent.
    """

    down: np.ndarray
    up_parent: np.ndarray
    up_offset: np.ndarray


@dataclass(frozen=True, eq=False)
class UNetMaps:
    """Index maps of a sparse U-Net: ``levels[l]`` for l in 0..L-1, ``transitions[l]`` between
    levels l and l + 1 (L - 1 of them)."""

    levels: tuple[UNetLevel, ...]
    transitions: tuple[UNetTransition, ...]


def _encode(coords: np.ndarray) -> np.ndarray:
    """(n, 3) int64 coordinates (|c| <= COORD_LIMIT + 1) -> (n,) int64 keys, order-preserving."""
    c = coords + _BIAS
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def _decode(keys: np.ndarray) -> np.ndarray:
    """(n,) int64 keys -> (n, 3) int64 coordinates."""
    mask = (1 << _BITS) - 1
    out = np.stack([keys >> (2 * _BITS), (keys >> _BITS) & mask, keys & mask], axis=1)
    return out - _BIAS


_NEIGHBOUR_KEYS = (
    (NEIGHBOUR_OFFSETS[:, 0] << (2 * _BITS))
    + (NEIGHBOUR_OFFSETS[:, 1] << _BITS)
    + NEIGHBOUR_OFFSETS[:, 2]
)  # (27,) key deltas: key(c + o) = key(c) + delta(o) while every axis stays encodable


def _check_range(coords: np.ndarray, name: str) -> None:
    if coords.size and np.abs(coords).max() > COORD_LIMIT:
        bad = int(np.flatnonzero(np.abs(coords).max(axis=1) > COORD_LIMIT)[0])
        raise ValueError(
            f"{name}[{bad}] = {coords[bad].tolist()} exceeds the voxel coordinate limit "
            f"+-{COORD_LIMIT}"
        )


def _check_coords(coords: object) -> np.ndarray:
    """Check voxel coordinates; return (V, 3) int64. They must be unique integers in range."""
    arr = np.asarray(coords)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"coords must have shape (V, 3), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"coords must be integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    _check_range(arr, "coords")
    return arr


@kernel
def _neighbour_rows(keys: np.ndarray, rows: np.ndarray, deltas: np.ndarray,
                    missing: int) -> np.ndarray:
    """(V, D) int64: the row holding key ``keys[i] + deltas[j]``, ``missing`` where none does.

    keys: (V,) int64 unique keys of the level (>= 0, as :func:`_encode` makes them); rows:
    (V,) int64 the row of each key; deltas: (D,) int64 key offsets. One hash table of the keys
    (``runtime.hashing``), then D probes per key.
    """
    n = keys.shape[0]
    bits = table_bits(n)
    table_keys = np.full(1 << bits, EMPTY, dtype=np.int64)
    table_rows = np.full(1 << bits, missing, dtype=np.int64)
    for i in range(n):
        slot = find_slot(table_keys, keys[i], bits)
        table_keys[slot] = keys[i]
        table_rows[slot] = rows[i]
    out = np.empty((n, deltas.shape[0]), dtype=np.int64)
    for i in range(n):
        for j in range(deltas.shape[0]):
            out[i, j] = table_rows[find_slot(table_keys, keys[i] + deltas[j], bits)]
    return out


def voxelize(points: np.ndarray, voxel_size: float) -> Voxels:
    """Unique voxels of a point cloud.

    Args:
        points: (P, 3) float32 (any real dtype), world frame, metres.
        voxel_size: voxel edge, metres (> 0).

    Returns:
        :class:`Voxels`: ``coords = floor(points / voxel_size)`` (computed in float64) made
        unique and sorted lexicographically (a sort of int64 keys, deterministic), and each
        point's row. P = 0 gives V = 0.
    """
    pts = as_points(points)
    vs = float(voxel_size)
    if not math.isfinite(vs) or vs <= 0:
        raise ValueError(f"voxel_size must be finite and > 0 (metres), got {voxel_size!r}")
    c = np.floor(pts / vs)  # (P, 3) float64
    if c.size and np.abs(c).max() > COORD_LIMIT:
        bad = int(np.flatnonzero(np.abs(c).max(axis=1) > COORD_LIMIT)[0])
        raise ValueError(
            f"points[{bad}] = {pts[bad].tolist()} lies beyond the voxel coordinate limit "
            f"+-{COORD_LIMIT} at voxel_size {vs}"
        )
    keys = _encode(c.astype(np.int64))
    uniq, inverse = np.unique(keys, return_inverse=True)
    return Voxels(
        coords=_decode(uniq).astype(np.int32),
        point_to_voxel=inverse.reshape(-1).astype(np.int64),
    )


def build_unet_maps(coords: np.ndarray, levels: int) -> UNetMaps:
    """Neighbour, down and up index maps for every level of a sparse U-Net.

    Args:
        coords: (V, 3) integer voxel coordinates of level 0, unique, any order (level 0 keeps
            it; :func:`voxelize` gives them sorted).
        levels: number of resolution levels L >= 1 (level 0 included).

    Returns:
        :class:`UNetMaps` with L levels and L - 1 transitions (conventions in the module
        docstring). Levels 1.. are sorted lexicographically. V = 0 gives empty maps.
    """
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be an int >= 1, got {levels!r}")
    cur = _check_coords(coords)  # (V_0, 3) int64
    keys = _encode(cur)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    dup = np.flatnonzero(sorted_keys[1:] == sorted_keys[:-1])
    if dup.size:
        i, j = sorted(int(x) for x in order[dup[0] : dup[0] + 2])
        raise ValueError(f"coords must be unique: rows {i} and {j} are both {cur[i].tolist()}")

    out_levels: list[UNetLevel] = []
    transitions: list[UNetTransition] = []
    for level in range(int(levels)):
        n = cur.shape[0]
        neighbours = _neighbour_rows(keys, np.arange(n, dtype=np.int64), _NEIGHBOUR_KEYS, n)
        out_levels.append(UNetLevel(coords=cur.astype(np.int32), neighbours=neighbours))
        if level == levels - 1:
            break
        parent = cur >> 1  # (V_l, 3) floor division by 2, also for negative coordinates
        parent_keys, up_parent = np.unique(_encode(parent), return_inverse=True)
        up_parent = up_parent.reshape(-1).astype(np.int64)
        child = cur - 2 * parent  # (V_l, 3) in {0, 1}
        up_offset = (4 * child[:, 0] + 2 * child[:, 1] + child[:, 2]).astype(np.int64)
        down = np.full((parent_keys.size, 8), n, dtype=np.int64)
        down[up_parent, up_offset] = np.arange(n, dtype=np.int64)  # unique (parent, offset)
        transitions.append(UNetTransition(down=down, up_parent=up_parent, up_offset=up_offset))
        keys = parent_keys
        cur = _decode(parent_keys)
    return UNetMaps(levels=tuple(out_levels), transitions=tuple(transitions))


def scatter_mean(values: np.ndarray, index: np.ndarray, num: int) -> np.ndarray:
    """Mean of the rows of ``values`` that share an index (the numpy reference).

    Args:
        values: (P, C) float, e.g. point features.
        index: (P,) int, row of the output each value goes to, in ``[0, num)``.
        num: number of output rows V (>= 0).

    Returns:
        (V, C) in the dtype of ``values`` (float64 for integer input), accumulated in float64;
        rows that receive no value are 0.
    """
    vals = np.asarray(values)
    if vals.ndim != 2:
        raise ValueError(f"values must have shape (P, C), got {vals.shape}")
    idx = np.asarray(index)
    if idx.shape != (vals.shape[0],):
        raise ValueError(f"index must have shape ({vals.shape[0]},), got {idx.shape}")
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"index must be integers, got dtype {idx.dtype}")
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise ValueError(f"num must be an int >= 0, got {num!r}")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= num):
        bad = int(np.flatnonzero((idx < 0) | (idx >= num))[0])
        raise ValueError(f"index[{bad}] = {int(idx[bad])} is outside [0, {num})")
    out_dtype = vals.dtype if np.issubdtype(vals.dtype, np.floating) else np.dtype(np.float64)
    n_ch = vals.shape[1]
    flat = (idx[:, None] * n_ch + np.arange(n_ch, dtype=np.int64)).reshape(-1)
    sums = np.bincount(flat, weights=vals.astype(np.float64).reshape(-1), minlength=num * n_ch)
    counts = np.bincount(idx, minlength=num).astype(np.float64)
    mean = sums.reshape(num, n_ch) / np.maximum(counts, 1.0)[:, None]
    return mean.astype(out_dtype)
