"""The DP and DP3 baselines behind the policy API: shapes, learning, checkpoints, the trainer and CLI, errors."""

import json

import h5py
import numpy as np
import pytest
import torch

from e3flow import E3FlowConfig, E3FlowPolicy
from e3flow.dataset import DemoDataset
from e3flow.model.baselines import DP3Network, DPNetwork
from e3flow.model.network import ARCHITECTURES, E3FlowNetwork, NetworkConfig, make_network
from e3flow.model.proprio import action_to_irreps, irreps_to_action
from e3flow.train import CHOICES, TrainConfig, Trainer
from test_policy import TINY, observation, randomise
from test_train import make_file

#: baseline sizes for the learning tests (a few seconds on one core)
SMALL = {"dp": dict(image_width=4, image_dim=8, spatial_keypoints=4, unet_down_dims=(16, 32), time_dim=16),
         "dp3": dict(point_mlp=(16, 32), point_dim=16, state_dim=16, unet_down_dims=(16, 32), time_dim=16)}


def baseline_obs(B=2, N=256, head=True):
    obs = observation(B=B, N=N)
    if head:
        obs["head_image"] = torch.rand(B, 2, 3, 84, 84, generator=torch.Generator().manual_seed(2))
    return obs


def small_policy(arch, method="rectified_flow", **net):
    return E3FlowPolicy(E3FlowConfig(network=NetworkConfig(architecture=arch, **{**SMALL[arch], **net}), method=method))


@pytest.mark.parametrize("arch, cls", [("dp", DPNetwork), ("dp3", DP3Network)])
def test_cpu_presets_predict_action_shapes(arch, cls):
    torch.manual_seed(0)
    policy = E3FlowPolicy(E3FlowConfig.preset("cpu", architecture=arch, method="ddim")).eval()
    assert isinstance(policy.network, cls) and policy.config.network.architecture == arch
    out = policy.predict_action(baseline_obs(B=2, N=1024))
    assert out["action"].shape == (2, 8, 10) and out["action_pred"].shape == (2, 16, 10)
    assert torch.isfinite(out["action_pred"]).all()
    # the cpu presets are sized to E3Flow's cpu preset (2.28 M parameters): within 10 %
    e3flow = sum(p.numel() for p in make_network(NetworkConfig.preset("cpu")).parameters())
    assert abs(sum(p.numel() for p in policy.network.parameters()) / e3flow - 1) < 0.1


def test_paper_presets_have_the_papers_sizes():
    dp = NetworkConfig.preset("paper", architecture="dp")
    assert (dp.image_width, dp.image_dim, dp.spatial_keypoints, dp.unet_down_dims) == (64, 64, 32, (256, 512, 1024))
    dp3 = NetworkConfig.preset("paper", architecture="dp3")
    assert (dp3.point_mlp, dp3.point_dim, dp3.state_dim, dp3.unet_down_dims) == ((64, 128, 256), 64, 64, (512, 1024, 2048))
    # DP's condition: two cameras x 64 + 11 proprioception + the base's position, per observation step
    assert make_network(NetworkConfig.preset("cpu", architecture="dp")).cond_channels == 2 * (2 * 64 + 11 + 3)


def test_dp3_reads_the_cloud_and_not_the_image_dp_reads_both_cameras():
    torch.manual_seed(0)
    obs = baseline_obs()
    x = torch.randn(2, 16, 10)
    for arch, changed, same in (("dp3", "point_cloud", "robot0_eye_in_hand_image"),
                                ("dp", "head_image", "point_cloud"), ("dp", "robot0_eye_in_hand_image", "point_cloud")):
        policy = randomise(small_policy(arch), seed=1)
        base = policy.predict_action(obs, noise=x)["action_pred"]
        for key, expect_equal in ((changed, False), (same, True)):
            other = {**obs, key: obs[key].flip(0)}  # the batch's two samples swapped in this key only
            moved = policy.predict_action(other, noise=x)["action_pred"]
            assert torch.equal(moved, base) == expect_equal, (arch, key)


@pytest.mark.parametrize("arch", ["dp", "dp3"])
def test_baselines_see_where_the_robot_base_is_when_configured(arch):
    """Centred on the gripper like E3Flow, the baselines know where the arm stands only from the base's position
    (their papers read world-frame state): moving the base alone changes the prediction, unless switched off."""
    torch.manual_seed(0)
    obs, x = baseline_obs(), torch.randn(2, 16, 10)
    moved = {**obs, "robot0_base_pos": torch.tensor([0.1, -0.2, 0.05]).expand(2, 2, 3)}
    for base_position in (True, False):
        policy = randomise(small_policy(arch, base_position=base_position), seed=1)
        same = torch.equal(policy.predict_action(obs, noise=x)["action_pred"],
                           policy.predict_action(moved, noise=x)["action_pred"])
        assert same != base_position


