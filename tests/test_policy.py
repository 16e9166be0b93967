"""E3FlowPolicy: end-to-end SE(3) equivariance of predict_action, checkpoints, errors, queues, learning."""

import json

import pytest
import torch
from e3nn import o3

from e3flow import E3FlowConfig, E3FlowPolicy
from e3flow.config import METHODS
from e3flow.model.network import NetworkConfig
from contract.rotations import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from contract.actions import action_to_matrix

TINY = dict(encoder_channels=(4, 8, 8, 8, 8), encoder_points=(48, 24, 12, 8, 4), visual_dim=8, knn_k=6,
            radial_basis=8, image_width=4, image_dim=8, unet_down_dims=(8, 12, 16), time_dim=8)


def tiny_policy(**kw) -> E3FlowPolicy:
    return E3FlowPolicy(E3FlowConfig(network=NetworkConfig(**TINY), **kw))


def observation(B=2, To=2, N=60, colour=True):
    g = torch.Generator().manual_seed(1)
    xyz = torch.randn(B, To, N, 3, generator=g) * 0.3
    cloud = torch.cat([xyz, torch.rand(B, To, N, 3, generator=g)], -1) if colour else xyz
    return {"point_cloud": cloud, "robot0_eye_in_hand_image": torch.rand(B, To, 3, 84, 84, generator=g),
            "robot0_eef_pos": torch.randn(B, To, 3, generator=g) * 0.1,
            "robot0_eef_quat": torch.nn.functional.normalize(torch.randn(B, To, 4, generator=g), dim=-1),
            "robot0_gripper_qpos": torch.rand(B, To, 2, generator=g) * 0.04}


def randomise(policy, seed=0):
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in policy.network.parameters():
            p.copy_(torch.randn_like(p) * 0.3)
    n = policy.normalizer  # fitted-looking statistics
    n.pos_scale.fill_(0.4)
    for name in ("colour", "gripper", "action_gripper", "image"):
        getattr(n, f"{name}_offset").uniform_(-0.2, 0.2)
        getattr(n, f"{name}_scale").uniform_(0.5, 2.0)
    return policy.eval()


def transform_scene(obs, R, t):
    """Rotate about the world origin by R and translate by t: clouds, eef poses, the robot base (at the origin
    before); colour, images, gripper fixed."""
    out = dict(obs)
    out["robot0_base_pos"] = t.expand_as(obs["robot0_eef_pos"]).clone()
    c = obs["point_cloud"]
    out["point_cloud"] = torch.cat([c[..., :3] @ R.T + t, c[..., 3:]], -1)
    out["robot0_eef_pos"] = obs["robot0_eef_pos"] @ R.T + t
    out["robot0_eef_quat"] = matrix_to_quat_xyzw(R @ quat_xyzw_to_matrix(obs["robot0_eef_quat"]))
    return out


def rotate_actions(a, R, t=None):
    """(..., 10): position -> R p + t, both columns -> R c, gripper unchanged."""
    pos = a[..., :3] @ R.T + (0 if t is None else t)
    return torch.cat([pos, a[..., 3:6] @ R.T, a[..., 6:9] @ R.T, a[..., 9:]], -1)


@pytest.mark.parametrize("fusion", ["fem", "cat", "none"])
@pytest.mark.parametrize("method", METHODS)
def test_predict_action_is_se3_equivariant(method, fusion):
    torch.set_default_dtype(torch.float64)
    try:
        policy = randomise(tiny_policy(method=method, fusion=fusion).double())
        obs = {k: v.double() for k, v in observation().items()}
        steps = policy.config.steps
        noise = torch.randn(2, 16, 10)
        step_noise = torch.randn(2, steps, 16, 10) if method == "ddpm" else None
        out = policy.predict_action(obs, noise=noise, step_noise=step_noise)
        for _ in range(2):
            R, t = o3.rand_matrix(), torch.randn(3)
            rot_step = rotate_actions(step_noise, R) if step_noise is not None else None
            out2 = policy.predict_action(transform_scene(obs, R, t), noise=rotate_actions(noise, R), step_noise=rot_step)
            expect = rotate_actions(out["action_pred"], R, t)
            err = (out2["action_pred"] - expect).abs().max() / out["action_pred"].abs().max()
            assert err < 1e-6, err
            assert torch.equal(out2["action"], out2["action_pred"][:, 1:9])
    finally:
        torch.set_default_dtype(torch.float32)


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    policy = randomise(tiny_policy(method="rectified_flow"))
    obs, noise = observation(), torch.randn(2, 16, 10)
    a = policy.predict_action(obs, noise=noise)["action"]
    policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors"]
    loaded = E3FlowPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(loaded.predict_action(obs, noise=noise)["action"], a)
    assert loaded.normalizer.pos_scale.item() == pytest.approx(0.4)


