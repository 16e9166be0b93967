"""MimicGen path with real robosuite 1.4.1 + mujoco 2.3.2: a scripted Stack demo in MimicGen's raw layout (the
gripper turns and tilts on the way), conversion to training data, absolute-action replay to the recorded poses,
and the evaluation runner replaying the converted actions to success."""

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from mimicgen_fixture import write_scripted_stack
from test_policy import tiny_policy

from e3flow.dataset import DemoDataset
from envs import mimicgen as mg

ROOT = Path(__file__).resolve().parents[1]
SEED = 0  # the demo's, and the runner's episode seed: the runner then starts where the demo started


def angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angles between unit quaternions (..., 4), in degrees."""
    return np.degrees(2 * np.arccos(np.clip(np.abs((q1 * q2).sum(-1)), 0, 1)))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("mimicgen")
    raw, out = d / "stack_raw.hdf5", d / "stack.hdf5"
    assert write_scripted_stack(raw, seeds=[SEED]) == 1
    res = subprocess.run([sys.executable, "-m", "apps", "mimicgen-convert", str(raw), str(out)], cwd=ROOT,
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
        quat = g["obs/robot0_eef_quat"][:]
        assert angle_deg(quat, quat[0]).max() > 40  # the demo rotates the gripper (turned 45, tilted 15 deg)


def test_converted_file_is_training_data(files):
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
    raw, out = files
    with h5py.File(raw) as f:
        g = f["data/demo_0"]
        states, model = g["states"][:], g.attrs["model_file"]
        eef, quat = g["obs/robot0_eef_pos"][:], g["obs/robot0_eef_quat"][:]
        env_args = json.loads(f["data"].attrs["env_args"])
    with h5py.File(out) as f:
        actions = f["data/demo_0/actions"][:]
    env = mg.make_env(env_args, absolute=True, cameras=())
    mg.reset_to(env, model, states[0])
    pos_err, rot_err = [], []
    for t, a in enumerate(actions):
        obs, *_ = env.step(mg.to_robosuite_action(a))
        pos_err.append(np.linalg.norm(obs["robot0_eef_pos"] - eef[t]))
        rot_err.append(angle_deg(obs["robot0_eef_quat"], quat[t]))
    print(f"absolute replay: eef error max {1000 * max(pos_err):.2f} mm, {max(rot_err):.2f} deg")
    assert max(pos_err) < 0.005 and max(rot_err) < 0.5 and env._check_success()


def test_runner_replays_the_converted_actions_to_success(files):
    """evaluate_robosuite with a policy whose chunks are the converted file's actions, 8 at a time: it succeeds, and
    the gripper orientation it observes at each chunk is the demo's at that step."""
    raw, out = files
    with h5py.File(raw) as f:
        quat = f["data/demo_0/obs/robot0_eef_quat"][:]  # after each step
    with h5py.File(out) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        actions = torch.from_numpy(f["data/demo_0/actions"][:])
    policy = tiny_policy()
    n = policy.config.n_action_steps
    chunks, seen = iter(actions.split(n)), []

    def replay(obs):
        seen.append(obs["robot0_eef_quat"][0, -1].numpy())  # the latest observation
        return {"action": next(chunks)[None]}

    policy.predict_action = replay
    summary = mg.evaluate_robosuite(policy, env_args, episodes=1, max_steps=len(actions), seed0=SEED)
    err = angle_deg(np.stack(seen[1:]), quat[n * np.arange(1, len(seen)) - 1])
    print(f"runner replay: {summary['episodes_detail'][0]['steps']} of {len(actions)} steps, {err.max():.2f} deg")
    assert summary["success_rate"] == 1.0 and err.max() < 0.5
