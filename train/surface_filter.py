"""Surface filter (paper Sec. 3.2): three standalone convolutions lift the image to a feature
space independent of the depth backbone; the mean and variance of those features over views
feed EdgeConv layers over a KNN graph (indices from the glue) and an MLP that scores how
likely a point lies on a surface. Point features are weighted by that score, softly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from train.config import ModelConfig


class SurfaceImageConvs(nn.Module):
    """Three convolutions, image (F, 3, H, W) in [0, 1] -> (F, Cs, H/4, W/4)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        cs = cfg.surface_channels
        self.net = nn.Sequential(
            nn.Conv2d(3, cs, 5, 2, 2), nn.ReLU(inplace=True),
            nn.Conv2d(cs, cs, 3, 2, 1), nn.ReLU(inplace=True),
            nn.Conv2d(cs, cs, 3, 1, 1),
        )

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image * 2.0 - 1.0)


class EdgeConv(nn.Module):
    """EdgeConv: ``max_j h([x_i, x_j - x_i, p_j - p_i])`` over each point's K neighbours.

    forward(x (P, C), pos (P, 3), knn (P, K) int64) -> (P, Cout)
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * cin + 3, cout), nn.ReLU(inplace=True),
                                 nn.Linear(cout, cout))
        self.norm = nn.BatchNorm1d(cout)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        p, k = knn.shape
        flat = knn.reshape(-1)
        xj = torch.index_select(x, 0, flat).reshape(p, k, -1)  # (P, K, C)
        xi = x.unsqueeze(1).expand(-1, k, -1)  # (P, K, C)
        dp = torch.index_select(pos, 0, flat).reshape(p, k, 3) - pos.unsqueeze(1)  # (P, K, 3)
        h = self.mlp(torch.cat([xi, xj - xi, dp], dim=2))  # (P, K, Cout)
        return Fn.relu(self.norm(h.max(dim=1).values))


class SurfaceFilter(nn.Module):
    """forward(stats (P, 2*Cs), pos (P, 3), knn (P, K)) -> surface logit (P,)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        cin = 2 * cfg.surface_channels + 1  # mean, variance, and the fraction of views seen
        layers = []
        for cout in cfg.edge_channels:
            layers.append(EdgeConv(cin, cout))
            cin = cout
        self.edges = nn.ModuleList(layers)
        self.head = nn.Sequential(nn.Linear(cin, 32), nn.ReLU(inplace=True), nn.Linear(32, 1))

    def forward(self, stats: torch.Tensor, pos: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        x = stats
        for layer in self.edges:
            x = layer(x, pos, knn)
        return self.head(x).squeeze(1)


def focal_loss(logits: torch.Tensor, positive: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """The paper's Eq. 3, binary focal loss ``-(1 - p_t)^gamma log p_t``, mean over points.

    logits: (P,) surface logits; positive: (P,) bool, the point lies within tau of the surface.
    """
    target = positive.to(logits.dtype)
    logp = -Fn.binary_cross_entropy_with_logits(logits, target, reduction="none")  # log p_t
    pt = logp.exp()
    return (-((1 - pt) ** gamma) * logp).mean()