def test_a_checkpoint_saved_before_the_base_input_loads_without_it(tmp_path):
    policy = randomise(E3FlowPolicy(E3FlowConfig(network=NetworkConfig(**TINY, base_position=False))))
    policy.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["network"]["base_position"]  # as config.json was written before the field existed
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    loaded = E3FlowPolicy.from_pretrained(tmp_path)
    assert loaded.config.network.base_position is False
    obs, noise = observation(), torch.randn(2, 16, 10)
    assert torch.equal(loaded.predict_action(obs, noise=noise)["action"], policy.predict_action(obs, noise=noise)["action"])
    assert NetworkConfig().base_position and E3FlowConfig.preset("cpu").network.base_position  # new ones see the base


def test_bad_checkpoints_name_the_field(tmp_path):
    policy = tiny_policy()
    policy.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["network"]["time_dim"] = 16
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="has shape"):
        E3FlowPolicy.from_pretrained(tmp_path)
    cfg["methd"] = "ddpm"
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="methd"):
        E3FlowPolicy.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="config.json"):
        E3FlowPolicy.from_pretrained(tmp_path / "nothing")
    with pytest.raises(ValueError, match="method"):
        E3FlowConfig(method="ddpn")


@pytest.mark.parametrize("change, match", [
    (lambda o: o.pop("robot0_eef_quat"), "missing 'robot0_eef_quat'"),
    (lambda o: o.update(robot0_eef_pos=torch.zeros(2, 2, 4)), "'robot0_eef_pos' must be"),
    (lambda o: o["robot0_gripper_qpos"].__setitem__((0, 0, 0), float("nan")), "'robot0_gripper_qpos' contains NaN"),
    (lambda o: o.update(point_cloud=torch.zeros(2, 2, 0, 6)), "'point_cloud' is empty"),
    (lambda o: o.update(point_cloud=torch.zeros(2, 3, 10, 6)), "'point_cloud' has 3 steps"),
])
def test_bad_observations_name_the_key(change, match):
    policy = tiny_policy()
    obs = observation()
    change(obs)
    with pytest.raises((KeyError, ValueError), match=match):
        policy.predict_action(obs)


def test_cloud_without_colour_and_other_sizes():
    policy = tiny_policy(fusion="none")
    out = policy.predict_action(observation(N=37, colour=False))
    assert out["action"].shape == (2, 8, 10) and out["action_pred"].shape == (2, 16, 10)
    cols = out["action"][..., 3:9].unflatten(-1, (2, 3))
    assert torch.allclose(cols.norm(dim=-1), torch.ones(2, 8, 2), atol=1e-5)
    assert torch.allclose((cols[..., 0, :] * cols[..., 1, :]).sum(-1), torch.zeros(2, 8), atol=1e-5)


