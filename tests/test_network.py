"""Exact SO(3) equivariance of every network module, checked against e3nn's Wigner matrices in float64.

Each module gets random (not zero-initialised) weights and random rotations; outputs must transform by
``o3.Irreps(...).D_from_matrix(R)`` to round-off (relative error < 1e-9).
"""

import pytest
import torch
from e3nn import o3

from contract.rotations import quat_xyzw_to_matrix
from e3flow.model.fusion import Fusion
from e3flow.model.image_encoder import ResNet18
from e3flow.model.irreps import (
    DegreeLinear,
    EquivariantFFN,
    EquivariantLayerNorm,
    GateActivation,
    degree_indicator,
    edge_frame_rotation,
    m_major_order,
    spherical_harmonics,
    wigner_matrix,
)
from e3flow.model.network import E3FlowNetwork, NetworkConfig
from e3flow.model.point_encoder import (
    EdgeAttention,
    PointCloudEncoder,
    SO2Linear,
    farthest_point_sampling,
    knn,
    point_graph,
)
from e3flow.model.proprio import action_to_irreps, irreps_to_action, proprio_to_irreps
from e3flow.model.unet import UNET_NORMS, EFiLM, SphericalTemporalUNet

LMAX = 2
IRREPS = o3.Irreps("0e + 1o + 2e")  # one channel of degrees 0, 1, 2 in e3nn's basis and layout
TOL = 1e-9
POINTS = (64, 32, 16, 8, 4)  # the small test encoder's levels


@pytest.fixture(autouse=True)
def float64():
    torch.set_default_dtype(torch.float64)
    torch.manual_seed(0)
    yield
    torch.set_default_dtype(torch.float32)


def D(R):
    """e3nn's block-diagonal Wigner-D for degrees 0..2."""
    return IRREPS.D_from_matrix(R)


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


