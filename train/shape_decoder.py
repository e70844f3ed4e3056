"""The reconstruction branch (paper Sec. 3.3, "As a bonus"): a pretrained mesh decoder and the
head that predicts its shape code from the proposal feature.

The paper decodes with TMNet pretrained on ShapeNet; ShapeNet cannot be had here, so the
decoder is an implicit occupancy network trained auto-decoder style (DeepSDF) on the project's
own shape library (the procedural families of ``synth/shapes.py``, all nine classes):

    occupancy logit = ShapeDecoder(code (B, D), points (B | 1, N, 3) in the unit box frame)

The unit box frame (``runtime.meshing``) is the object's own frame (x forward, y left, z up)
with the box centre at the origin and every axis divided by the box's size along it, so the
object's tight box is [-0.5, 0.5]^3: pose and size come from the detector's box, the code only
carries shape. The runtime meshes the logits with marching cubes (``runtime.meshing``).

    ShapeCodeHead   proposal feature (K, C) -> shape code (K, D)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as Fn
from torch import nn

from train.config import ModelConfig


def fourier_features(points: torch.Tensor, frequencies: int) -> torch.Tensor:
    """points (..., 3) -> (..., 3 + 6 * frequencies): xyz, then sin and cos of 2^k pi xyz."""
    scales = (2.0 ** torch.arange(frequencies, dtype=points.dtype, device=points.device)) * math.pi
    arg = points.unsqueeze(-1) * scales  # (..., 3, L)
    arg = arg.flatten(-2)  # (..., 3L)
    return torch.cat([points, torch.sin(arg), torch.cos(arg)], dim=-1)


class ShapeDecoder(nn.Module):
    """Occupancy of a point given a shape code.

    forward(code (B, D) float32, points (B, N, 3) or (1, N, 3) float32 unit box frame)
    -> logits (B, N) float32, > 0 inside the object.

    The code enters through the first layer and again halfway (a DeepSDF-style skip); the
    first layer is split into a per-shape and a per-point projection, summed with broadcasting,
    so a grid of points shared by many codes is encoded once.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, h = cfg.shape_code_dim, cfg.shape_hidden
        self.frequencies = cfg.shape_frequencies
        pe = 3 + 6 * cfg.shape_frequencies
        self.code_in = nn.Linear(d, h)
        self.point_in = nn.Linear(pe, h, bias=False)
        self.code_mid = nn.Linear(d, h)
        self.layers = nn.ModuleList(nn.Linear(h, h) for _ in range(cfg.shape_layers))
        self.out = nn.Linear(h, 1)

    def forward(self, code: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        pe = fourier_features(points, self.frequencies)  # (B|1, N, PE)
        x = Fn.relu(self.code_in(code).unsqueeze(1) + self.point_in(pe))  # (B, N, H)
        half = len(self.layers) // 2
        for i, layer in enumerate(self.layers):
            if i == half:
                x = x + self.code_mid(code).unsqueeze(1)
            x = Fn.relu(layer(x)) + x
        return self.out(x).squeeze(-1)  # (B, N)


class ShapeCodeHead(nn.Module):
    """forward(proposal features (K, C)) -> shape codes (K, D) of :class:`ShapeDecoder`."""

    def __init__(self, cfg: ModelConfig, channels: int = 128) -> None:
        super().__init__()
        h = cfg.shape_hidden
        self.net = nn.Sequential(
            nn.Linear(channels, h), nn.ReLU(inplace=True),
            nn.Linear(h, h), nn.ReLU(inplace=True),
            nn.Linear(h, cfg.shape_code_dim),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)
