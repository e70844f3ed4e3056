"""segment_sum: per-group sums of consecutive rows, as differences of a running sum."""

from __future__ import annotations

import numpy as np
import torch

from train.rows import segment_sum


def test_segment_sums_equal_direct_sums_with_empty_groups_anywhere():
    rng = np.random.default_rng(0)
    counts = torch.from_numpy(rng.integers(0, 5, size=60))
    counts[0] = counts[-1] = counts[30] = 0
    rows = torch.from_numpy(rng.normal(size=(int(counts.sum()), 3)))
    got = segment_sum(rows, counts)
    starts = np.concatenate([[0], np.cumsum(counts.numpy())[:-1]])
    for p, (s, c) in enumerate(zip(starts, counts.tolist())):
        np.testing.assert_allclose(got[p].numpy(), rows[s:s + c].sum(0).numpy(), atol=1e-12)


def test_no_rows_give_zero_sums():
    got = segment_sum(torch.zeros(0, 3), torch.zeros(4, dtype=torch.int64))
    assert got.shape == (4, 3) and torch.all(got == 0)


def test_float32_sums_stay_exact_after_a_large_running_total():
    """Far down a long running sum a small group's sum keeps float32 precision (the running
    sum is float64), where a float32 running sum would lose it."""
    big = torch.full((100_000, 1), 1000.0)
    small = torch.tensor([[1e-3], [2e-3]])
    rows = torch.cat([big, small]).to(torch.float32)
    got = segment_sum(rows, torch.tensor([100_000, 2]))
    assert abs(float(got[1, 0]) - 3e-3) < 1e-7  # 1e-16 of the 1e8 total; float32: about 6
    assert float(got[0, 0]) == 1e8
