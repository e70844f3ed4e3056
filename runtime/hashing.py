"""Open-addressing hash tables of non-negative int64 keys for the compiled glue kernels
(``runtime.scatter``'s dedup, ``runtime.voxelize``'s neighbour maps). Torch-free.

A table is an int64 key array of ``1 << bits`` slots filled with :data:`EMPTY` and any
parallel value arrays the kernel keeps; a key's home slot is the top ``bits`` bits of its
Fibonacci product (the low bits of the product mix poorly), and collisions probe linearly.
"""

from __future__ import annotations

import numpy as np

from runtime._jit import kernel

EMPTY = -1  # the key of an unused slot: every key stored must be >= 0
HASH_MUL = -7046029254386353131  # 0x9E3779B97F4A7C15 as an int64 (Fibonacci hashing)


@kernel
def table_bits(n: int) -> int:
    """Slots (as a power of two) for ``n`` keys: at least twice as many, at least 16."""
    bits = 4
    while (1 << bits) < 2 * n:
        bits += 1
    return bits


@kernel
def find_slot(table: np.ndarray, key: int, bits: int) -> int:
    """The slot holding ``key`` in ``table``, or the empty slot where it would go."""
    mask = (1 << bits) - 1
    slot = ((key * HASH_MUL) >> (64 - bits)) & mask
    while table[slot] != EMPTY and table[slot] != key:
        slot = (slot + 1) & mask
    return slot


def mix64(keys: np.ndarray, seed: int) -> np.ndarray:
    """(N,) uint64 pseudo-random keys, one per uint64 identity in ``keys`` and ``seed``: the
    finaliser of SplitMix64 (Steele, Lea and Flood 2014) on ``keys ^ seed``. Equal inputs give
    equal keys; any change of an identity or of the seed gives an unrelated key. Vectorised
    numpy (uint64 arithmetic wraps)."""
    z = np.asarray(keys, np.uint64) ^ np.uint64(seed & 0xFFFFFFFFFFFFFFFF)
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))
