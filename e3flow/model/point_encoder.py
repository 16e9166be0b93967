"""EquiformerV2-style point-cloud encoder: equivariant graph attention with SO(2) convolutions in edge frames.

Five levels over a farthest-point-sampling + k-nearest-neighbour hierarchy (1024 -> 512 -> 256 -> 128 -> 64
points by default), then attention pooling of the last level into one global node at the origin, which is
the current gripper position after centring. Messages follow eSCN: rotate both end features into the edge
frame (edge along +y), apply an SO(2)-equivariant linear map there (per |m|, mixing degrees l >= m), gate it,
rotate back. Everything is plain torch (no torch_cluster / torch_scatter) and deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from e3flow.model.irreps import (
    DegreeLinear,
    EquivariantFFN,
    EquivariantLayerNorm,
    degree_indicator,
    degree_of_coefficients,
    edge_frame_rotation,
    m_major_order,
    num_coefficients,
    spherical_harmonics,
    sum_orders,
    wigner_matrix,
)


def farthest_point_sampling(pos: torch.Tensor, m: int, start: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of m farthest-point samples of pos (B, N, 3) -> (B, m); deterministic.

    It starts from ``start`` (B,) or, by default, from the point farthest from the origin (the gripper), so the
    samples do not depend on the order of the points nor on a rotation of the cloud about the origin.
    """
    B, N, _ = pos.shape
    if m >= N:
        return torch.arange(N, device=pos.device).expand(B, N)
    idx = pos.new_zeros(B, m, dtype=torch.long)
    cur = pos.norm(dim=-1).argmax(-1) if start is None else start
    sq = torch.cdist(pos, pos).pow_(2)  # all pairwise distances once: the loop then does 3 small ops per sample
    dist = torch.full((B, N), float("inf"), dtype=pos.dtype, device=pos.device)
    batch = torch.arange(B, device=pos.device)
    for i in range(m):
        idx[:, i] = cur
        torch.minimum(dist, sq[batch, cur], out=dist)
        cur = dist.argmax(-1)
    return idx


