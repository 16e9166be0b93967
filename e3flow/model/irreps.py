"""Irreps features of degree 0..lmax in e3nn's real basis, and the exactly equivariant layers built on them.

A feature tensor has shape ``(..., (lmax+1)^2, C)``: C channels, each a list of real spherical-harmonic
coefficients laid out l-major, ``[l=0 | l=1 (3) | l=2 (5)]`` for lmax 2, m = -l..l inside each block. This is
e3nn's basis: the l=1 block is (x, y, z), so it rotates by R itself, and block l rotates by
``o3.Irrep(l, (-1)**l).D_from_matrix(R)``. Channels come last so every layer is a plain matmul.

Every layer here commutes with rotations exactly (to float round-off): linear maps act per degree with weights
that do not depend on m (Schur's lemma), nonlinearities only ever multiply l>0 blocks by invariant scalars.
"""

from __future__ import annotations

import math

import torch
from e3nn import o3
from torch import nn


def num_coefficients(lmax: int) -> int:
    return (lmax + 1) ** 2


def degree_slice(l: int) -> slice:
    """Coefficients of degree l in the l-major layout."""
    return slice(l * l, (l + 1) * (l + 1))


def edge_frame_rotation(vec: torch.Tensor) -> torch.Tensor:
    """A rotation matrix (..., 3, 3) that takes the +y axis onto the direction of each nonzero ``vec`` (..., 3).

    The roll about the edge is arbitrary (a fixed helper axis); layers applied in the edge frame commute with
    rolls about y, so results do not depend on it.
    """
    u = vec / vec.norm(dim=-1, keepdim=True)
    ex = torch.zeros_like(u)
    ex[..., 0] = 1.0
    ez = torch.zeros_like(u)
    ez[..., 2] = 1.0
    helper = torch.where(u[..., :1].abs() < 0.9, ex, ez)
    x = helper - (helper * u).sum(-1, keepdim=True) * u
    x = x / x.norm(dim=-1, keepdim=True)
    z = torch.linalg.cross(x, u)
    return torch.stack([x, u, z], dim=-1)


_CG_CACHE: dict = {}


def _cached(key, build):
    """A constant built once per key. Built outside inference mode: a constant first made during
    predict_action (torch.inference_mode) could not be saved for backward in a later training step."""
    if key not in _CG_CACHE:
        with torch.inference_mode(False):
            _CG_CACHE[key] = build()
    return _CG_CACHE[key]


def _symmetric_traceless_basis(dtype, device) -> torch.Tensor:
    """e3nn's (1 x 1 -> 2) Clebsch-Gordan tensor as an isometry (9, 5): (R x R) Q = Q D2(R)."""
    def build():
        q = o3.wigner_3j(1, 1, 2, dtype=torch.float64).reshape(9, 5)
        return (q / q[:, 0].norm()).to(dtype=dtype, device=device)

    return _cached((dtype, device), build)


def _wigner_map(lmax: int, dtype, device) -> torch.Tensor:
    """Constant (1 + 9 + 81, n*n) matrix taking [1, R, R x R] (flattened) to the block-diagonal Wigner-D."""
    def build():
        n = num_coefficients(lmax)
        m = torch.zeros(1 + 9 + 81, n, n, dtype=torch.float64)
        m[0, 0, 0] = 1.0
        if lmax >= 1:
            m[1:10, 1:4, 1:4] = torch.eye(9, dtype=torch.float64).reshape(9, 3, 3)  # D_1 = R
        if lmax >= 2:
            # D_2[i, j] = sum Q[a, c, i] R[a, b] R[c, d] Q[b, d, j], Q the 1 x 1 -> 2 Clebsch-Gordan isometry
            q = _symmetric_traceless_basis(torch.float64, "cpu").reshape(3, 3, 5)
            m[10:, 4:9, 4:9] = torch.einsum("aci,bdj->abcdij", q, q).reshape(81, 5, 5)
        return m.reshape(91, n * n).to(dtype=dtype, device=device)

    return _cached(("map", lmax, dtype, device), build)


