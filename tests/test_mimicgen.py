"""MimicGen path with real robosuite 1.4.1 + mujoco 2.3.2: a scripted Stack demo in MimicGen's raw layout,
conversion to training data, absolute-action replay, and the evaluation runner."""

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from e3flow import mimicgen as mg

    d = tmp_path_factory.mktemp("mimicgen")
    raw, out = d / "stack_raw.hdf5", d / "stack.hdf5"
    assert mg.write_scripted_stack(raw, seeds=[0]) == 1
    res = subprocess.run([sys.executable, "-m", "e3flow", "mimicgen-convert", str(raw), str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return raw, out


def test_raw_file_has_mimicgens_layout(files):
    raw, _ = files
    with h5py.File(raw) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "Stack" and env_args["env_kwargs"]["controller_configs"]["control_delta"]
        g = f["data/demo_0"]
        T = g.attrs["num_samples"]
        assert g["actions"].shape == (T, 7) and g["states"].shape[0] == T and "<mujoco" in g.attrs["model_file"]


def test_converted_file_is_training_data(files):
    from e3flow.dataset import DemoDataset

    _, out = files
    with h5py.File(out) as f:
        g = f["data/demo_0"]
        T = g.attrs["num_samples"]
        assert g["actions"].shape == (T, 10) and g["obs/point_cloud"].shape == (T, 1024, 6)
        assert g["obs/robot0_eye_in_hand_image"].shape == (T, 84, 84, 3) and g["obs/robot0_eye_in_hand_image"].dtype == np.uint8
        cloud = g["obs/point_cloud"][0]
        assert np.isfinite(cloud).all() and cloud[:, 2].min() > 0.8  # above the table top (z = 0.8)
        R = g["actions"][:, 3:9].reshape(T, 2, 3)
        np.testing.assert_allclose(np.linalg.norm(R, axis=-1), 1.0, atol=1e-5)  # rotation columns
    sample = DemoDataset(str(out))[0]
    assert sample["action"].shape[-1] == 10 and sample["point_cloud"].shape[-2:] == (1024, 6)


def test_absolute_actions_replay_to_the_recorded_poses(files):
    from e3flow import mimicgen as mg

    raw, out = files
    with h5py.File(raw) as f:
        g = f["data/demo_0"]
        states, model, eef = g["states"][:], g.attrs["model_file"], g["obs/robot0_eef_pos"][:]
        env_args = json.loads(f["data"].attrs["env_args"])
    with h5py.File(out) as f:
        actions = f["data/demo_0/actions"][:]
    env = mg.make_env(env_args, absolute=True, cameras=())
    mg.reset_to(env, model, states[0])
    err = []
    for t, a in enumerate(actions):
        obs, *_ = env.step(mg.to_robosuite_action(a))
        err.append(np.linalg.norm(obs["robot0_eef_pos"] - eef[t]))
    print(f"absolute replay: eef error max {1000 * max(err):.2f} mm, mean {1000 * np.mean(err):.2f} mm")
    assert max(err) < 0.005 and env._check_success()


def test_runner_completes_a_short_episode(files):
    from test_policy import tiny_policy

    from e3flow.mimicgen import evaluate_robosuite

    _, out = files
    with h5py.File(out) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    torch.manual_seed(0)
    policy = tiny_policy(num_inference_steps=2).eval()
    summary = evaluate_robosuite(policy, env_args, episodes=1, max_steps=4)
    assert summary["episodes"] == 1 and summary["episodes_detail"][0]["steps"] == 4
    assert summary["success_rate"] == 0.0
