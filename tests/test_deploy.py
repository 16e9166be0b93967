"""deploy/: the piper_sdk backend on python-can's virtual bus against the simulated arm, the deploy loop on the
twin (motion, parking, the watchdog), and deploy/run_piper.py --sim and --dry-run end to end."""

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from contract.actions import matrix_to_action
from deploy.backends import PiperSDKBackend, TwinBackend
from deploy.loop import PARK_TOLERANCE, DeployLoop, SimClock, WallClock
from deploy.safety import SafetyLayer, SafetyLimits
from deploy.sim_arm import SimulatedPiper
from envs.experts import run_expert
from robots.piper import FINGER_OPEN, FINGER_SQUEEZE, READY_QPOS
from robots.piper.kinematics import PiperIK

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


def twin_loop(env, policy, backend=None, loop_class=DeployLoop, **kwargs):
    from deploy.run_piper import twin_observer

    backend = backend or TwinBackend(env)
    u = env.unwrapped
    observe = twin_observer(env) if u.obs_mode != "none" else dict  # replayed demos need no observation
    return loop_class(policy, backend, observe, clock=SimClock(backend),
                      base_from_world=np.linalg.inv(u.base_pose.to_transformation_matrix()),
                      is_success=lambda: bool(u.evaluate()["success"][0]), **kwargs)


class RecordingTwin(TwinBackend):
    """The twin, keeping every sent (joints, finger) and whether the motors were disabled or quick-stopped."""

    def __init__(self, env):
        super().__init__(env)
        self.sent, self.disabled, self.stopped = [], False, False

    def command(self, q, finger):
        self.sent.append((np.array(q), finger))
        super().command(q, finger)

    def disable(self):
        self.disabled = True

    def emergency_stop(self):
        self.stopped = True


class WatchedLoop(DeployLoop):
    """Records how far the commanded joints leave, per joint, the range of each executed chunk's waypoints, the
    joints it started from and the previous chunk's last waypoint (where the arm may still be heading)."""

    excursion = 0.0

    def _execute(self, q_waypoints, fingers, result, max_steps):
        n0 = len(self.backend.sent)
        span = np.vstack([self.q_cmd, getattr(self, "last_waypoint", self.q_cmd), q_waypoints])
        try:
            super()._execute(q_waypoints, fingers, result, max_steps)
        finally:
            self.last_waypoint = q_waypoints[-1]
            sent = np.array([q for q, _ in self.backend.sent[n0:]]).reshape(-1, 6)
            self.excursion = max(self.excursion, (span.min(0) - sent).max(initial=0), (sent - span.max(0)).max(initial=0))


HULL_MARGIN = 0.01  # rad; measured up to 5e-3 over 12 demos of the four tasks (ruckig's time synchronisation)
TASKS = ["StackBlocks-v1", "StoringToys-v1", "BottlePlace-v1", "Assembly-v1"]


@pytest.fixture(scope="module")
def expert_demos():
    """Fresh expert demonstrations, env id -> [(seed, actions (T, 10))] (seeds the experts solve)."""
    demos = {}
    for env_id in TASKS:
        e = gym.make(env_id, obs_mode="none")
        demos[env_id] = []
        for seed in (100, 101):
            success, actions = run_expert(e, seed)
            assert success, f"the {env_id} expert fails seed {seed}"
            demos[env_id].append((seed, np.array(actions, float)))
        e.close()
    return demos


