"""deploy/: the piper_sdk backend on python-can's virtual bus against the simulated arm, the deploy loop on the
twin (motion, parking, the watchdog), and deploy/run_piper.py --sim and --dry-run end to end."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from deploy.backends import PiperSDKBackend, TwinBackend
from deploy.ik import matrix_to_action
from deploy.loop import DeployLoop, SimClock
from deploy.sim_arm import SimulatedPiper
from envs.piper import READY_QPOS

ROOT = Path(__file__).resolve().parents[1]


def test_sdk_backend_frames_carry_the_right_ids_and_units():
    arm = SimulatedPiper("piper_test_frames", READY_QPOS)
    backend = PiperSDKBackend("piper_test_frames", virtual=True)
    try:
        backend.connect()
        backend.enable()
        time.sleep(0.05)
        assert arm.enabled.all() and arm.mode == {"ctrl_mode": 1, "move_mode": 1, "speed_percent": 100}
        assert (0x471, {"motor": 7, "flag": 2}) in arm.frames  # all motors, enable
        q = READY_QPOS + np.array([0.05, -0.04, 0.03, 0.02, -0.05, 0.1])
        for _ in range(40):  # 0.2 s at 200 Hz; the arm moves at up to 3 rad/s
            backend.command(q, 0.02)
            time.sleep(0.005)
        mdeg = [round(math.degrees(x) * 1000) for x in q]
        sent = {cid: d for cid, d in arm.frames}
        assert sent[0x155]["mdeg"] == (mdeg[0], mdeg[1]) and sent[0x156]["mdeg"] == (mdeg[2], mdeg[3])
        assert sent[0x157]["mdeg"] == (mdeg[4], mdeg[5])
        assert sent[0x159]["um"] == 40000 and sent[0x159]["code"] == 0x01  # both fingers 20 mm: 40 mm total
        time.sleep(0.2)  # the fingers close at 0.1 m/s
        state = backend.state()
        np.testing.assert_allclose(state.q, q, atol=2e-5)  # read back from 0x2A5-0x2A7 (0.001 deg)
        assert abs(state.finger - 0.02) < 1e-3 and abs(state.t - time.time()) < 0.05
    finally:
        backend.close()
        arm.close()


class ScriptedPolicy:
    """predict_action() giving chunks of fixed 10-D world poses (the loop does not care what makes them)."""

    def __init__(self, poses, n_action_steps=8):
        self.poses, self.n, self.i = np.asarray(poses), n_action_steps, 0

    def predict_action(self, obs):
        chunk = np.stack([self.poses[min(self.i + k, len(self.poses) - 1)] for k in range(self.n)])
        self.i += self.n
        return {"action": torch.from_numpy(chunk)[None]}


def twin_loop(env, policy, backend=None):
    from deploy.run_piper import twin_observer

    backend = backend or TwinBackend(env)
    u = env.unwrapped
    return DeployLoop(policy, backend, twin_observer(env), clock=SimClock(backend),
                      base_from_world=np.linalg.inv(u.base_pose.to_transformation_matrix()))


@pytest.fixture(scope="module")
def env():
    e = gym.make("StackBlocks-v1", action_mode="joint")
    yield e
    e.close()


def test_loop_moves_the_twin_along_the_chunks_and_parks(env):
    env.reset(seed=0)
    T0 = env.unwrapped.tcp_matrix()
    poses = []
    for s in np.linspace(0, 1, 16):  # 3 cm towards the robot's left in 1.6 s, gripper closing
        T = T0.copy()
        T[1, 3] += 0.03 * s
        poses.append(matrix_to_action(T, 0.035 - 0.02 * s))
    loop = twin_loop(env, ScriptedPolicy(poses + [poses[-1]] * 8))
    loop.park = lambda: None  # look at where the chunks left the arm, before parking
    result = loop.run(max_steps=24)
    assert result.stopped_by == "" and result.steps == 24 and not result.refused_chunks
    np.testing.assert_allclose(env.unwrapped.tcp_matrix()[:3, 3], poses[-1][:3], atol=3e-3)
    finger = float(env.unwrapped.agent.robot.get_qpos()[0, 6])
    assert abs(finger - 0.015) < 2e-3


def test_unreachable_chunk_is_refused_and_the_arm_parks(env):
    env.reset(seed=0)
    far = matrix_to_action(np.array([[1, 0, 0, 1.5], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1.0]]), 0.03)
    result = twin_loop(env, ScriptedPolicy([far])).run(max_steps=3)
    assert len(result.refused_chunks) == 3 and "unreachable" in result.refused_chunks[0][1]
    assert result.parked and result.stopped_by == ""
    np.testing.assert_allclose(env.unwrapped.agent.robot.get_qpos()[0, :6].numpy(), READY_QPOS, atol=0.02)


class FrozenFeedback(TwinBackend):
    """The twin, but its joint feedback stops updating after ``n`` reads (a cable pulled out)."""

    def __init__(self, env, n):
        super().__init__(env)
        self.n, self.reads = n, 0

    def state(self):
        s = super().state()
        self.reads += 1
        if self.reads > self.n:
            s.t = self.frozen_t
        else:
            self.frozen_t = s.t
        return s


def test_stale_feedback_stops_the_loop_and_it_still_parks(env):
    env.reset(seed=0)
    T0 = env.unwrapped.tcp_matrix()
    policy = ScriptedPolicy([matrix_to_action(T0, 0.035)])
    result = twin_loop(env, policy, FrozenFeedback(env, 30)).run(max_steps=20)
    assert result.stopped_by.startswith("SafetyError: stale joint feedback") and result.parked
    assert result.steps < 20


def test_failed_parking_quick_stops_and_leaves_the_motors_on(env):
    env.reset(seed=0)
    T0 = env.unwrapped.tcp_matrix()
    backend = TwinBackend(env)
    disabled = []
    backend.disable = lambda: disabled.append(True)
    loop = twin_loop(env, ScriptedPolicy([matrix_to_action(T0, 0.035)]), backend)
    loop.park_qpos = np.array([0.0, 1.6369, -1.1959, 0.0, 1.2171, 5.0])  # J6 beyond its limit: parking must fail
    result = loop.run(max_steps=2)
    assert not result.parked and "parking failed: SafetyError: joint6" in result.stopped_by
    assert getattr(backend, "stopped", False) and not disabled and "motors left enabled" in result.stopped_by


def tiny_checkpoint(path):
    from test_policy import tiny_policy

    torch.manual_seed(0)
    tiny_policy(num_inference_steps=2).save_pretrained(path)


@pytest.mark.parametrize("mode", [["--sim", "StackBlocks-v1"], ["--dry-run"]])
def test_run_piper_runs_a_short_episode_and_fails_when_every_chunk_is_refused(tmp_path, mode):
    """The random-weight tiny checkpoint asks for poses far out of reach: every chunk is refused, the arm holds
    and parks, and the run says so and exits 1 (the plumbing, not the policy)."""
    tiny_checkpoint(tmp_path / "ckpt")
    res = subprocess.run([sys.executable, "deploy/run_piper.py", "--checkpoint", str(tmp_path / "ckpt"), *mode,
                          "--max-steps", "3"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["steps"] >= 3 and summary["parked"] and summary["stopped_by"] == "", res.stderr[-3000:]
    assert summary["mode"] == ("sim" if "--sim" in mode else "dry-run")
    assert summary["refused_chunks"] == summary["chunks"] == 3
    assert res.returncode == 1 and "every chunk was refused (3 of 3)" in res.stderr


def test_the_real_arm_is_not_moved_without_confirmation(tmp_path):
    tiny_checkpoint(tmp_path / "ckpt")
    (tmp_path / "rig.json").write_text("{}")
    res = subprocess.run([sys.executable, "deploy/run_piper.py", "--checkpoint", str(tmp_path / "ckpt"), "--can",
                          "can_absent", "--cameras", str(tmp_path / "rig.json")], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert res.returncode != 0 and "without confirmation" in res.stderr and "--yes" in res.stderr