def test_select_action_plays_each_chunk_in_order_over_the_last_observations():
    """predict_action replaced by known chunks: chunk k holds the step numbers 8k+1 .. 8k+8 (+100 for batch row 1);
    each step's observation carries its step index t in robot0_eef_pos."""
    policy = tiny_policy(n_obs_steps=3)
    n = policy.config.n_action_steps
    histories, chunks_so_far = [], []

    def predict_action(obs):
        histories.append(obs["robot0_eef_pos"][:, :, 0].tolist())  # (B, To): the step indices in the history
        steps = torch.arange(1, n + 1) + n * (len(histories) - 1) + torch.tensor([[0], [100]])
        return {"action": steps[..., None].expand(2, n, 10).float()}

    policy.predict_action = predict_action
    base = {k: v[:, 0] for k, v in observation().items()}

    def select(t):
        action = policy.select_action({**base, "robot0_eef_pos": torch.full((2, 3), float(t))})
        chunks_so_far.append(len(histories))
        return action

    actions = [select(t) for t in range(20)]
    for t, a in enumerate(actions):
        assert torch.equal(a, torch.tensor([[t + 1.0], [t + 101.0]]).expand(2, 10)), (t, a)
    assert chunks_so_far == [1] * n + [2] * n + [3] * 4  # a new chunk exactly after n_action_steps calls
    # the last 3 observations, the first one repeated at the start, for both batch rows
    assert histories == [[[0, 0, 0]] * 2, [[6, 7, 8]] * 2, [[14, 15, 16]] * 2]

    policy.reset()  # mid-chunk: the 4 unused actions and the history are dropped
    assert torch.equal(select(50), torch.tensor([[25.0], [125.0]]).expand(2, 10))
    assert chunks_so_far[-1] == 4 and histories[-1] == [[50, 50, 50]] * 2


@pytest.mark.parametrize("method", ["rectified_flow", "meanflow"])
def test_tiny_training_run_drives_the_loss_down(method):
    torch.manual_seed(0)
    policy = tiny_policy(method=method, fusion="none")
    obs = observation(B=8)
    # actions: a straight line from the gripper, a deterministic function of the observation
    start = obs["robot0_eef_pos"][:, -1:]
    steps = torch.linspace(0, 0.2, 16)[None, :, None]
    pos = start + steps * torch.tensor([1.0, 0.5, 0.0])
    cols = quat_xyzw_to_matrix(obs["robot0_eef_quat"][:, -1])[:, :, :2].transpose(1, 2).flatten(1)
    action = torch.cat([pos, cols[:, None].expand(8, 16, 6), torch.ones(8, 16, 1) * 0.02], -1)
    batch = {**obs, "action": action}
    policy.normalizer.fit(obs["point_cloud"], obs["robot0_eef_pos"], obs["robot0_gripper_qpos"], action)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)

    def held_out_loss():  # the same noise and times before and after training
        torch.manual_seed(123)
        with torch.no_grad():
            return sum(policy(batch)[0].item() for _ in range(4)) / 4

    before = held_out_loss()
    for _ in range(100):  # MeanFlow from this seed's weights needs more than 60 (1.90 -> 1.56 at 60, 0.82 at 100)
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = held_out_loss()
    print(f"{method}: loss {before:.3f} -> {after:.3f}")
    assert after < 0.6 * before  # an untrained or gradient-less policy stays near 1.0x


def test_policy_config_never_changes_a_shared_network_config():
    net = NetworkConfig(**TINY)
    a = E3FlowConfig(network=net, method="meanflow", fusion="none")
    b = E3FlowConfig(network=net, method="rectified_flow", fusion="cat")
    assert (a.network.n_times, a.network.fusion) == (2, "none")
    assert (b.network.n_times, b.network.fusion) == (1, "cat")
    assert (net.n_times, net.fusion) == (1, "fem")


def test_training_works_after_inference_filled_the_constant_caches():
    """predict_action runs under torch.inference_mode; constants it builds first (irreps._CG_CACHE) must still
    serve a training step's backward pass afterwards."""
    from e3flow.model import irreps

    irreps._CG_CACHE.clear()
    policy = tiny_policy()
    policy.predict_action(observation(B=1))
    loss, _ = policy.forward({**observation(B=2), "action": torch.randn(2, policy.config.horizon, 10)})
    loss.backward()  # raised "Inference tensors cannot be saved for backward" before irreps._cached
    assert torch.isfinite(loss) and any(p.grad is not None for p in policy.network.parameters())


