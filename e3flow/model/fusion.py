"""Image-point fusion on the type-0 channels: the Feature Enhancement Module (FEM) and its ablations.

``fem``:  f0 <- Proj(g * Attn(f0, tokens) + (1 - g) * f0), g = sigmoid(W [attn; f0]) (the paper's Eq. for
          f_fused); ``cat``: f0 <- Proj([f0; pooled image]); ``none``: point cloud only. In every mode the
          type >= 1 channels pass through untouched (the very same tensor values), so equivariance is kept.

:class:`WristVectors` is the image's way into the type-1 channels (NetworkConfig.wrist_vectors).
"""

from __future__ import annotations

import torch
from torch import nn

from e3flow.model.irreps import num_coefficients

FUSION_MODES = ("fem", "cat", "none")


class Fusion(nn.Module):
    def __init__(self, mode: str, channels: int, image_dim: int, heads: int = 4):
        super().__init__()
        if mode not in FUSION_MODES:
            raise ValueError(f"fusion mode must be one of {FUSION_MODES}, got {mode!r}")
        self.mode = mode
        if mode == "fem":
            self.attn = nn.MultiheadAttention(channels, heads, kdim=image_dim, vdim=image_dim, batch_first=True)
            self.gate = nn.Linear(2 * channels, channels)
            self.proj = nn.Linear(channels, channels)
        elif mode == "cat":
            self.proj = nn.Linear(channels + image_dim, channels)

    @property
    def uses_image(self) -> bool:
        return self.mode != "none"

    def forward(self, x: torch.Tensor, tokens: torch.Tensor | None, pooled: torch.Tensor | None) -> torch.Tensor:
        """x (B, n, C) irreps point features; tokens (B, L, image_dim); pooled (B, image_dim) -> (B, n, C)."""
        if self.mode == "none":
            return x
        f0 = x[:, 0]
        if self.mode == "fem":
            a = self.attn(f0.unsqueeze(1), tokens, tokens, need_weights=False)[0].squeeze(1)
            g = torch.sigmoid(self.gate(torch.cat([a, f0], dim=-1)))
            f0 = self.proj(g * a + (1 - g) * f0)
        else:
            f0 = self.proj(torch.cat([f0, pooled], dim=-1))
        return torch.cat([f0.unsqueeze(1), x[:, 1:]], dim=1)


class WristVectors(nn.Module):
    """K l=1 vectors the wrist image places in the gripper's frame: v_k = R_eef c_k, c (B, 3, K) = Linear(pooled).

    The wrist camera turns with the gripper, so a rotation of the whole scene leaves its image (and c) unchanged
    while R_eef's columns turn with it: each v_k is an exact l=1 feature. The FEM gate reaches the type-0 channels
    only, through which the image can say little about where things are; these vectors let it say, e.g., "the
    block is 8 mm along the fingers' x axis". This project's addition (NetworkConfig.wrist_vectors).
    """

    def __init__(self, lmax: int, image_dim: int, k: int):
        super().__init__()
        self.lmax, self.k = lmax, k
        self.coefficients = nn.Linear(image_dim, 3 * k)
        # zero: the untrained network is the one without the vectors (random ones put random offsets into every
        # chunk: held-out error 39.4 against 36.4 mm at 940 steps); the weights still get gradients
        nn.init.zeros_(self.coefficients.weight)
        nn.init.zeros_(self.coefficients.bias)

    def forward(self, pooled: torch.Tensor, eef_rot: torch.Tensor) -> torch.Tensor:
        """pooled (B, image_dim), eef_rot (B, 3, 3) -> (B, n, K): the vectors in the l=1 rows, zero elsewhere."""
        out = pooled.new_zeros(pooled.shape[0], num_coefficients(self.lmax), self.k)
        out[:, 1:4] = eef_rot @ self.coefficients(pooled).unflatten(-1, (3, self.k))
        return out