@pytest.mark.parametrize("env_id", TASKS)
def test_expert_demos_run_through_the_deploy_loop_and_succeed_on_the_twin(expert_demos, env_id):
    """The demos' own actions as the policy, in chunks of 8, through IK -> smoother -> safety -> twin: no refusal,
    no safety stop, success; the commands stay inside each chunk's range; then the arm parks from where the task
    left it, every parking tick inside the limits, and only then are the motors disabled."""
    e = gym.make(env_id, action_mode="joint", obs_mode="none")
    lo, hi = PiperIK().limits.numpy().T
    for seed, actions in expert_demos[env_id]:
        e.reset(seed=seed)
        backend = RecordingTwin(e)
        loop = twin_loop(e, ScriptedPolicy(actions), backend, loop_class=WatchedLoop)
        result = loop.run(max_steps=len(actions) + 40)
        assert result.stopped_by == "" and not result.refused_chunks, (seed, result)
        assert result.success, seed
        assert loop.excursion <= HULL_MARGIN, (seed, loop.excursion)
        sent = np.array([q for q, _ in backend.sent])
        assert np.all(sent >= lo) and np.all(sent <= hi)
        assert np.abs(sent[-1] - READY_QPOS).max() < 1e-4 and backend.disabled and not backend.stopped
        assert np.abs(backend.state().q - READY_QPOS).max() <= PARK_TOLERANCE
    e.close()


def test_an_expert_demo_runs_on_the_simulated_arm(expert_demos):
    """The --dry-run path: piper_sdk over the virtual CAN bus, the simulated arm, real time."""
    seed, actions = expert_demos["StackBlocks-v1"][0]
    arm = SimulatedPiper("piper_test_demo", READY_QPOS)
    # The simulated arm shares this process's GIL and the CI machine's two shared cores: CI once saw a 68 ms gap
    # in its feedback (the machine at 50% steal), a stall of the test machine, not of the loop. The 50 ms limit
    # itself is test_stale_feedback_stops_the_loop_and_it_still_parks's.
    safety = SafetyLayer.for_piper(stale_feedback_s=0.25)
    try:
        loop = DeployLoop(ScriptedPolicy(actions), PiperSDKBackend("piper_test_demo", virtual=True), dict,
                          clock=WallClock(), safety=safety)
        result = loop.run(max_steps=len(actions))
        assert result.stopped_by == "" and not result.refused_chunks and result.steps == len(actions)
        assert result.parked and not arm.enabled.any()  # parked, then disabled
        assert np.abs(arm.q - READY_QPOS).max() <= PARK_TOLERANCE
    finally:
        arm.close()


class FrozenPiper(SimulatedPiper):
    """The simulated arm with its joints stuck (a jam), still reporting them at 200 Hz."""

    def _step(self):
        q = self.q.copy()
        super()._step()
        self.q = q


def test_a_jammed_arm_is_not_disabled_away_from_the_park_pose():
    start = READY_QPOS + np.array([0.18, 0, 0, 0, 0, 0])
    arm = FrozenPiper("piper_test_jam", start)
    backend = PiperSDKBackend("piper_test_jam", virtual=True)
    stops = []
    backend.emergency_stop = lambda: stops.append(True)
    try:
        result = DeployLoop(ScriptedPolicy([]), backend, dict, clock=WallClock()).run(max_steps=0)
        assert not result.parked and "parking failed: SafetyError" in result.stopped_by
        assert stops and arm.enabled.all() and "motors left enabled" in result.stopped_by
    finally:
        arm.close()


def test_a_refused_tick_leaves_the_smoother_at_rest_at_the_last_sent_target(env):
    """joint1 may not pass READY + 0.02 rad: a chunk turning it 0.1 rad is stopped there, and parking starts from
    the last target that was sent, at rest (it used to start from the refused state and fail)."""
    env.reset(seed=0)
    ik = PiperIK()
    T = ik.forward(READY_QPOS + np.array([0.1, 0, 0, 0, 0, 0]))
    lo, hi = ik.limits.numpy().T
    hi[0] = READY_QPOS[0] + 0.02
    safety = SafetyLayer(SafetyLimits(tuple(lo), tuple(hi), stale_feedback_s=0.15), lambda q: ik.forward(q))
    backend = RecordingTwin(env)
    loop = twin_loop(env, ScriptedPolicy([matrix_to_action(T, FINGER_OPEN)]), backend, safety=safety)
    park, at_park = loop.park, []
    loop.park = lambda: (at_park.append((*loop.smoother.state, backend.sent[-1][0])), park())
    result = loop.run(max_steps=8)
    assert result.stopped_by.startswith("SafetyError: joint1 target") and result.parked and backend.disabled
    q, dq, ddq, last_sent = at_park[0]
    np.testing.assert_array_equal(q, last_sent)
    assert q[0] <= hi[0] and np.abs(dq).max() == 0 and np.abs(ddq).max() == 0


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