def knn(query: torch.Tensor, pos: torch.Tensor, k: int, exclude_self: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (B, M, k) of the k nearest points of pos (B, N, 3) to each query (B, M, 3).

    ``exclude_self`` (B, M) names each query's own index in pos, which is never its own neighbour.
    """
    d = torch.cdist(query, pos)
    if exclude_self is not None:
        d = d.scatter(-1, exclude_self.unsqueeze(-1), float("inf"))
    k = min(k, pos.shape[1] - (exclude_self is not None))
    return d.topk(k, dim=-1, largest=False).indices


def sample_and_group(pos: torch.Tensor, m: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One level's graph on pos (B, N, 3): m farthest-point samples (B, m) and their k nearest other points
    (B, m, k'), k' = min(k, N - 1). Both depend only on the distances between the points and to the origin, so
    they are the same after a rotation about the origin (the gripper): the dataset computes every level's once
    per frame (:func:`point_graph`) instead of in every training step."""
    sel = farthest_point_sampling(pos, m)
    return sel, knn(gather_points(pos, sel), pos, k, exclude_self=sel)


def point_graph(pos: torch.Tensor, points: Sequence[int], k: int) -> torch.Tensor:
    """Every level's :func:`sample_and_group` of centred positions pos (B, N, 3), packed into one integer tensor
    (B, G): per level its samples, then their neighbours (:func:`graph_layout`); a level's indices name the nodes
    of the level before it (the cloud's points for the first). ``points``: the levels' sizes, ``k``: neighbours."""
    parts = []
    for m in points:
        sel, nbr = sample_and_group(pos, m, k)
        parts += [sel, nbr.flatten(1)]
        pos = gather_points(pos, sel)
    return torch.cat(parts, dim=1)


def graph_layout(num_points: int, points: Sequence[int], k: int) -> list[tuple[int, int]]:
    """(samples m, neighbours k') of each level of :func:`point_graph` for clouds of num_points points."""
    layout = []
    for m in points:
        layout.append((min(m, num_points), min(k, num_points - 1)))
        num_points = layout[-1][0]
    return layout


def unpack_graph(graph: torch.Tensor, layout: list[tuple[int, int]]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Inverse of :func:`point_graph`: (B, G) -> per level sel (B, m), nbr (B, m, k'), as int64."""
    parts = graph.long().split([m * (1 + k) for m, k in layout], dim=1)
    return [(part[:, :m], part[:, m:].unflatten(1, (m, k))) for part, (m, k) in zip(parts, layout)]


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, *F) at idx (B, *I) -> (B, *I, *F)."""
    B, N = x.shape[:2]
    # index_select: its backward is an index_add, much faster on CPU than advanced indexing's index_put
    flat = (idx.reshape(B, -1) + N * torch.arange(B, device=x.device).unsqueeze(-1)).reshape(-1)
    return x.flatten(0, 1).index_select(0, flat).reshape(*idx.shape, *x.shape[2:])


class SO2Linear(nn.Module):
    """Linear map in the edge frame that commutes with rotations about the edge (+y) axis (eSCN).

    Input and output are in order-major layout (:func:`m_major_order`). For each order m, the components -m and
    +m of every degree l >= m form 2D vectors that an edge roll by phi rotates by m*phi. The commuting maps are
    [[A, -B], [B, A]] on (x_{-m}, x_m), mixing channels and degrees: one matmul per order; the m = 0 components
    are invariants and get a general linear map with bias.
    """

    def __init__(self, lmax: int, c_in: int, c_out: int):
        super().__init__()
        self.lmax, self.c_in, self.c_out = lmax, c_in, c_out
        n0 = lmax + 1
        self.linear0 = nn.Linear(n0 * c_in, n0 * c_out)
        self.weights = nn.ParameterList()
        for m in range(1, lmax + 1):
            nl = lmax + 1 - m  # degrees that have order m
            self.weights.append(nn.Parameter(torch.randn(nl * c_in, 2 * nl * c_out) / math.sqrt(2 * nl * c_in)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., (lmax+1)^2, C_in) in the edge frame, order-major -> (..., (lmax+1)^2, C_out), order-major."""
        # split, not slices: its backward is one cat instead of a zero-filled full tensor per slice
        blocks = x.split([self.lmax + 1] + [2 * (self.lmax + 1 - m) for m in range(1, self.lmax + 1)], dim=-2)
        out = [self.linear0(blocks[0].flatten(-2))]
        for block, w in zip(blocks[1:], self.weights):
            a, b = w.chunk(2, dim=-1)
            pair = torch.cat([torch.cat([a, -b], dim=-1), torch.cat([b, a], dim=-1)], dim=0)
            out.append(block.flatten(-2) @ pair)
        return torch.cat(out, dim=-1).unflatten(-1, (-1, self.c_out))


class GaussianBasis(nn.Module):
    """Distance -> Gaussian radial basis on [0, cutoff]."""

    def __init__(self, num: int, cutoff: float):
        super().__init__()
        self.register_buffer("centres", torch.linspace(0.0, cutoff, num), persistent=False)
        self.width = cutoff / (num - 1)

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        # clamped: far-away centres would otherwise give denormal floats, which made exp 10x slower on CPU
        return torch.exp((-0.5 * ((d.unsqueeze(-1) - self.centres) / self.width) ** 2).clamp(min=-30.0))


class EdgeAttention(nn.Module):
    """Equivariant graph attention from source nodes to destination nodes over a dense (M, k) neighbour list."""

    def __init__(self, lmax: int, c_src: int, c_dst: int, hidden: int, heads: int, radial_basis: int, cutoff: float):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"{hidden} hidden channels do not split into {heads} attention heads")
        self.lmax, self.hidden, self.heads = lmax, hidden, heads
        c_cat = c_src + c_dst
        self.radial = nn.Sequential(GaussianBasis(radial_basis, cutoff), nn.Linear(radial_basis, 64), nn.SiLU(),
                                    nn.Linear(64, c_cat))
        self.so2 = SO2Linear(lmax, c_cat, hidden)
        # from the invariant m = 0 part: attention logits per head, and a gate per channel and degree l >= 1
        self.scalars = nn.Linear((lmax + 1) * hidden, heads + lmax * hidden)
        self.c_dst = c_dst
        order = m_major_order(lmax)
        self.register_buffer("order", torch.tensor(order), persistent=False)
        self.register_buffer("degree", torch.tensor(degree_of_coefficients(order)), persistent=False)

    def forward(self, x_src: torch.Tensor, x_dst: torch.Tensor | None, vec: torch.Tensor) -> torch.Tensor:
        """x_src (B, M, k, n, C_src) gathered per edge, x_dst (B, M, n, C_dst) or None, vec (B, M, k, 3) = src - dst.

        Returns the aggregated messages (B, M, n, hidden).
        """
        B, M, k, n, _ = x_src.shape
        length = vec.norm(dim=-1)
        valid = length > 1e-9  # coincident points have no direction; such edges carry no message
        safe_vec = torch.where(valid.unsqueeze(-1), vec, torch.ones_like(vec))
        # world -> edge frame (edge along +y), rows in order-major layout: (B, M, k, n, n)
        to_edge = wigner_matrix(edge_frame_rotation(safe_vec), self.lmax).transpose(-1, -2).index_select(-2, self.order)
        h = to_edge @ x_src
        if self.c_dst:  # the destination's features seen from each of its k edges, without copying them k times
            h_dst = (to_edge.reshape(B, M, k * n, n) @ x_dst).unflatten(2, (k, n))
            h = torch.cat([h, h_dst], dim=-1)
        h = self.so2(h * self.radial(length).unsqueeze(-2))
        h0 = h.split([self.lmax + 1, n - self.lmax - 1], dim=-2)[0]  # the invariant m = 0 components
        logits, gates = self.scalars(h0.flatten(-2)).split([self.heads, self.lmax * self.hidden], dim=-1)
        logits = logits.masked_fill(~valid.unsqueeze(-1), -1e9)
        attn = torch.softmax(logits, dim=2) * valid.unsqueeze(-1)  # (B, M, k, heads)
        # SiLU on l = 0 is h0 * sigmoid(h0); l >= 1 blocks are scaled by invariant sigmoid gates. The attention
        # weights go into the (lmax+1)-row gates, which are then spread over the n coefficients.
        gate = torch.sigmoid(torch.cat([h0[..., :1, :], gates.unflatten(-1, (self.lmax, self.hidden))], dim=-2))
        gate = (gate.unflatten(-1, (self.heads, -1)) * attn[..., None, :, None]).flatten(-2)
        h = h * gate.index_select(-2, self.degree)
        # back to the world frame and summed over the k edges in one matmul: (n, k*n) @ (k*n, hidden)
        from_edge = to_edge.permute(0, 1, 4, 2, 3).reshape(B, M, n, k * n)
        return from_edge @ h.reshape(B, M, k * n, self.hidden)

    def forward_scalar(self, s_src: torch.Tensor, s_dst: torch.Tensor | None, vec: torch.Tensor) -> torch.Tensor:
        """forward() for inputs with only l = 0 features: s_src (B, M, k, C_src), s_dst (B, M, C_dst) or None.

        The same function as forward() on x whose l >= 1 blocks are zero, at a fraction of its cost: a scalar is
        the same in every frame, so only the invariant m = 0 components of the edge-frame message are nonzero
        (the m > 0 maps have no bias), and rotating those back to the world frame needs only the m = 0 columns of
        each edge's Wigner matrix (the spherical harmonics of the edge direction). Returns (B, M, n, hidden).
        """
        B, M, k, _ = s_src.shape
        n0 = self.lmax + 1
        length = vec.norm(dim=-1)
        valid = length > 1e-9
        safe_vec = torch.where(valid.unsqueeze(-1), vec, torch.ones_like(vec))
        h = s_src if s_dst is None else torch.cat([s_src, s_dst.unsqueeze(2).expand(-1, -1, k, -1)], dim=-1)
        h = h * self.radial(length)
        linear0 = self.so2.linear0  # its l = 0 input columns: the l >= 1 rows of the m = 0 block are zero here
        h0 = nn.functional.linear(h, linear0.weight[:, :h.shape[-1]], linear0.bias).unflatten(-1, (n0, self.hidden))
        logits, gates = self.scalars(h0.flatten(-2)).split([self.heads, self.lmax * self.hidden], dim=-1)
        logits = logits.masked_fill(~valid.unsqueeze(-1), -1e9)
        attn = torch.softmax(logits, dim=2) * valid.unsqueeze(-1)
        gate = torch.sigmoid(torch.cat([h0[..., :1, :], gates.unflatten(-1, (self.lmax, self.hidden))], dim=-2))
        h0 = h0 * (gate.unflatten(-1, (self.heads, -1)) * attn[..., None, :, None]).flatten(-2)  # (B, M, k, n0, hidden)
        # the m = 0 columns of each edge's Wigner matrix: its direction's spherical harmonics, degree l in column l
        Y = spherical_harmonics(safe_vec, self.lmax).unsqueeze(-1) * degree_indicator(self.lmax, vec.dtype, vec.device)
        n = Y.shape[-2]  # Y: (B, M, k, n, n0)
        return Y.permute(0, 1, 3, 2, 4).reshape(B, M, n, k * n0) @ h0.reshape(B, M, k * n0, self.hidden)


class GraphAttentionLevel(nn.Module):
    """One level: sample destinations, attend from their k nearest sources, residual FFN."""

    def __init__(self, lmax: int, c_in: int, c_out: int, num_points: int | None, k: int, heads: int,
                 radial_basis: int, cutoff: float, scalar_input: bool = False):
        super().__init__()
        self.num_points, self.k = num_points, k  # num_points None: pool everything into one node at the origin
        self.scalar_input = scalar_input  # inputs carry only l = 0 features: EdgeAttention.forward_scalar
        self.norm = EquivariantLayerNorm(lmax, c_in)
        pooled = num_points is None
        # Messages are 16x more numerous than nodes: keep them at half width, widen per node afterwards.
        hidden = max(heads, c_out // 2)
        self.attn = EdgeAttention(lmax, c_in, 0 if pooled else c_in, hidden, heads, radial_basis, cutoff)
        self.out = DegreeLinear(lmax, hidden, c_out)
        self.skip = None if pooled else DegreeLinear(lmax, c_in, c_out, bias=False)
        self.ffn = EquivariantFFN(lmax, c_out, 2 * c_out)

    def forward(self, x: torch.Tensor, pos: torch.Tensor,
                graph: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, N, n, C_in), pos (B, N, 3) -> x (B, M, n, C_out), pos (B, M, 3).

        ``graph``: this level's :func:`sample_and_group` of pos when already known, else computed here.
        """
        xn = self.norm(x)
        if self.num_points is None:
            dst_pos = pos.new_zeros(pos.shape[0], 1, 3)
            nbr = torch.arange(pos.shape[1], device=pos.device).expand(pos.shape[0], 1, -1)
            x_dst = None
        else:
            sel, nbr = sample_and_group(pos, self.num_points, self.k) if graph is None else graph
            dst_pos = gather_points(pos, sel)
            x_dst = gather_points(xn, sel)
        vec = gather_points(pos, nbr) - dst_pos.unsqueeze(2)
        if self.scalar_input:
            s = xn[..., 0, :]
            h = self.attn.forward_scalar(gather_points(s, nbr), None if x_dst is None else x_dst[..., 0, :], vec)
        else:
            h = self.attn(gather_points(xn, nbr), x_dst, vec)
        h = self.out(h)
        if self.skip is not None:
            h = h + self.skip(gather_points(x, sel))
        return self.ffn(h), dst_pos


class Landmarks(nn.Module):
    """K soft-attention centroids of a level's node positions: exact l=1 vectors from the gripper (the origin).

    landmark_k = sum_i w_ik pos_i, with w_k a softmax over the nodes of an MLP of each node's invariants (its l=0
    channels and the norms of its l >= 1 blocks). The weights are invariant, so each landmark turns with the cloud;
    being an average of many node positions, it locates, say, the red block's centroid to a few millimetres where
    the pooled feature only encodes positions through smooth radial functions. This project's addition to the
    paper's encoder (NetworkConfig.landmarks).
    """

    def __init__(self, lmax: int, channels: int, k: int, hidden: int = 32):
        super().__init__()
        self.lmax, self.k = lmax, k
        self.mlp = nn.Sequential(nn.Linear((lmax + 1) * channels, hidden), nn.SiLU(), nn.Linear(hidden, k))

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x (B, M, n, C) node features, pos (B, M, 3) -> (B, n, K): the landmarks in the l=1 rows, zero elsewhere."""
        norms = torch.sqrt(sum_orders(x[..., 1:, :].square(), self.lmax) + 1e-8).flatten(-2)  # (B, M, lmax * C)
        w = torch.softmax(self.mlp(torch.cat([x[..., 0, :], norms], dim=-1)), dim=1)  # (B, M, K)
        out = pos.new_zeros(pos.shape[0], num_coefficients(self.lmax), self.k)
        out[:, 1:4] = pos.transpose(1, 2) @ w  # (B, 3, K)
        return out


class PointCloudEncoder(nn.Module):
    """Point cloud (+ optional colour) around the gripper -> one global irreps feature (+ ``landmarks`` vectors).

    Colour is the only type-0 input (a constant when the cloud has none); geometry enters through edge vectors.
    """

    def __init__(self, lmax: int = 2, channels=(16, 32, 64, 128, 256), points=(1024, 512, 256, 128, 64),
                 out_channels: int = 128, k: int = 16, heads: int = 4, radial_basis: int = 128, cutoff: float = 2.0,
                 landmarks: int = 0):
        super().__init__()
        assert len(channels) == len(points), "one channel width per level"
        self.lmax, self.out_channels = lmax, out_channels
        # centroids of the first level's nodes: the most numerous, so the finest positions
        self.landmarks = Landmarks(lmax, channels[0], landmarks) if landmarks else None
        self.colour = nn.Linear(3, channels[0])
        self.no_colour = nn.Parameter(torch.randn(channels[0]))
        c_in = [channels[0], *channels[:-1]]
        self.levels = nn.ModuleList(
            GraphAttentionLevel(lmax, ci, co, m, k, heads, radial_basis, cutoff, scalar_input=i == 0)
            for i, (ci, co, m) in enumerate(zip(c_in, channels, points))
        )
        self.pool = GraphAttentionLevel(lmax, channels[-1], out_channels, None, k, heads, radial_basis, 4 * cutoff)

    def graph_layout(self, num_points: int) -> list[tuple[int, int]]:
        """:func:`graph_layout` of this encoder's levels for clouds of num_points points."""
        return graph_layout(num_points, [level.num_points for level in self.levels], self.levels[0].k)

    def graph_size(self, num_points: int) -> int:
        """Columns of :func:`point_graph` for clouds of num_points points."""
        return sum(m * (1 + k) for m, k in self.graph_layout(num_points))

    def forward(self, cloud: torch.Tensor, center: torch.Tensor, graph: torch.Tensor | None = None) -> torch.Tensor:
        """cloud (B, N, 3 or 6): xyz (+ rgb), center (B, 3): the gripper -> (B, (lmax+1)^2, out_channels + landmarks):
        the pooled feature, then the :class:`Landmarks` (none by default).

        ``graph`` (B, graph_size(N)): every level's graph, :func:`point_graph` of the centred positions, when the
        data has it (DemoDataset); computed level by level here otherwise.
        """
        if cloud.shape[-1] not in (3, 6):
            raise ValueError(f"point cloud must have 3 (xyz) or 6 (xyz+rgb) columns, got shape {tuple(cloud.shape)}")
        pos = cloud[..., :3] - center.unsqueeze(1)
        B, N, _ = pos.shape
        scalar = self.colour(cloud[..., 3:]) if cloud.shape[-1] == 6 else self.no_colour.expand(B, N, -1)
        x = pos.new_zeros(B, N, num_coefficients(self.lmax), scalar.shape[-1])
        x[..., 0, :] = scalar
        graphs = [None] * len(self.levels)
        if graph is not None:
            if graph.shape != (B, self.graph_size(N)):
                raise ValueError(f"point_graph must be (B, {self.graph_size(N)}) for {N}-point clouds, got "
                                 f"{tuple(graph.shape)}")
            graphs = unpack_graph(graph, self.graph_layout(N))
        marks = None
        for i, (level, level_graph) in enumerate(zip(self.levels, graphs)):
            x, pos = level(x, pos, level_graph)
            if i == 0 and self.landmarks is not None:
                marks = self.landmarks(x, pos)
        x, _ = self.pool(x, pos)
        return x[:, 0] if marks is None else torch.cat([x[:, 0], marks], dim=-1)
