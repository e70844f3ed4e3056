"""Sparse-convolution U-Net (paper Sec. 3.3) written as gather + matmul over index maps that
the glue (``runtime.voxelize.build_unet_maps``) builds, so that it exports to stock ONNX
(Gather, MatMul, ScatterElements) with no spconv or MinkowskiEngine.

Index-map conventions (see runtime/voxelize.py): ``neighbours`` (V_l, 27) holds V_l where a
neighbour is missing, the caller's features get one zero row appended at that index; ``down``
(V_{l+1}, 8) likewise holds V_l; ``up_parent`` / ``up_offset`` (V_l,) name each voxel's parent
in level l+1 and its child slot 0..7.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from train.config import ModelConfig


def scatter_mean(
    values: torch.Tensor, index: torch.Tensor, num: int | torch.SymInt
) -> torch.Tensor:
    """Mean of values (P, C) per target index (P,) int64 in [0, num) -> (num, C).

    The differentiable twin of ``runtime.voxelize.scatter_mean``; a test holds them equal.
    """
    # scatter_add exports to ScatterElements(add), which onnxruntime runs correctly with
    # repeated indices; index_add's ScatterND(add) races there (train/rows.py)
    c = values.shape[1]
    idx = index.unsqueeze(1).expand(-1, c)
    total = values.new_zeros((num, c)).scatter_add(0, idx, values)
    ones = values.new_ones((values.shape[0], 1))
    count = values.new_zeros((num, 1)).scatter_add(0, index.unsqueeze(1), ones)
    return total / count.clamp(min=1.0)


def _pad(x: torch.Tensor) -> torch.Tensor:
    """Append the zero row that missing-neighbour indices point at: (V, C) -> (V+1, C)."""
    return torch.cat([x, x.new_zeros((1, x.shape[1]))], dim=0)


class GatherConv(nn.Module):
    """A sparse convolution over a fixed index map with ``taps`` kernel taps.

    forward(x (V_in, Cin), index (V_out, taps) int64 into x, V_in = missing) -> (V_out, Cout)
    """

    def __init__(self, cin: int, cout: int, taps: int) -> None:
        super().__init__()
        self.taps = taps
        self.weight = nn.Parameter(torch.empty(taps * cin, cout))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        with torch.no_grad():
            self.weight.mul_(1.0 / math.sqrt(taps))

    def forward(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        # index_select (not x[index]): its backward is index_add, several times faster on CPU
        g = torch.index_select(_pad(x), 0, index.reshape(-1))  # (V_out * taps, Cin)
        return g.reshape(index.shape[0], -1) @ self.weight  # (V_out, Cout)


class UpConv(nn.Module):
    """Transposed stride-2 convolution: each fine voxel takes its parent's feature through the
    weight of its child slot.

    forward(x (V_coarse, Cin), up_index (V_fine,) = parent * 8 + slot) -> (V_fine, Cout)
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.cout = cout
        self.weight = nn.Parameter(torch.empty(cin, 8 * cout))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))

    def forward(self, x: torch.Tensor, up_index: torch.Tensor) -> torch.Tensor:
        y = (x @ self.weight).reshape(-1, self.cout)  # (V_coarse * 8, Cout)
        return y[up_index]


class NormAct(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(c)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(x))


class SubmBlock(nn.Module):
    """Submanifold 3x3x3 convolutions (one or two) with a residual connection. An input wider
    than the output is first reduced by a 1x1 (linear) layer, which is cheaper than 27 taps."""

    def __init__(self, cin: int, cout: int, convs: int = 2) -> None:
        super().__init__()
        self.reduce = (nn.Sequential(nn.Linear(cin, cout, bias=False), NormAct(cout))
                       if cin != cout else None)
        self.convs = nn.ModuleList([GatherConv(cout, cout, 27) for _ in range(convs)])
        self.norms = nn.ModuleList([nn.BatchNorm1d(cout) for _ in range(convs)])

    def forward(self, x: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        if self.reduce is not None:
            x = self.reduce(x)
        y = x
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            y = norm(conv(y, nbr))
            if i < len(self.convs) - 1:
                y = torch.relu(y)
        return torch.relu(y + x)


class SparseUNet(nn.Module):
    """forward(voxel_features (V0, Cin), neighbours [L x (V_l, 27)], down [(L-1) x (V_{l+1}, 8)],
    up_index [(L-1) x (V_l,)]) -> (V0, C0) features at the finest level."""

    def __init__(self, cfg: ModelConfig, cin: int) -> None:
        super().__init__()
        ch = cfg.unet_channels
        self.levels = len(ch)
        self.stem = nn.Sequential(nn.Linear(cin, ch[0]), nn.BatchNorm1d(ch[0]), nn.ReLU())
        # level 0 (the most voxels) gets one convolution per block, coarser levels two
        self.enc = nn.ModuleList([SubmBlock(ch[0], ch[0], convs=1)])
        self.down = nn.ModuleList()
        self.down_na = nn.ModuleList()
        for l in range(1, self.levels):
            self.down.append(GatherConv(ch[l - 1], ch[l], 8))
            self.down_na.append(NormAct(ch[l]))
            self.enc.append(SubmBlock(ch[l], ch[l]))
        self.up = nn.ModuleList()
        self.up_na = nn.ModuleList()
        self.dec = nn.ModuleList()
        for l in range(self.levels - 2, -1, -1):
            self.up.append(UpConv(ch[l + 1], ch[l]))
            self.up_na.append(NormAct(ch[l]))
            self.dec.append(SubmBlock(2 * ch[l], ch[l], convs=1 if l == 0 else 2))

    def forward(
        self,
        x: torch.Tensor,
        neighbours: list[torch.Tensor],
        down: list[torch.Tensor],
        up_index: list[torch.Tensor],
    ) -> torch.Tensor:
        x = self.stem(x)
        skips = []
        for l in range(self.levels):
            if l > 0:
                x = self.down_na[l - 1](self.down[l - 1](x, down[l - 1]))  # (V_l, C_l)
            x = self.enc[l](x, neighbours[l])
            skips.append(x)
        for k, l in enumerate(range(self.levels - 2, -1, -1)):
            u = self.up_na[k](self.up[k](x, up_index[l]))  # (V_l, C_l)
            x = self.dec[k](torch.cat([u, skips[l]], dim=1), neighbours[l])
        return x