def randomise(module):
    """Random weights everywhere, including biases and norm scales that default to 0 or 1."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    return module.eval()


def assert_equivariant(f, x, n_rot=3):
    """f(D x) == D f(x) for x (..., 9, C)."""
    y = f(x)
    assert y.abs().max() > 1e-6, "output is zero: the check would be vacuous"
    for _ in range(n_rot):
        Dg = D(o3.rand_matrix())
        err = rel_err(f(Dg @ x), Dg @ y)
        assert err < TOL, err


def test_basis_is_e3nns_and_wigner_matrix_matches():
    R = o3.rand_matrix(10)
    assert torch.allclose(o3.Irrep("1o").D_from_matrix(R), R)  # l=1 is (x, y, z): D_1 = R
    assert rel_err(wigner_matrix(R, 2), D(R)) < TOL
    assert rel_err(wigner_matrix(R, 1), o3.Irreps("0e + 1o").D_from_matrix(R)) < TOL
    vec = torch.randn(100, 3)
    Re = edge_frame_rotation(vec)
    assert torch.allclose(Re @ torch.tensor([0.0, 1.0, 0.0]), vec / vec.norm(dim=-1, keepdim=True))
    assert torch.allclose(Re.transpose(-1, -2) @ Re, torch.eye(3).expand(100, 3, 3)) and (torch.det(Re) > 0).all()
    # the m = 0 columns of an edge frame's Wigner matrix are the spherical harmonics of the edge's direction
    m0 = [l * l + l for l in range(3)]
    harmonics = spherical_harmonics(vec, 2)[..., None] * degree_indicator(2, vec.dtype, "cpu")  # degree l in column l
    assert rel_err(wigner_matrix(Re, 2)[..., m0], harmonics) < TOL


@pytest.mark.parametrize("make", [
    lambda: DegreeLinear(LMAX, 5, 7),
    lambda: GateActivation(LMAX, 5),
    lambda: EquivariantLayerNorm(LMAX, 5),
    lambda: EquivariantFFN(LMAX, 5, 8),
], ids=["DegreeLinear", "GateActivation", "EquivariantLayerNorm", "EquivariantFFN"])
def test_node_layers_equivariant(make):
    assert_equivariant(randomise(make()), torch.randn(4, 6, 9, 5))


def test_so2_linear_commutes_with_rolls_about_the_edge_and_mixes_orders():
    lin = randomise(SO2Linear(LMAX, 4, 6))
    order = m_major_order(LMAX)  # SO2Linear works in order-major layout
    assert sorted(order) == list(range(9))
    x = torch.randn(8, 9, 4)
    for phi in torch.rand(3) * 6.28:
        roll = D(o3.matrix_y(phi))[order][:, order]
        assert rel_err(lin(roll @ x), roll @ lin(x)) < TOL
    # ... but it is not equivariant to general rotations (it is an edge-frame map, not a trivial one)
    Dg = D(o3.rand_matrix())[order][:, order]
    assert rel_err(lin(Dg @ x), Dg @ lin(x)) > 1e-3


def test_fps_and_knn():
    pos = torch.randn(2, 200, 3)
    idx = farthest_point_sampling(pos, 50)
    assert idx.shape == (2, 50) and all(len(set(i.tolist())) == 50 for i in idx)
    assert torch.equal(idx, farthest_point_sampling(pos, 50))  # deterministic
    perm = torch.randperm(200)
    idx_p = farthest_point_sampling(pos[:, perm], 50)
    assert torch.equal(perm[idx_p].sort().values, idx.sort().values)  # independent of point order
    nbr = knn(pos[:, :10], pos, 4, exclude_self=torch.arange(10).expand(2, 10))
    d = torch.cdist(pos[:, :10], pos)
    d[:, torch.arange(10), torch.arange(10)] = float("inf")
    assert torch.equal(nbr.sort(-1).values, d.topk(4, largest=False).indices.sort(-1).values)


@pytest.mark.parametrize("c_dst", [5, 0], ids=["graph-level", "pooling"])
def test_scalar_edge_attention_is_the_general_one_on_scalar_inputs(c_dst):
    """forward_scalar (the first level's fast path) == forward on features whose l >= 1 blocks are zero: outputs
    and every gradient, with a coincident point (an edge without direction) among the edges."""
    attn = randomise(EdgeAttention(LMAX, 4, c_dst, 8, 4, 8, 2.0))
    s_src, vec = torch.randn(2, 6, 5, 4, requires_grad=True), torch.randn(2, 6, 5, 3)
    vec[0, 0, 0] = 0.0
    s_dst = torch.randn(2, 6, c_dst, requires_grad=True) if c_dst else None
    lift = lambda s: torch.cat([s.unsqueeze(-2), s.new_zeros(*s.shape[:-1], 8, s.shape[-1])], dim=-2)
    general = attn(lift(s_src), None if s_dst is None else lift(s_dst), vec)
    fast = attn.forward_scalar(s_src, s_dst, vec)
    assert general[..., 1:, :].abs().max() > 1e-3  # the messages do carry l >= 1 parts
    assert rel_err(fast, general) < TOL
    w = torch.randn_like(general)
    inputs = [s_src] + ([s_dst] if c_dst else []) + list(attn.parameters())
    g_general = torch.autograd.grad((general * w).sum(), inputs, allow_unused=True)
    g_fast = torch.autograd.grad((fast * w).sum(), inputs, allow_unused=True)
    for a, b, x in zip(g_general, g_fast, inputs):
        a, b = (torch.zeros_like(x) if g is None else g for g in (a, b))
        assert (a - b).abs().max() < 1e-9 * max(1.0, a.abs().max().item())


def test_precomputed_point_graph_gives_the_same_features_and_survives_rotation():
    enc = small_encoder()
    cloud, center = torch.randn(3, 90, 6), torch.randn(3, 3) * 0.2
    graph = point_graph(cloud[..., :3] - center[:, None], POINTS, 8)
    # per level its samples and 8 neighbours each; the last level's 4 samples have only 7 other nodes
    assert graph.shape == (3, enc.graph_size(90)) == (3, (64 + 32 + 16 + 8) * (1 + 8) + 4 * (1 + 7))
    assert rel_err(enc(cloud, center, graph), enc(cloud, center)) == 0.0
    # every level's part is read: the first level's own graph with the deeper levels' of another cloud differs
    other = point_graph(torch.randn(3, 90, 3), POINTS, 8)
    first = 64 * 9
    mixed = torch.cat([graph[:, :first], other[:, first:]], dim=1)
    assert rel_err(enc(cloud, center, mixed), enc(cloud, center)) > 1e-3
    # the graph depends only on distances to the centre: the same indices after a rotation about it
    R = o3.rand_matrix()
    assert torch.equal(point_graph((cloud[..., :3] - center[:, None]) @ R.T, POINTS, 8), graph)
    with pytest.raises(ValueError, match="point_graph must be"):
        enc(cloud, center, graph[:, :-1])



def small_encoder(**kw):
    return randomise(PointCloudEncoder(LMAX, (4, 8, 8, 8, 8), POINTS, 8, k=8, radial_basis=16, **kw))


def rotate_cloud(cloud, center, R):
    out = cloud.clone()
    out[..., :3] = (cloud[..., :3] - center[:, None]) @ R.T + center[:, None]
    return out


@pytest.mark.parametrize("columns,landmarks", [(6, 0), (3, 0), (6, 3)], ids=["colour", "no-colour", "landmarks"])
def test_point_encoder_equivariant_and_translation_invariant(columns, landmarks):
    enc = small_encoder(landmarks=landmarks)
    cloud, center = torch.randn(2, 90, columns), torch.randn(2, 3) * 0.2  # 90 points: not the sampler's 64
    y = enc(cloud, center)
    assert y.shape == (2, 9, 8 + landmarks) and y[:, 1:].abs().max() > 1e-6
    for _ in range(3):
        R = o3.rand_matrix()
        assert rel_err(enc(rotate_cloud(cloud, center, R), center), D(R) @ y) < TOL
    t = torch.randn(3)
    shifted = cloud.clone()
    shifted[..., :3] += t
    assert rel_err(enc(shifted, center + t), y) < TOL
    assert torch.equal(enc(cloud, center), y)  # deterministic in eval mode


def test_landmarks_are_weighted_centroids_of_the_first_level_nodes():
    enc = small_encoder(landmarks=2)
    cloud, center = torch.randn(2, 90, 6), torch.randn(2, 3) * 0.2
    marks = enc(cloud, center)[..., 8:]
    assert torch.equal(marks[:, 0], torch.zeros(2, 2)) and torch.equal(marks[:, 4:], torch.zeros(2, 5, 2))
    with torch.no_grad():  # uniform weights: each landmark is the mean of the 64 first-level node positions
        enc.landmarks.mlp[-1].weight.zero_()
        enc.landmarks.mlp[-1].bias.zero_()
    pos = cloud[..., :3] - center[:, None]
    nodes = pos.gather(1, farthest_point_sampling(pos, 64).unsqueeze(-1).expand(-1, -1, 3))
    uniform = enc(cloud, center)[..., 8:]
    assert rel_err(uniform[:, 1:4], nodes.mean(1).unsqueeze(-1).expand(-1, -1, 2)) < TOL
    assert (uniform - marks).abs().max() > 1e-3  # the learnt weights do move them


def test_image_encoder_shapes():
    net = ResNet18(dim=32, width=8).eval()
    tokens, pooled = net(torch.rand(2, 3, 84, 84) * 2 - 1)
    assert tokens.shape == (2, 9, 32) and pooled.shape == (2, 32)


@pytest.mark.parametrize("mode", ["fem", "cat"])
def test_fusion_touches_type0_only(mode):
    fusion = randomise(Fusion(mode, 8, 12))
    x, tokens, pooled = torch.randn(3, 9, 8), torch.randn(3, 5, 12), torch.randn(3, 12)
    y = fusion(x, tokens, pooled)
    assert torch.equal(y[:, 1:], x[:, 1:])  # every type >= 1 coefficient bit-identical
    y2 = fusion(x, tokens + torch.randn_like(tokens), pooled + torch.randn_like(pooled))
    assert (y2[:, 0] - y[:, 0]).abs().max() > 1e-3  # the image changes type-0 features
    assert torch.equal(y2[:, 1:], x[:, 1:])


def test_proprio_and_actions_rotate_as_vectors():
    q = torch.randn(5, 4)
    rot = quat_xyzw_to_matrix(q)
    assert torch.allclose(rot, quat_xyzw_to_matrix(-q)) and torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3).expand(5, 3, 3))
    pos, grip = torch.randn(5, 3), torch.rand(5, 2)
    R = o3.rand_matrix()
    x = proprio_to_irreps(pos, rot, grip, LMAX)
    assert rel_err(proprio_to_irreps(pos @ R.T, R @ rot, grip, LMAX), D(R) @ x) < TOL
    base = torch.randn(5, 3)
    xb = proprio_to_irreps(pos, rot, grip, LMAX, base)
    assert xb.shape[-1] == x.shape[-1] + 1 and torch.equal(xb[..., :-1], x)
    assert rel_err(proprio_to_irreps(pos @ R.T, R @ rot, grip, LMAX, base @ R.T), D(R) @ xb) < TOL
    a = torch.randn(5, 16, 10)
    assert torch.equal(irreps_to_action(action_to_irreps(a, LMAX)), a)
    a_rot = torch.cat([(a[..., :9].unflatten(-1, (3, 3)) @ R.T).flatten(-2), a[..., 9:]], -1)
    assert rel_err(action_to_irreps(a_rot, LMAX), D(R) @ action_to_irreps(a, LMAX)) < TOL


def test_efilm_equivariant_and_keeps_sign_of_scalars():
    film = randomise(EFiLM(LMAX, 6, 4, 5))
    h, cond, time = torch.randn(2, 8, 9, 5), torch.randn(2, 9, 6), torch.randn(2, 4)
    y = film(h, film.modulation(cond), time)
    for _ in range(3):
        Dg = D(o3.rand_matrix())
        assert rel_err(film(Dg @ h, film.modulation(Dg @ cond), time), Dg @ y) < TOL
    # l = 0 is gamma * h + beta: flipping h0 changes the output (gamma * |h| + beta would not)
    h_flip = h.clone()
    h_flip[:, :, 0] *= -1
    assert (film(h_flip, film.modulation(cond), time)[:, :, 0] - y[:, :, 0]).abs().max() > 1e-3


def small_unet(norm="sequence"):
    return randomise(SphericalTemporalUNet(LMAX, 3, 6, down_dims=(8, 12, 16), kernel=5, time_dim=8, norm=norm))


@pytest.mark.parametrize("norm", UNET_NORMS)
def test_unet_equivariant(norm):
    unet = small_unet(norm)
    x, t, cond = torch.randn(2, 16, 9, 3), torch.rand(2, 1), torch.randn(2, 9, 6)
    y = unet(x, t, cond)
    assert y.shape == x.shape
    assert torch.equal(unet(x, t, prepared=unet.prepare(cond)), y)  # the per-chunk cache is the same function
    for _ in range(3):
        Dg = D(o3.rand_matrix())
        assert rel_err(unet(Dg @ x, t, Dg @ cond), Dg @ y) < TOL


def test_gripper_output_sees_the_trajectory_geometry():
    unet = small_unet()
    x, t, cond = torch.randn(1, 16, 9, 3), torch.rand(1, 1), torch.randn(1, 9, 6)
    x2 = x.clone()
    x2[:, :, 1:4] += 0.5 * torch.randn(1, 16, 3, 3)  # only positions and rotation columns (l = 1) change
    g, g2 = unet(x, t, cond)[:, :, 0, 0], unet(x2, t, cond)[:, :, 0, 0]
    assert (g - g2).abs().max() > 1e-3 * g.abs().max()


def tiny_config(**kw):
    return NetworkConfig(encoder_channels=(4, 8, 8, 8, 8), encoder_points=(64, 32, 16, 8, 4), visual_dim=8,
                         knn_k=8, radial_basis=16, image_width=8, image_dim=8, unet_down_dims=(8, 12, 16),
                         time_dim=8, **kw)


def random_observation(B=2, To=2, N=80):
    q = torch.randn(B, To, 4)
    return dict(point_cloud=torch.cat([torch.randn(B, To, N, 3), torch.rand(B, To, N, 3)], -1),
                image=torch.rand(B, To, 3, 84, 84) * 2 - 1, eef_pos=torch.randn(B, To, 3) * 0.1,
                eef_rot=quat_xyzw_to_matrix(q), gripper=torch.rand(B, To, 2), center=torch.randn(B, 3) * 0.1,
                base_pos=torch.randn(B, 3))


@pytest.mark.parametrize("fusion,landmarks,wrist_vectors", [("fem", 0, 0), ("cat", 0, 0), ("none", 0, 0), ("fem", 2, 0),
                                                             ("cat", 0, 2)])
def test_whole_network_equivariant(fusion, landmarks, wrist_vectors):
    net = randomise(E3FlowNetwork(tiny_config(fusion=fusion, landmarks=landmarks, wrist_vectors=wrist_vectors)))
    obs = random_observation()
    x, t = torch.randn(2, 16, 9, 3), torch.rand(2, 1)
    v = net.denoise(x, t, net.encode(**obs))
    for _ in range(2):
        R = o3.rand_matrix()
        c = obs["center"]
        rot = dict(obs, point_cloud=rotate_cloud(obs["point_cloud"].flatten(1, 2), c, R).unflatten(1, (2, 80)),
                   eef_pos=(obs["eef_pos"] - c[:, None]) @ R.T + c[:, None], eef_rot=R @ obs["eef_rot"],
                   base_pos=(obs["base_pos"] - c) @ R.T + c)
        assert rel_err(net.denoise(D(R) @ x, t, net.encode(**rot)), D(R) @ v) < TOL


def test_wrist_vectors_are_the_image_coefficients_in_the_gripper_frame():
    obs = random_observation(To=1)
    net = randomise(E3FlowNetwork(tiny_config(n_obs_steps=1, wrist_vectors=2)))
    cond = net.encode(**obs)  # (B, n, visual 8 + wrist 2 + proprio 5): the vectors follow the fused feature
    vectors = cond[..., 8:10]
    _, pooled = net.image(obs["image"][:, 0])
    c = net.wrist_vectors.coefficients(pooled).unflatten(-1, (3, 2))
    assert rel_err(vectors[:, 1:4], obs["eef_rot"][:, 0] @ c) < TOL
    assert torch.equal(vectors[:, 0], torch.zeros_like(vectors[:, 0])) and not vectors[:, 4:].any()
    other = net.encode(**dict(obs, image=obs["image"].flip(0)))  # each scene gets the other's image
    assert (other[:, 1:4, 8:10] - vectors[:, 1:4]).abs().max() > 1e-3  # the image moves the vectors
    fresh = E3FlowNetwork(tiny_config(n_obs_steps=1, wrist_vectors=2))  # untrained: as if without the vectors
    fresh_vectors = fresh.encode(**obs)[..., 8:10]
    assert not fresh_vectors.any()
    (fresh_vectors * torch.randn_like(fresh_vectors)).sum().backward()
    assert fresh.wrist_vectors.coefficients.weight.grad.abs().max() > 0  # yet they learn
    with pytest.raises(ValueError, match="wrist_vectors .* needs the wrist image"):
        NetworkConfig(fusion="none", wrist_vectors=1)


def test_condition_sees_the_robot_base_when_configured():
    obs = random_observation()
    net = randomise(E3FlowNetwork(tiny_config()))
    moved = dict(obs, base_pos=obs["base_pos"] + torch.tensor([0.3, -0.2, 0.0]))
    assert (net.encode(**moved) - net.encode(**obs)).abs().max() > 1e-3  # the base's position reaches the condition
    with pytest.raises(ValueError, match="base_pos"):
        net.encode(**dict(obs, base_pos=None))
    blind = randomise(E3FlowNetwork(tiny_config(base_position=False)))
    assert blind.cond_channels == net.cond_channels - 2  # one channel per observation step
    assert torch.equal(blind.encode(**moved), blind.encode(**obs))


def test_presets_shapes_and_sizes(capsys):
    for name in ("cpu", "paper"):
        torch.set_default_dtype(torch.float32)
        net = E3FlowNetwork(NetworkConfig.preset(name)).eval()
        counts = {part: sum(p.numel() for p in getattr(net, part).parameters()) for part in ("points", "image", "fusion", "unet")}
        with capsys.disabled():
            print(f"\npreset {name}: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in counts.items())
                  + f", condition channels {net.cond_channels}")
        if name == "paper":
            assert 5e6 < counts["points"] < 12e6  # the predecessor's encoder: about 7.3 M
    with pytest.raises(ValueError, match="fusion"):
        NetworkConfig(fusion="sum")
    with pytest.raises(ValueError, match="unknown preset"):
        NetworkConfig.preset("gpu")
