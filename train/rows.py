"""Row sums by index, exported to the fast scatter of onnxruntime."""

from __future__ import annotations

import torch


def sum_rows(zeros: torch.Tensor, index: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """zeros (P, C) plus rows (Q, C) summed into the rows that index (Q,) int64 names.

    index_add becomes ScatterND(reduction="add") through the dynamo exporter, 30-60x faster
    in onnxruntime than the ScatterElements that scatter_add becomes (7-17 ms against 440 ms
    for 140k x 57 rows). The TorchScript exporter writes index_add as a scatter that keeps
    one of the duplicate rows instead of their sum, so under its tracing scatter_add is used.
    """
    if torch.jit.is_tracing():
        return zeros.scatter_add(0, index.unsqueeze(1).expand(-1, rows.shape[1]), rows)
    return zeros.index_add(0, index, rows)