@pytest.mark.parametrize("arch, method", [("dp", "ddpm"), ("dp3", "ddim"), ("dp3", "rectified_flow")])
def test_tiny_training_on_one_batch_lowers_the_loss(arch, method):
    torch.manual_seed(0)
    policy = small_policy(arch, method)
    g = torch.Generator().manual_seed(3)
    obs = baseline_obs(B=8, N=128)
    batch = {**obs, "action": torch.randn(8, 16, 10, generator=g) * 0.1,
             "noise": torch.randn(8, 16, 10, generator=g), "noise_times": torch.rand(8, 3, generator=g)}
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(info["loss"])
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("arch, method", [("dp", "ddpm"), ("dp3", "ddim")])
def test_save_and_load_give_identical_predictions(arch, method, tmp_path):
    policy = randomise(small_policy(arch, method), seed=2)
    obs = baseline_obs()
    noise = torch.randn(2, 16, 10)
    step_noise = torch.randn(2, policy.config.steps, 16, 10) if method == "ddpm" else None
    before = policy.predict_action(obs, noise=noise, step_noise=step_noise)["action_pred"]
    policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["network"]["architecture"] == arch
    loaded = E3FlowPolicy.from_pretrained(tmp_path / "ckpt")
    assert isinstance(loaded.network, type(policy.network))
    after = loaded.predict_action(obs, noise=noise, step_noise=step_noise)["action_pred"]
    assert torch.equal(before, after)


def test_e3flow_predict_is_denoise_on_the_action_irreps():
    torch.manual_seed(0)
    net = E3FlowNetwork(NetworkConfig(**TINY)).eval()
    x, t, cond = torch.randn(2, 16, 10), torch.rand(2, 1), torch.randn(2, 9, net.cond_channels)
    prepared = net.prepare(cond)
    expect = irreps_to_action(net.denoise(action_to_irreps(x, 2), t, prepared=prepared))
    assert torch.equal(net.predict(x, t, prepared), expect)


def test_dp_head_image_is_required_unless_switched_off_and_checked():
    obs = baseline_obs(head=False)
    with pytest.raises(KeyError, match="head_image"):
        small_policy("dp").predict_action(obs)
    out = small_policy("dp", head_image=False).predict_action(obs)  # the wrist camera alone
    assert out["action"].shape == (2, 8, 10)
    with pytest.raises(ValueError, match="head_image"):
        small_policy("dp").predict_action({**obs, "head_image": torch.rand(2, 2, 84, 84)})
    # the other networks ignore the key
    assert small_policy("dp3").predict_action(baseline_obs())["action"].shape == (2, 8, 10)


def test_unknown_architecture_is_a_clear_error_naming_the_field():
    with pytest.raises(ValueError, match=r"NetworkConfig\.architecture .*'pointnet'"):
        NetworkConfig(architecture="pointnet")
    with pytest.raises(ValueError, match=r"NetworkConfig\.architecture"):
        E3FlowConfig.preset("cpu", architecture="pointnet")
    with pytest.raises(ValueError, match=r"TrainConfig\.architecture"):
        TrainConfig(architecture="pointnet")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        NetworkConfig.preset("huge", architecture="dp")
    assert tuple(CHOICES["architecture"]) == ARCHITECTURES


def test_cli_takes_the_architecture():
    from apps.cli import build_parser  # the CLI imports the task side: only this test needs it

    args = build_parser().parse_args(["train", "--task", "stack_blocks", "--data", "d.hdf5", "--out", "r",
                                      "--architecture", "dp3", "--method", "ddim"])
    assert args.architecture == "dp3"
    with pytest.raises(SystemExit):  # argparse's choices refuse an unknown network
        build_parser().parse_args(["train", "--task", "stack_blocks", "--data", "d", "--out", "r", "--architecture", "x"])


def test_trainer_trains_and_checkpoints_dp3(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")
    trainer = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "run"), architecture="dp3", method="ddim",
                                  batch_size=8, lr=1e-3, warmup_steps=1, max_steps=3, checkpoint_every=1))
    assert trainer.train_set.graphs is None  # E3Flow's point graphs are not computed for a baseline
    trainer.train()
    policy = E3FlowPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last")
    assert isinstance(policy.network, DP3Network) and policy.config.method == "ddim"
    assert policy.predict_action(observation(N=1024))["action"].shape == (2, 8, 10)


def add_head_images(path):
    """A head camera (T, 84, 84, 3) uint8 beside each demo's wrist image (the layout the wrist image has)."""
    with h5py.File(path, "a") as f:
        for name, g in f["data"].items():
            T = len(g["actions"])
            g.create_dataset("obs/head_image", data=np.random.default_rng(0).integers(0, 255, (T, 84, 84, 3), dtype=np.uint8))
    return path


def test_dp_trains_on_files_with_head_images_and_gets_the_crop_without_the_rotation(tmp_path):
    torch.set_num_threads(1)
    plain = make_file(tmp_path / "plain.hdf5")
    assert "head_image" not in DemoDataset(plain, head_image=True)[0]  # the key is loaded only where the file has it
    data = add_head_images(make_file(tmp_path / "d.hdf5"))
    assert "head_image" not in DemoDataset(data)[0]  # ... and only for a policy that reads it
    sample = DemoDataset(data, head_image=True)[0]
    assert sample["head_image"].shape == (2, 3, 84, 84) and 0 <= sample["head_image"].min() <= sample["head_image"].max() <= 1
    trainer = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "run"), architecture="dp", method="ddpm",
                                  batch_size=8, lr=1e-3, warmup_steps=1, max_steps=2, checkpoint_every=1))
    assert trainer.train_set.augment and trainer.train_set.max_yaw == 0  # DP's paper: random crop only
    assert trainer.train_set.head_image
    e3 = Trainer(TrainConfig(data=str(data), out=str(tmp_path / "e3"))).train_set
    assert e3.max_yaw > 0 and not e3.head_image  # E3Flow never reads the head image: not loaded for it
    trainer.train()
    policy = E3FlowPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last")
    assert isinstance(policy.network, DPNetwork)
