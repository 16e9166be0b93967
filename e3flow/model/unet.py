"""Spherical Denoising Temporal U-Net (SDTU): a 1D U-Net over the action sequence, equivariant per degree.

Shapes: sequences are (B, T, (lmax+1)^2, C), channels last. Temporal convolutions have one weight per degree
(independent of m, Schur's lemma), conditioning is EFiLM, nonlinearities are exact gates (irreps.py) whose
invariant mixing carries l >= 1 information into l = 0, so the gripper output sees the trajectory's geometry.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from e3flow.model.irreps import (
    DegreeLinear,
    EquivariantLayerNorm,
    GateActivation,
    degree_slice,
    spread_orders,
    sum_orders,
)


class DegreeConv1d(nn.Module):
    """Temporal convolution, weight (lmax+1, k * C_in, C_out) shared by all m of a degree; bias on l=0 only.

    Implemented as unfold + one matmul per degree (all m and time steps in one GEMM).
    """

    def __init__(self, lmax: int, c_in: int, c_out: int, kernel: int, stride: int = 1):
        super().__init__()
        assert kernel % 2 == 1, "odd kernels keep the sequence centred"
        self.lmax, self.kernel, self.stride = lmax, kernel, stride
        self.weight = nn.Parameter(torch.randn(lmax + 1, kernel * c_in, c_out) / math.sqrt(kernel * c_in))
        self.bias = nn.Parameter(torch.zeros(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, T, n, C_in) -> (B, ceil(T / stride), n, C_out); zero padding in time."""
        p = self.kernel // 2
        x = nn.functional.pad(x, (0, 0, 0, 0, p, p))
        win = x.unfold(1, self.kernel, self.stride)  # (B, T', n, C_in, k)
        win = win.transpose(-1, -2).flatten(-2)  # (B, T', n, k * C_in)
        out = [win[:, :, degree_slice(l)] @ self.weight[l] for l in range(self.lmax + 1)]
        out[0] = out[0] + self.bias
        return torch.cat(out, dim=2)


