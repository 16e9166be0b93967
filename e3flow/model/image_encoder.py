"""ResNet-18 with GroupNorm for the 84x84 eye-in-hand image (no torchvision: it does not import beside CPU torch)."""

from __future__ import annotations

import torch
from torch import nn


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels // 4) or 1, channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _norm(c_out)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class ResNet18(nn.Module):
    """Image (B, 3, H, W) in [-1, 1] -> spatial tokens (B, (H/32)*(W/32), dim) and a pooled vector (B, dim).

    ``width`` is the first stage's channel count (64 in the standard ResNet-18); stages double it. ``heads=False``
    builds the trunk alone, for :meth:`features` (DP's encoder pools it with a spatial softmax, model/baselines.py).
    """

    def __init__(self, dim: int = 128, width: int = 64, heads: bool = True):
        super().__init__()
        widths = [width, 2 * width, 4 * width, 8 * width]
        self.stem = nn.Sequential(nn.Conv2d(3, width, 7, 2, 3, bias=False), _norm(width), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        blocks, c_in = [], width
        for i, c in enumerate(widths):
            blocks += [BasicBlock(c_in, c, 1 if i == 0 else 2), BasicBlock(c, c, 1)]
            c_in = c
        self.blocks = nn.Sequential(*blocks)
        if heads:
            self.tokens = nn.Linear(widths[-1], dim)
            self.pooled = nn.Linear(widths[-1], dim)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """Image (B, 3, H, W) -> the last stage's map (B, 8 * width, ceil(H/32), ceil(W/32)): 3x3 for 84x84 or 76x76."""
        return self.blocks(self.stem(image))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features(image).flatten(2).transpose(1, 2)
        return self.tokens(f), self.pooled(f.mean(1))