def wigner_matrix(R: torch.Tensor, lmax: int) -> torch.Tensor:
    """Block-diagonal Wigner-D (..., n, n), n = (lmax+1)^2, of rotations R (..., 3, 3): exactly e3nn's matrices.

    Closed form, no matrix exponentials: D_1 = R in e3nn's basis and D_2 = Q^T (R x R) Q with Q the
    Clebsch-Gordan isometry, both read off [1, R, R x R] by one small matmul. A full matrix (zeros included)
    makes every rotation of features a single batched matmul, 2.5-4x faster on CPU than one per degree.
    """
    if lmax > 2:
        raise NotImplementedError("closed-form Wigner matrices are implemented up to lmax = 2")
    lead = R.shape[:-2]
    flat = R.flatten(-2)
    feats = torch.cat([R.new_ones(*lead, 1), flat, (flat.unsqueeze(-1) * flat.unsqueeze(-2)).flatten(-2)], dim=-1)
    n = num_coefficients(lmax)
    return (feats @ _wigner_map(lmax, R.dtype, R.device)).unflatten(-1, (n, n))


def spherical_harmonics(vec: torch.Tensor, lmax: int) -> torch.Tensor:
    """e3nn's real spherical harmonics of the directions of nonzero vec (..., 3) -> (..., (lmax+1)^2), each degree
    of unit norm. They are the m = 0 columns of the Wigner matrix of any rotation that takes +y onto the direction
    (such as edge_frame_rotation): D(R) Y(e_y) = Y(R e_y), and Y_l(e_y) is the unit vector of (l, m = 0)."""
    return _cached(("harmonics", lmax), lambda: o3.SphericalHarmonics(list(range(lmax + 1)), True, "norm"))(vec)


def degree_indicator(lmax: int, dtype, device) -> torch.Tensor:
    """(n, lmax + 1) 0/1 matrix: row i has its one at the degree of l-major coefficient i."""
    return _cached(("degrees", lmax, dtype, device), lambda: torch.tensor(
        [[float(math.isqrt(i) == l) for l in range(lmax + 1)] for i in range(num_coefficients(lmax))],
        dtype=dtype, device=device))


def m_major_order(lmax: int) -> list[int]:
    """Coefficient indices in order-major layout [m=0 (l=0..lmax) | m=-1, m=+1 (l>=1) | m=-2, m=+2 (l>=2) | ...].

    In an edge frame (edge along +y) the components of order +-m only mix with each other under rolls about the
    edge; grouping them makes each SO(2) block a contiguous slice.
    """
    order = [l * l + l for l in range(lmax + 1)]
    for m in range(1, lmax + 1):
        order += [l * l + l - m for l in range(m, lmax + 1)] + [l * l + l + m for l in range(m, lmax + 1)]
    return order


def degree_of_coefficients(order: list[int]) -> list[int]:
    """Degree l of each coefficient index in ``order``."""
    return [int(math.isqrt(i)) for i in order]