class EFiLM(nn.Module):
    """Equivariant FiLM from a global irreps condition and the invariant time embedding.

    l = 0: gamma * h + beta (keeps the sign of h). l >= 1: (gamma_l . h_l) h_l / |h_l| + beta_l, the paper's
    formula, with gamma_l, beta_l produced from the condition by an equivariant per-degree linear map. The time
    is invariant, so it only adds to gamma_0, beta_0. The condition's part depends on the observation alone and
    is computed once per action chunk (:meth:`modulation`), the time's part at every step.
    """

    def __init__(self, lmax: int, c_cond: int, time_dim: int, channels: int, eps: float = 1e-6):
        super().__init__()
        self.lmax, self.channels, self.eps = lmax, channels, eps
        self.linear = DegreeLinear(lmax, c_cond, 2 * channels)
        self.time_linear = nn.Linear(time_dim, 2 * channels)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """cond (B, n, C_cond) -> the observation's part of (gamma, beta), (B, n, 2C)."""
        return self.linear(cond)

    def forward(self, h: torch.Tensor, modulation: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """h (B, T, n, C), modulation (B, n, 2C) from :meth:`modulation`, time (B, time_dim) -> (B, T, n, C)."""
        gamma, beta = modulation.unsqueeze(1).chunk(2, dim=-1)
        g0, b0 = (modulation[:, :1] + self.time_linear(time).unsqueeze(1)).unsqueeze(1).chunk(2, dim=-1)
        n_hi = h.shape[2] - 1
        h0, h_hi = h.split([1, n_hi], dim=2)
        dot = sum_orders(gamma[:, :, 1:] * h_hi, self.lmax)
        norm = torch.sqrt(sum_orders(h_hi * h_hi, self.lmax) + self.eps)
        return torch.cat([g0 * h0 + b0, spread_orders(dot / norm, self.lmax) * h_hi + beta[:, :, 1:]], dim=2)


class SequenceNorm(nn.Module):
    """Equivariant GroupNorm of a sequence (B, T, n, C): statistics over the time axis and the channels of a group,
    per sample, as Diffusion Policy's GroupNorm over (channels / groups, T).

    l = 0: mean and variance over T and the group's channels. l >= 1: each degree divided by its RMS over T, m and
    the group's channels. The statistics are invariants (l=0 values and norms of whole l-blocks), the scales per
    channel and degree, so the norm commutes with rotations exactly; unlike EquivariantLayerNorm (each time step by
    its own RMS) it keeps how a trajectory's magnitude changes along the chunk. Same parameters as
    EquivariantLayerNorm (``scale`` (lmax+1, C), ``bias`` (C)).
    """

    def __init__(self, lmax: int, channels: int, groups: int = 8, eps: float = 1e-6):
        super().__init__()
        self.lmax, self.eps = lmax, eps
        self.groups = groups if channels % groups == 0 else 1
        self.scale = nn.Parameter(torch.ones(lmax + 1, channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("orders", torch.tensor([2.0 * l + 1 for l in range(1, lmax + 1)]).unsqueeze(-1),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, T, n, C) -> same shape."""
        B, T, n, C = x.shape
        G = self.groups
        x0, hi = x.split([1, n - 1], dim=2)
        g0 = x0.reshape(B, T, G, C // G)
        mean = g0.mean(dim=(1, 3), keepdim=True)
        var = (g0 - mean).square().mean(dim=(1, 3), keepdim=True)
        x0 = ((g0 - mean) * torch.rsqrt(var + self.eps)).reshape(B, T, 1, C) * self.scale[0] + self.bias
        sq = sum_orders(hi * hi, self.lmax) / self.orders.to(x.dtype)  # (B, T, lmax, C): per-m mean square
        mean_sq = sq.reshape(B, T, self.lmax, G, C // G).mean(dim=(1, 4), keepdim=True)  # (B, 1, lmax, G, 1)
        factor = torch.rsqrt(mean_sq + self.eps).expand(B, 1, self.lmax, G, C // G).reshape(B, 1, self.lmax, C)
        return torch.cat([x0, hi * spread_orders(factor * self.scale[1:], self.lmax)], dim=2)


#: the U-Net's norms: "step" normalises each time step by itself (EquivariantLayerNorm), "sequence" over the time
#: axis and channel groups (SequenceNorm)
UNET_NORMS = ("step", "sequence")


def make_norm(kind: str, lmax: int, channels: int) -> nn.Module:
    if kind not in UNET_NORMS:
        raise ValueError(f"U-Net norm must be one of {list(UNET_NORMS)}, got {kind!r}")
    return EquivariantLayerNorm(lmax, channels) if kind == "step" else SequenceNorm(lmax, channels)


class ConvBlock(nn.Module):
    """DegreeConv1d -> norm (make_norm) -> GateActivation (Diffusion Policy's Conv1d-GroupNorm-Mish)."""

    def __init__(self, lmax: int, c_in: int, c_out: int, kernel: int, norm: str = "step"):
        super().__init__()
        self.conv = DegreeConv1d(lmax, c_in, c_out, kernel)
        self.norm = make_norm(norm, lmax, c_out)
        self.act = GateActivation(lmax, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class ResidualBlock(nn.Module):
    """ConvBlock -> EFiLM(cond) -> ConvBlock, plus a 1x1 per-degree projection of the input."""

    def __init__(self, lmax: int, c_in: int, c_out: int, c_cond: int, time_dim: int, kernel: int, norm: str = "step"):
        super().__init__()
        self.block1 = ConvBlock(lmax, c_in, c_out, kernel, norm)
        self.film = EFiLM(lmax, c_cond, time_dim, c_out)
        self.block2 = ConvBlock(lmax, c_out, c_out, kernel, norm)
        self.skip = DegreeLinear(lmax, c_in, c_out) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, modulation: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        return self.block2(self.film(self.block1(x), modulation, time)) + self.skip(x)


class TimeEmbedding(nn.Module):
    """Continuous times t in [0, 1], (B, n_times) -> invariant features (B, dim); sinusoidal + MLP.

    Diffusion steps k enter as t = k / num_train_timesteps; MeanFlow-style methods pass two times (r, t).
    """

    def __init__(self, dim: int, n_times: int = 1, frequencies: int = 32):
        super().__init__()
        self.register_buffer("freqs", torch.exp(torch.linspace(0, math.log(1000.0), frequencies)), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(2 * frequencies * n_times, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.n_times = n_times

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        if t.dim() == 1:
            t = t.unsqueeze(-1)
        if t.shape[-1] != self.n_times:
            raise ValueError(f"expected {self.n_times} time value(s) per sample, got shape {tuple(t.shape)}")
        arg = t.unsqueeze(-1) * self.freqs  # (B, n_times, F)
        return self.mlp(torch.cat([arg.sin(), arg.cos()], dim=-1).flatten(1))


class SphericalTemporalUNet(nn.Module):
    """Noisy action sequence (B, T, n, C_act), times (B, n_times), condition (B, n, C_cond) -> (B, T, n, C_act).

    Down path: one level per entry of ``down_dims`` (two residual blocks each, stride-2 convolution after all
    but the last), two mid blocks, up path with skip connections (nearest upsampling + convolution), as in
    Diffusion Policy's ConditionalUnet1D. T must be divisible by 2 ** (len(down_dims) - 1). ``norm`` is every
    conv block's norm (UNET_NORMS): "step" (today's default) or "sequence" (statistics over time and channels).
    """

    def __init__(self, lmax: int, action_channels: int, cond_channels: int, down_dims=(200, 400, 800),
                 kernel: int = 5, time_dim: int = 128, n_times: int = 1, norm: str = "step"):
        super().__init__()
        self.lmax = lmax
        make_norm(norm, lmax, 1)  # refuses an unknown name before any block is built
        self.time = TimeEmbedding(time_dim, n_times)
        c_cond, td = cond_channels, time_dim
        dims = [action_channels, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                ResidualBlock(lmax, ci, co, c_cond, td, kernel, norm),
                ResidualBlock(lmax, co, co, c_cond, td, kernel, norm),
                nn.Identity() if last else DegreeConv1d(lmax, co, co, 3, stride=2),
            ]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([ResidualBlock(lmax, mid, mid, c_cond, td, kernel, norm) for _ in range(2)])
        self.up = nn.ModuleList()
        for ci, co in reversed(pairs[1:]):  # every up level doubles T back; the first skip is not reused
            self.up.append(nn.ModuleList([
                ResidualBlock(lmax, 2 * co, ci, c_cond, td, kernel, norm),
                ResidualBlock(lmax, ci, ci, c_cond, td, kernel, norm),
                DegreeConv1d(lmax, ci, ci, 3),
            ]))
        self.final = nn.Sequential(ConvBlock(lmax, down_dims[0], down_dims[0], kernel, norm),
                                   DegreeLinear(lmax, down_dims[0], action_channels))

    def _residual_blocks(self) -> list[ResidualBlock]:
        """Every residual block, in the order forward() calls them."""
        blocks = [b for level in self.down for b in level[:2]] + list(self.mid)
        return blocks + [b for level in self.up for b in level[:2]]

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """The observation's FiLM modulation of every block, computed once per chunk. cond (B, n, C_cond)."""
        return [block.film.modulation(cond) for block in self._residual_blocks()]

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                prepared: list[torch.Tensor] | None = None) -> torch.Tensor:
        """x (B, T, n, C_act), t (B, n_times), and either cond (B, n, C_cond) or ``prepare(cond)``."""
        factor = 2 ** (len(self.down) - 1)
        if x.shape[1] % factor:
            raise ValueError(f"sequence length {x.shape[1]} must be divisible by {factor} for this U-Net")
        mods = iter(prepared if prepared is not None else self.prepare(cond))
        emb = self.time(t)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, next(mods), emb), next(mods), emb)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, next(mods), emb)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=-1)
            x = res2(res1(x, next(mods), emb), next(mods), emb)
            x = upsample(x.repeat_interleave(2, dim=1))
        return self.final(x)