def test_a_chunk_past_the_edge_of_reach_is_executed_at_the_nearest_reachable_poses(env):
    """The twin's rule on the deploy path (PiperIK.solve_nearest): poses 3 cm past the edge of reach are projected
    onto the nearest reachable ones (2 mm / 2 deg off) and executed, not refused."""
    env.reset(seed=1)
    T0 = env.unwrapped.tcp_matrix()
    start, beyond = np.array([0.28, 0.22, 0.08]), np.array([0.28, 0.3057, 0.08])
    poses = []
    for s in np.linspace(0, 1, 16):
        T = T0.copy()
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * start
        poses.append(matrix_to_action(T, 0.03))
    T[:3, 3] = beyond
    loop = twin_loop(env, ScriptedPolicy(poses + [matrix_to_action(T, 0.03)] * 16))
    loop.park = lambda: None
    result = loop.run(max_steps=32)
    assert result.stopped_by == "" and result.steps == 32 and not result.refused_chunks and not result.held_poses
    assert result.projected_poses and min(result.projected_poses) >= 16
    assert np.linalg.norm(env.unwrapped.tcp_matrix()[:3, 3] - beyond) < 6e-3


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


class InterruptedPolicy(ScriptedPolicy):
    """Ctrl-C while thinking about the second chunk, after one chunk moved the arm away from the park pose."""

    def predict_action(self, obs):
        if self.i:
            raise KeyboardInterrupt
        return super().predict_action(obs)


def sideways_poses(env, metres=0.04, finger=0.02, n=8):
    T0 = env.unwrapped.tcp_matrix()
    poses = []
    for s in np.linspace(0, 1, n):
        T = T0.copy()
        T[1, 3] += metres * s
        poses.append(matrix_to_action(T, finger))
    return poses


def test_a_second_ctrl_c_while_parking_cannot_skip_the_disable(env):
    env.reset(seed=0)
    backend = RecordingTwin(env)
    command = backend.command

    def command_and_interrupt(q, finger):  # the second Ctrl-C, in the middle of parking
        command(q, finger)
        if len(backend.sent) == 8 * 20 + 10:
            signal.raise_signal(signal.SIGINT)

    backend.command = command_and_interrupt
    result = twin_loop(env, InterruptedPolicy(sideways_poses(env)), backend).run(max_steps=20)
    assert result.stopped_by.startswith("KeyboardInterrupt") and result.parked and backend.disabled
    assert len(backend.sent) > 8 * 20 + 10 and not backend.stopped


class FailingEnable(RecordingTwin):
    def enable(self):
        raise TimeoutError("the arm's motors did not report enabled within 5 s")


def test_a_failed_enable_gets_the_same_cleanup(env):
    env.reset(seed=0)
    backend = FailingEnable(env)
    result = twin_loop(env, ScriptedPolicy(sideways_poses(env)), backend).run(max_steps=8)
    assert result.stopped_by.startswith("TimeoutError") and result.steps == 0
    assert result.parked and backend.disabled and not backend.stopped


def test_gripper_commands_are_clamped_and_a_non_finite_chunk_stops_the_run(env):
    env.reset(seed=0)
    poses = sideways_poses(env, metres=0.0)
    poses[2][9], poses[5][9] = 0.5, -0.3  # far outside [-0.005, 0.035]
    backend = RecordingTwin(env)
    result = twin_loop(env, ScriptedPolicy(poses), backend).run(max_steps=8)
    fingers = [f for _, f in backend.sent]
    assert result.stopped_by == "" and min(fingers) == FINGER_SQUEEZE and max(fingers) == FINGER_OPEN
    poses[3][0] = np.nan
    result = twin_loop(env, ScriptedPolicy(poses), RecordingTwin(env)).run(max_steps=8)
    assert result.stopped_by.startswith("SafetyError: the policy's action 3 at step 0 is not finite")
    assert result.parked and result.steps == 0
