"""Row sums of consecutive groups, exported without a scatter.

onnxruntime's CPU ScatterND with ``reduction="add"`` (what ``index_add`` exports to) races
when indices repeat and more than one intra-op thread runs it: the same inputs gave sums off by
up to 0.15 from one run to the next with two threads, none with one (measured on the point
stage of val scenes; onnxruntime issues 18048 and 23396 report the same). The point stage's
pairs come grouped by point, so their per-point sums are differences of one running sum
instead: no scatter, deterministic, and the same in eager PyTorch and onnxruntime.
"""

from __future__ import annotations

import torch


def segment_sum(rows: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Sums (P, C) of rows (Q, C) that come in P consecutive groups of counts (P,) int64 rows
    (an empty group sums to zero), as differences of a float64 running sum (CumSum): in
    float64 the differences lose about 1e-16 of the running total, far below float32's
    rounding of the sums themselves. The running sum is read at each group's last row and at
    the row before its first (none for the first group); one zero row appended to ``rows``
    keeps those reads in range when there are no rows at all."""
    padded = torch.cat([rows, rows.new_zeros((1, rows.shape[1]))], dim=0)  # (Q + 1, C)
    running = torch.cumsum(padded.to(torch.float64), dim=0)
    end = torch.cumsum(counts, dim=0)  # one past each group's last row
    start = end - counts
    before = running[(start - 1).clamp(min=0)] * (start > 0).unsqueeze(1)
    total = (running[(end - 1).clamp(min=0)] - before) * (counts > 0).unsqueeze(1)
    return total.to(rows.dtype)
