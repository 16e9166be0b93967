"""Diffusion Policy's 1-D temporal CNN U-Net with FiLM (Chi et al., ConditionalUnet1D), written for this project.

    unet = ConditionalUnet1D(action_dim=10, cond_dim=278, down_dims=(256, 512, 1024))
    prepared = unet.prepare(cond)              # cond (B, C_cond): once per action chunk
    y = unet(x, t, prepared=prepared)          # x (B, T, Da), t (B, n_times) in [0, 1] -> (B, T, Da)

Not equivariant: actions are plain channels. Blocks are Conv1d-GroupNorm(8)-Mish; every residual block gets a
FiLM scale and bias from [diffusion-step embedding, global condition], as DP's ``cond_predict_scale=True``. The
condition's part of FiLM is computed once per chunk (:meth:`prepare`), the time's part at every step: the same
split as the spherical U-Net, so the policy's sampling loop reuses the observation for every denoising step.
"""

from __future__ import annotations

import math

import torch
from torch import nn

#: times t in [0, 1] enter the sinusoidal embedding as t * TIME_SCALE: DDPM/DDIM's t = k / 100 becomes the integer
#: diffusion step k that DP embeds, and flow times cover the same range of phases
TIME_SCALE = 100.0


class SinusoidalEmbedding(nn.Module):
    """(B,) scalars -> (B, dim) [sin, cos] at geometric frequencies 1 .. 1/10000 (DP's SinusoidalPosEmb)."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1)),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        arg = x.unsqueeze(-1) * self.freqs
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish on (B, C, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int = 8):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(groups if c_out % groups == 0 else 1, c_out), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Conv1dBlock -> scale * h + bias (FiLM from the condition and time) -> Conv1dBlock, plus a 1x1 skip."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, time_dim: int, kernel: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel)
        self.block2 = Conv1dBlock(c_out, c_out, kernel)
        # DP: Mish -> Linear(cond) on concat(time, obs); a linear map of a concatenation is a sum of two linear
        # maps, so the observation's term is computed once per chunk and the time's term per step (Mish is
        # element-wise and applied to each part before the split, which is exactly DP's map)
        self.cond_linear = nn.Linear(cond_dim, 2 * c_out)
        self.time_linear = nn.Linear(time_dim, 2 * c_out, bias=False)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """cond (B, C_cond) -> the observation's part of (scale, bias), (B, 2 C_out)."""
        return self.cond_linear(nn.functional.mish(cond))

    def forward(self, x: torch.Tensor, modulation: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, T), modulation (B, 2 C_out), time (B, time_dim) -> (B, C_out, T)."""
        scale, bias = (modulation + self.time_linear(nn.functional.mish(time))).unsqueeze(-1).chunk(2, dim=1)
        return self.block2(scale * self.block1(x) + bias) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noisy actions (B, T, Da), times (B, n_times), global condition (B, C_cond) -> (B, T, Da).

    One level per entry of ``down_dims`` (two FiLM residual blocks, a stride-2 conv after all but the last), two
    mid blocks, the up path with skip connections and transposed-conv upsampling, a final Conv1dBlock and 1x1
    conv: DP's ConditionalUnet1D. T must be divisible by 2 ** (len(down_dims) - 1).
    """

    def __init__(self, action_dim: int, cond_dim: int, down_dims=(256, 512, 1024), kernel: int = 5,
                 time_dim: int = 128, n_times: int = 1):
        super().__init__()
        self.n_times = n_times
        # DP: SinusoidalPosEmb(dsed) -> Linear(dsed, 4 dsed) -> Mish -> Linear(4 dsed, dsed); several times
        # (MeanFlow's (r, t)) are embedded side by side
        self.time = nn.Sequential(nn.Linear(time_dim * n_times, 4 * time_dim), nn.Mish(),
                                  nn.Linear(4 * time_dim, time_dim))
        self.sinusoid = SinusoidalEmbedding(time_dim)
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                FiLMResidualBlock(ci, co, cond_dim, time_dim, kernel),
                FiLMResidualBlock(co, co, cond_dim, time_dim, kernel),
                nn.Identity() if last else nn.Conv1d(co, co, 3, 2, 1),
            ]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, cond_dim, time_dim, kernel) for _ in range(2)])
        self.up = nn.ModuleList()
        for ci, co in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                FiLMResidualBlock(2 * co, ci, cond_dim, time_dim, kernel),
                FiLMResidualBlock(ci, ci, cond_dim, time_dim, kernel),
                nn.ConvTranspose1d(ci, ci, 4, 2, 1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel), nn.Conv1d(down_dims[0], action_dim, 1))
        self.factor = 2 ** (len(down_dims) - 1)

    def _residual_blocks(self) -> list[FiLMResidualBlock]:
        """Every residual block, in the order forward() calls them."""
        blocks = [b for level in self.down for b in level[:2]] + list(self.mid)
        return blocks + [b for level in self.up for b in level[:2]]

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """cond (B, C_cond) -> every block's FiLM term of the observation (computed once per chunk)."""
        return [block.modulation(cond) for block in self._residual_blocks()]

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                prepared: list[torch.Tensor] | None = None) -> torch.Tensor:
        """x (B, T, Da), t (B, n_times) in [0, 1], and either cond (B, C_cond) or ``prepare(cond)`` -> (B, T, Da)."""
        if x.shape[1] % self.factor:
            raise ValueError(f"sequence length {x.shape[1]} must be divisible by {self.factor} for this U-Net")
        if t.dim() == 1:
            t = t.unsqueeze(-1)
        if t.shape[-1] != self.n_times:
            raise ValueError(f"expected {self.n_times} time value(s) per sample, got shape {tuple(t.shape)}")
        emb = self.time(self.sinusoid(t * TIME_SCALE).flatten(1))
        mods = iter(prepared if prepared is not None else self.prepare(cond))
        h, skips = x.transpose(1, 2), []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, next(mods), emb), next(mods), emb)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, next(mods), emb)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, next(mods), emb), next(mods), emb))
        return self.final(h).transpose(1, 2)