class DegreeLinear(nn.Module):
    """Equivariant linear map: one (C_in, C_out) weight per degree, shared by all m; bias on l=0 only."""

    def __init__(self, lmax: int, c_in: int, c_out: int, bias: bool = True):
        super().__init__()
        self.lmax, self.c_in, self.c_out = lmax, c_in, c_out
        self.weight = nn.Parameter(torch.randn(lmax + 1, c_in, c_out) / math.sqrt(c_in))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., (lmax+1)^2, C_in) -> (..., (lmax+1)^2, C_out)."""
        out = [x[..., degree_slice(l), :] @ self.weight[l] for l in range(self.lmax + 1)]
        if self.bias is not None:
            out[0] = out[0] + self.bias
        return torch.cat(out, dim=-2)


def _order_maps(lmax: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """For the l >= 1 coefficients: indicator (lmax, n-1) of their degree, and their degree - 1 as indices."""
    def build():
        degree = torch.tensor([l for l in range(1, lmax + 1) for _ in range(2 * l + 1)], device=device)
        return degree_indicator(lmax, dtype, device)[1:, 1:].T.contiguous(), degree - 1

    return _cached(("orders", lmax, dtype, device), build)


def sum_orders(x_hi: torch.Tensor, lmax: int) -> torch.Tensor:
    """Sum over m within each degree of the l >= 1 coefficients: (..., n-1, C) -> (..., lmax, C).

    One matmul with a 0/1 matrix instead of a loop over degrees: these layers are bound by per-op overhead.
    """
    return _order_maps(lmax, x_hi.dtype, x_hi.device)[0] @ x_hi


def spread_orders(s: torch.Tensor, lmax: int) -> torch.Tensor:
    """Per-degree values (..., lmax, C) -> the same value on every m of its degree, (..., n-1, C)."""
    return s.index_select(-2, _order_maps(lmax, s.dtype, s.device)[1])


def degree_norms(x: torch.Tensor, lmax: int, eps: float = 1e-12) -> torch.Tensor:
    """Invariants of x (..., (lmax+1)^2, C): [x_0, |x_1|, ..., |x_lmax|] -> (..., (lmax+1) * C).

    A smooth norm sqrt(|x|^2 + eps) keeps gradients finite at zero.
    """
    x0, hi = x.split([1, x.shape[-2] - 1], dim=-2)
    return torch.cat([x0, torch.sqrt(sum_orders(hi * hi, lmax) + eps)], dim=-2).flatten(-2)


class GateActivation(nn.Module):
    """Exactly equivariant nonlinearity that also carries l>=1 information into l=0.

    From the invariants [x_0, |x_1|, |x_2|] (a linear map of them mixes norms of channel combinations, i.e.
    dot products) it makes new scalars, SiLU(s) for l=0, and one sigmoid gate per channel and degree that
    scales the l>=1 blocks. No S2 grid, so no discretisation error.
    """

    def __init__(self, lmax: int, channels: int):
        super().__init__()
        self.lmax, self.channels = lmax, channels
        self.mix = nn.Linear((lmax + 1) * channels, (lmax + 1) * channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., (lmax+1)^2, C) -> same shape."""
        s0, s_hi = self.mix(degree_norms(x, self.lmax)).unflatten(-1, (self.lmax + 1, self.channels)).split(
            [1, self.lmax], dim=-2)
        hi = x.split([1, x.shape[-2] - 1], dim=-2)[1]
        return torch.cat([nn.functional.silu(s0), hi * spread_orders(torch.sigmoid(s_hi), self.lmax)], dim=-2)


class EquivariantLayerNorm(nn.Module):
    """Per-token norm: LayerNorm on l=0; each l>=1 block divided by its RMS over channels and m.

    Scales are per channel and degree (shared by all m), so the norm commutes with rotations.
    """

    def __init__(self, lmax: int, channels: int, eps: float = 1e-6):
        super().__init__()
        self.lmax, self.eps = lmax, eps
        self.scale = nn.Parameter(torch.ones(lmax + 1, channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("orders", torch.tensor([2.0 * l + 1 for l in range(1, lmax + 1)]).unsqueeze(-1),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0, hi = x.split([1, x.shape[-2] - 1], dim=-2)
        x0 = nn.functional.layer_norm(x0, x0.shape[-1:], self.scale[0], self.bias, self.eps)
        mean_sq = sum_orders(hi * hi, self.lmax).mean(-1, keepdim=True) / self.orders.to(x.dtype)  # (..., lmax, 1)
        factor = self.scale[1:] * torch.rsqrt(mean_sq + self.eps)
        return torch.cat([x0, hi * spread_orders(factor, self.lmax)], dim=-2)


class EquivariantFFN(nn.Module):
    """Pre-norm residual feed-forward block: x + Linear(Gate(Linear(Norm(x))))."""

    def __init__(self, lmax: int, channels: int, hidden: int):
        super().__init__()
        self.norm = EquivariantLayerNorm(lmax, channels)
        self.up = DegreeLinear(lmax, channels, hidden)
        self.act = GateActivation(lmax, hidden)
        self.down = DegreeLinear(lmax, hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.down(self.act(self.up(self.norm(x))))