def test_wrist_image_is_centre_cropped_to_the_training_crop_at_inference():
    """Training crops 76 of 84 pixels at random (DemoDataset), so inference sees the centre 76 x 76: an 84-px frame
    and its centre crop give the same actions, and a differently scaled (resized) frame does not."""
    policy = randomise(tiny_policy())
    assert policy.config.image_crop == 76
    obs, noise = observation(), torch.randn(2, 16, 10)
    full = policy.predict_action(obs, noise=noise)["action"]
    cropped = dict(obs, robot0_eye_in_hand_image=obs["robot0_eye_in_hand_image"][..., 4:80, 4:80])
    torch.testing.assert_close(policy.predict_action(cropped, noise=noise)["action"], full, rtol=0, atol=1e-6)
    resized = torch.nn.functional.interpolate(obs["robot0_eye_in_hand_image"].flatten(0, 1), size=76).unflatten(0, (2, 2))
    assert not torch.allclose(policy.predict_action(dict(obs, robot0_eye_in_hand_image=resized), noise=noise)["action"],
                              full, atol=1e-4)
    with pytest.raises(ValueError, match="at least image_crop"):
        policy.predict_action(dict(obs, robot0_eye_in_hand_image=obs["robot0_eye_in_hand_image"][..., :60]))


def test_set_execution_changes_how_the_policy_runs_not_what_it_learnt():
    policy = randomise(tiny_policy())
    obs = observation()
    noise = torch.randn(2, policy.config.horizon, 10, generator=torch.Generator().manual_seed(3))
    ten = policy.predict_action(obs, noise=noise)
    policy.set_execution(n_action_steps=3)
    three = policy.predict_action(obs, noise=noise)
    assert three["action"].shape == (2, 3, 10)
    assert torch.equal(three["action_pred"], ten["action_pred"])  # the same chunk, fewer of its steps executed
    calls = []
    predict = policy.network.predict
    policy.network.predict = lambda *a: calls.append(1) or predict(*a)
    policy.set_execution(num_inference_steps=2)
    policy.predict_action(obs, noise=noise)
    assert policy.config.n_action_steps == 3 and len(calls) == 2  # two network evaluations (RF-2), not ten
    with pytest.raises(ValueError, match="exceeds horizon"):
        policy.set_execution(n_action_steps=policy.config.horizon + 1)
    policy.set_execution(noise_scale=0.0)  # x0 = 0: the same chunk every time, whatever torch's RNG draws
    torch.manual_seed(1)
    first = policy.predict_action(obs)["action_pred"]
    assert torch.equal(policy.predict_action(obs)["action_pred"], first)
    with pytest.raises(ValueError, match="noise_scale"):
        policy.set_execution(noise_scale=-0.5)



def test_n_samples_executes_the_mean_of_chunks_sampled_from_their_own_noises():
    policy = randomise(tiny_policy())
    obs, K = observation(), 3
    noise = torch.randn(2, K, policy.config.horizon, 10, generator=torch.Generator().manual_seed(4))
    singles = torch.stack([policy.predict_action(obs, noise=noise[:, k])["action_pred"] for k in range(K)], 1)
    assert (singles[..., :3].std(1) > 1e-4).any()  # the samples differ, so their mean is not any one of them
    policy.set_execution(n_samples=K)
    pred = policy.predict_action(obs, noise=noise)["action_pred"]
    mean = singles.mean(1)
    torch.testing.assert_close(pred[..., :3], mean[..., :3], rtol=0, atol=1e-5)
    torch.testing.assert_close(pred[..., 9], mean[..., 9], rtol=0, atol=1e-5)
    R = action_to_matrix(pred)[..., :3, :3].float()  # the averaged rotation columns made a rotation again
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), rtol=0, atol=1e-5)
    torch.testing.assert_close(pred[..., 3:6], torch.nn.functional.normalize(mean[..., 3:6], dim=-1), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="n_samples"):
        policy.predict_action(obs, noise=noise[:, 0])  # one chunk's noise for three samples
    with pytest.raises(ValueError, match="n_samples"):
        policy.set_execution(n_samples=0)
