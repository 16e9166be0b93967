"""deploy/record.py on python-can's virtual bus: a simulated leader replays a scripted expert's joints, a simulated
follower reports feedback, piper_sdk reads both, the twin renders the cameras; the operator's keys are scripted.
Also deploy/run_piper.py --record, a SIGINT to a recording subprocess, and e3flow training on a recorded file."""

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

import envs  # noqa: F401
from contract.actions import matrix_to_action
from deploy import record
from deploy.record import PairReader, QueueKeys, Recorder, StreamKeys, TwinCameras, Track
from deploy.sim_arm import JOINT_CTRL, SimulatedLeader, SimulatedPiper
from e3flow.demo_file import EpisodeParts
from e3flow.errors import run_main
from robots.piper.kinematics import PiperIK

ROOT = Path(__file__).resolve().parents[1]
FRAMES = (30, 20)  # frames of the two kept episodes (3 s and 2 s at 10 Hz)
OFFSET = np.array([0.08, 0, 0, 0, 0, 0])  # rad: the follower sits this far from the leader (its tcp ~2.5 cm away)


class OffsetFollower(SimulatedPiper):
    """The follower, holding joint1 OFFSET away from the leader's command, logging (time, q, opening) as it
    reports them (what the recorder must have read)."""

    def __init__(self, *a, **kw):
        self.log = []
        super().__init__(*a, **kw)

    def _handle(self, msg):
        super()._handle(msg)
        if msg.arbitration_id == JOINT_CTRL[0]:
            self.q_target[:2] += OFFSET[:2]

    def _step(self):
        super()._step()
        self.log.append((self.t_step, self.q.copy(), self.opening))


def at(log_t, values, t):
    """values (N, D) logged at log_t (N,), linearly interpolated at times t (T,) -> (T, D)."""
    values = np.asarray(values, float).reshape(len(log_t), -1)
    return np.stack([np.interp(t, log_t, values[:, j]) for j in range(values.shape[1])], -1)


def from_bus(recorded, log_t, log_v, t, t_near, atol):
    """(T,) bool: each recorded row (T, D) is the bus's value at the frame's time t (interpolated between the logged
    samples) or the bus sample at t_near, the recorder's nearest (taken across a gap in the stream, or when no later
    sample had arrived yet: a starved thread on a loaded machine)."""
    log_v = np.asarray(log_v, float).reshape(len(log_t), -1)
    recorded = np.asarray(recorded, float).reshape(len(t), -1)
    k = np.searchsorted(log_t, t_near)
    assert np.array_equal(log_t[k], t_near)  # the recorder's samples are the bus's, at their own timestamps
    interpolated = np.abs(recorded - at(log_t, log_v, t)).max(1) <= atol
    print(f"{interpolated.mean():.0%} of the frames interpolated")
    return interpolated | (np.abs(recorded - log_v[k]).max(1) <= atol)


def previous(values):
    """Each tick's value of the tick before (the first repeated)."""
    return np.r_[values[:1], values[:-1]]


@pytest.fixture(scope="module")
def leader_path():
    """A demo-like leader motion: the StackBlocks expert's joint targets and finger commands (seed 0)."""
    times, q, opening = record.expert_leader_trajectory("stack_blocks", 0)
    assert len(times) > 50 and np.ptp(q, axis=0).max() > 0.3  # it moves (a reach and a grasp), not a twitch
    return times, q, opening


def operator(recorder, keys, plan):
    """The operator in a thread, acting on what the recorder does (not on the clock, so that a slow machine only
    makes it slower): plan = [(key, frames the episode must have first, or None), ...]; a start key is pressed
    again until an episode is recording (an arm's thread may not have run yet)."""

    def run():
        for key, frames in plan:
            if frames is not None:
                while recorder.episode is None or len(recorder.episode) < frames:
                    time.sleep(0.05)
            keys.press(key)
            if key in ("s", " "):
                while recorder.episode is None:
                    time.sleep(1.0)
                    if recorder.episode is None:
                        keys.press(key)
            elif key in ("y", "n", "d"):
                while recorder.episode is not None:  # saved (or discarded) before the next key
                    time.sleep(0.05)

    threading.Thread(target=run, daemon=True).start()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, leader_path):
    """Three episodes through the recorder: kept as a success (FRAMES[0] frames), kept as a failure (FRAMES[1],
    started and stopped with Space and Enter, the pedal's keys), discarded; then quit. -> (file, follower, leader)."""
    out = tmp_path_factory.mktemp("record") / "real_stack_blocks.hdf5"
    channel = "record_test_pair"
    times, q, opening = leader_path
    follower = OffsetFollower(channel, q[0] + OFFSET, opening[0], enabled=True)
    leader = SimulatedLeader(channel, times, q, opening)
    reader = PairReader(channel, virtual=True)
    env = gym.make("StackBlocks-v1")
    try:
        reader.connect()
        env.reset(seed=0)
        cameras = TwinCameras(env, reader.follower)
        parts = EpisodeParts(out, {"test": 1})
        keys = QueueKeys()
        recorder = Recorder(reader, cameras, keys, parts)
        operator(recorder, keys, [("s", None), ("k", FRAMES[0]), ("y", None), (" ", None), ("\n", FRAMES[1]),
                                  ("n", None), ("s", None), ("d", 5), ("q", None)])
        summary = recorder.run()
        args = argparse.Namespace(task="stack_blocks", dry_run=True, cameras=None, camera_latency_ms=0.0)
        parts.write(record.env_args(args, None, cameras, reader))
    finally:
        for thing in (reader, leader, follower):
            thing.close()
        env.close()
    assert summary == {"episodes": 2, "successful": 1, "interrupted": False}
    return out, follower, leader


def test_the_file_holds_the_kept_episodes_with_their_labels(recorded):
    out, _, _ = recorded
    assert not out.with_name(out.name + ".parts").exists()
    with h5py.File(out) as f:
        assert list(f["data"]) == ["demo_0", "demo_1"]  # the discarded episode is not there
        assert [bool(f["data"][n].attrs["success"]) for n in f["data"]] == [True, False]
        assert list(f["mask/train"][:]) == [b"demo_0"] and list(f["mask/failure"][:]) == [b"demo_1"]
        meta = json.loads(f["data"].attrs["env_args"])
        assert meta["real"] is False and meta["type"] == "piper_dry_run" and meta["rig_file"] is None
        assert "interpolation" in meta["alignment"]["method"] and meta["alignment"]["rate_hz"] == 10
        for name, frames in zip(("demo_0", "demo_1"), FRAMES):
            g = f["data"][name]
            T = g.attrs["num_samples"]
            assert frames <= T <= 3 * frames  # the operator's key comes a step or a few later
            assert g["actions"].shape == (T, 10) and g["obs/point_cloud"].shape == (T, 1024, 6)
            assert g["obs/robot0_eye_in_hand_image"].shape == (T, 84, 84, 3) and g["rig/leader_q"].shape == (T, 6)
            # 10 Hz slots: every 0.1 s between the first and the last frame is a frame or a counted drop (a slow
            # step delays the next one; whole missed slots count as dropped)
            slots = T - 1 + g.attrs["dropped_frames"]
            assert slots >= 10 * g.attrs["duration_s"] - 3, (name, T, g.attrs["dropped_frames"])
            print(name, T, "frames,", g.attrs["dropped_frames"], "dropped in", g.attrs["duration_s"], "s")


def test_timestamps_are_monotonic_and_aligned(recorded):
    out, _, _ = recorded
    with h5py.File(out) as f:
        for g in f["data"].values():
            t = g["rig/t_camera"][:]
            assert np.all(np.diff(t) > 0)
            for arm in ("leader", "follower"):  # the CAN sample nearest to each frame: within the recorder's bound
                assert np.all(np.diff(g[f"rig/t_{arm}"][:]) > 0)
                assert np.abs(g[f"rig/t_{arm}"][:] - t).max() <= record.CAN_STALE_S, arm
                # and on a machine that keeps up, within a 200 Hz period for most frames
                print(arm, "median |t_can - t_camera| ms", 1e3 * np.median(np.abs(g[f"rig/t_{arm}"][:] - t)))


def columns(log) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A simulated arm's (time, q (6,), opening) entries -> times (N,), joints (N, 6), openings (N,)."""
    return tuple(np.array([entry[i] for entry in log]) for i in range(3))


def test_actions_are_the_leaders_commanded_pose(recorded):
    """actions == FK of the joints the leader put on the bus at each frame's time (interpolated between its 200 Hz
    frame sets as the recorder does: the same samples, so only float rounding is allowed: 1e-6 rad, 1e-5 m, 1e-5 of a
    rotation column), and its finger command."""
    out, _, leader = recorded
    ik = PiperIK()
    sent_t, sent_q, sent_open = columns(leader.sent)
    with h5py.File(out) as f:
        for g in f["data"].values():
            t, t_near, actions = g["rig/t_camera"][:], g["rig/t_leader"][:], g["actions"][:]
            lq, lf = g["rig/leader_q"][:], g["rig/leader_finger"][:]
            assert from_bus(lq, sent_t, sent_q, t, t_near, 1e-6).all()
            # the gripper value is the latest 0x159 when the joint set completes (0x157): the tick before's
            assert from_bus(2 * lf, sent_t, previous(sent_open), t, t_near, 1e-6).all()
            np.testing.assert_allclose(actions, matrix_to_action(ik.forward(lq), lf), atol=1e-5)  # float32 file
            near = matrix_to_action(ik.forward(at(sent_t, sent_q, t)), 0 * t)
            np.testing.assert_allclose(actions[:, :3], near[:, :3], atol=0.01)  # every frame near the command
            assert np.ptp(actions[:, :3], axis=0).max() > 0.01  # the leader moved during the episode


def test_observations_come_from_the_follower(recorded):
    """eef pose and fingers are the follower's (FK of the joints it reported), 2.5 cm from the leader's command."""
    out, follower, _ = recorded
    ik = PiperIK()
    log_t, log_q, log_open = columns(follower.log)
    with h5py.File(out) as f:
        for g in f["data"].values():
            t, t_near = g["rig/t_camera"][:], g["rig/t_follower"][:]
            fq, ff = g["rig/follower_q"][:], g["rig/follower_finger"][:]
            assert from_bus(fq, log_t, log_q, t, t_near, 2e-5).all()  # 0.001 deg quantisation on the wire
            assert from_bus(2 * ff, log_t, previous(log_open), t, t_near, 2e-6).all()  # 0x2A8 after 0x2A7
            np.testing.assert_allclose(g["obs/robot0_eef_pos"][:], ik.forward(fq)[:, :3, 3], atol=1e-6)
            np.testing.assert_allclose(g["obs/robot0_gripper_qpos"][:], np.stack([ff, ff], 1), atol=1e-7)
            # never the leader's pose (the offset; the follower's lag moves it, more so on a loaded machine)
            dist = np.linalg.norm(g["obs/robot0_eef_pos"][:] - g["actions"][:, :3], axis=1)
            assert dist.min() > 0.002 and np.median(dist) > 0.015, dist


def test_e3flow_trains_on_a_recorded_file(recorded, tmp_path):
    import torch

    from e3flow.train import Trainer, TrainConfig

    torch.set_num_threads(1)
    out, _, _ = recorded
    trainer = Trainer(TrainConfig(task="stack_blocks", data=str(out), out=str(tmp_path / "run"), batch_size=2,
                                  max_steps=2, warmup_steps=1, epochs=1, augment=False, valid_every=0))
    trainer.train()
    assert trainer.step == 2
    lines = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert lines and all(np.isfinite(line["loss"]) for line in lines if "loss" in line)


def test_track_interpolates_and_refuses_stale_samples():
    tr = Track("arm")
    for k in range(5):
        tr.add(10.0 + 0.005 * k, np.full(7, float(k)))
    v, t_near = tr.at(10.0075, wait_s=0)
    np.testing.assert_allclose(v, 1.5)
    assert t_near == pytest.approx(10.005)
    assert tr.at(10.02 + record.CAN_STALE_S + 0.001, wait_s=0) is None  # the arm went silent
    assert tr.at(9.9, wait_s=0) is None
    tr.add(10.5, np.zeros(7))
    assert tr.at(10.25, wait_s=0) is None  # a 0.48 s gap: neither side is near
    v, t_near = tr.at(10.03, wait_s=0)  # near one side of the gap: that sample, not a blend across the gap
    np.testing.assert_allclose(v, 4.0)
    assert t_near == pytest.approx(10.02)


def test_keys_from_a_stream_and_the_pedal():
    import io

    keys = StreamKeys(io.StringIO("s\n\nK\nx\nd\nq\n"))
    got = [keys.wait(timeout=2) for _ in range(5)]
    assert got == ["start", "toggle", "keep", "discard", "quit"]  # "x" means nothing


def refused(capsys, *args) -> str:
    assert run_main(record.main, ["--task", "stack_blocks", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_bad_input_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "a.hdf5"
    assert "the real rig needs --cameras FILE" in refused(capsys, "--out", str(out))
    assert f"camera file {tmp_path / 'rig.json'} does not exist" in refused(
        capsys, "--out", str(out), "--cameras", str(tmp_path / "rig.json"))
    out.write_bytes(b"keep me")
    assert "exists; pass --append" in refused(capsys, "--out", str(out), "--dry-run")
    assert out.read_bytes() == b"keep me"
    assert "--num-demos must be >= 1, got 0" in refused(capsys, "--out", str(tmp_path / "b.hdf5"), "--dry-run",
                                                        "--num-demos", "0")


def default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def test_sigint_mid_episode_leaves_a_readable_file_with_the_finished_episodes(tmp_path):
    out = tmp_path / "real.hdf5"
    # Ctrl-C at a terminal reaches a process whose SIGINT is at its default and unblocked. A test run started in
    # the background (`cmd &` in a script) inherits SIGINT ignored, and exec keeps that, so the child would record
    # on: reset it in the child, as a terminal would find it. -X faulthandler: a hang is answered with SIGABRT,
    # which dumps every thread's stack.
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "deploy/record.py", "--task", "stack_blocks",
                             "--dry-run", "--out", str(out)], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, bufsize=1,
                            preexec_fn=default_sigint)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()

    def wait_for(text, timeout=900):  # generous: on a loaded machine the start-up alone takes minutes
        deadline = time.time() + timeout
        while not any(text in line for line in lines):
            assert time.time() < deadline and proc.poll() is None, f"no {text!r} in:\n{''.join(lines)[-3000:]}"
            time.sleep(0.05)

    def send(text):
        proc.stdin.write(text)
        proc.stdin.flush()

    try:
        wait_for("episodes recorded so far")
        send("s\n")
        wait_for("episode 0 |   1.")  # a second of recording
        send("k\ny\n")
        wait_for("episode 0 saved (success)")
        send("s\n")
        wait_for("episode 1 |")
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            time.sleep(5)
            pytest.fail("no exit 60 s after SIGINT; the threads' stacks:\n" + "".join(lines)[-8000:])
        stdout = proc.stdout.read()
        reader.join(timeout=10)
    finally:
        proc.kill()
    err = "".join(lines)
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted: episode 1 in progress discarded" in err
    assert json.loads(stdout.strip().splitlines()[-1])["episodes"] == 1
    assert not out.with_name(out.name + ".parts").exists() and not out.with_name(out.name + ".lock").exists()
    with h5py.File(out) as f:
        assert list(f["data"]) == ["demo_0"] and f["data/demo_0"].attrs["num_samples"] >= 5
        assert f["data/demo_0/obs/point_cloud"].shape[1:] == (1024, 6)


def test_run_piper_records_the_policys_episode_and_keeps_earlier_ones(tmp_path):
    """--sim with the random tiny checkpoint (every chunk refused, as in tests/test_deploy.py): the episode is added
    after the file's existing one, with its observations, chunks, refusals and executed joints."""
    from test_deploy import tiny_checkpoint

    tiny_checkpoint(tmp_path / "ckpt")
    out = tmp_path / "rollouts.hdf5"
    earlier = EpisodeParts(out, {"kind": "policy rollouts"})
    T = 2
    earlier.save({"success": True, "mode": "sim"}, actions=np.zeros((T, 10), np.float32),
                 point_cloud=np.zeros((T, 1024, 6), np.float32),
                 robot0_eye_in_hand_image=np.zeros((T, 84, 84, 3), np.uint8),
                 robot0_eef_pos=np.zeros((T, 3)), robot0_eef_quat=np.tile([0, 0, 0, 1.0], (T, 1)),
                 robot0_gripper_qpos=np.zeros((T, 2)), **{"rollout/marker": np.arange(3)})
    earlier.write({"type": "piper_rollout"})
    res = subprocess.run([sys.executable, "deploy/run_piper.py", "--checkpoint", str(tmp_path / "ckpt"), "--sim",
                          "StackBlocks-v1", "--max-steps", "3", "--record", str(out)], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["recorded"] == 2 and summary["refused_chunks"] == summary["chunks"] == 3, res.stderr[-3000:]
    with h5py.File(out) as f:
        assert list(f["data/demo_0/rollout/marker"][:]) == [0, 1, 2]  # the earlier episode, unchanged
        g = f["data/demo_1"]
        assert g.attrs["num_samples"] == 3 and g.attrs["mode"] == "sim" and not g.attrs["success"]
        assert g["rollout/chunks"].shape == (3, 8, 10) and g["rollout/refused"][:].all()
        np.testing.assert_array_equal(g["actions"][:], g["rollout/chunks"][:, 0])
        assert g["obs/point_cloud"].shape == (3, 1024, 6) and g["obs/robot0_eye_in_hand_image"].dtype == np.uint8
        assert list(g["rollout/chunk_step"][:]) == [0, 1, 2] and list(g["rollout/step"][:]) == [1, 2, 3]
        assert g["rollout/q_cmd"].shape == (3, 6) and np.isfinite(g["rollout/q_measured"][:]).all()
        assert json.loads(f["data"].attrs["env_args"])["type"] == "piper_rollout"


def fake_episode(T, value):
    return dict(actions=np.full((T, 10), value, np.float32), point_cloud=np.full((T, 1024, 6), value, np.float32),
                robot0_eye_in_hand_image=np.full((T, 84, 84, 3), 7, np.uint8), robot0_eef_pos=np.full((T, 3), value),
                robot0_eef_quat=np.tile([0, 0, 0, 1.0], (T, 1)), robot0_gripper_qpos=np.full((T, 2), value),
                **{"rig/t_camera": np.arange(T) * 0.1 + value})


def test_parts_resume_refuse_other_settings_and_round_trip(tmp_path):
    """A session killed after two episodes: a re-run with the same settings finds them, other settings are
    refused; the file written from them, adopted by the next session (--append), comes back the same."""
    from e3flow.errors import UserError

    out = tmp_path / "real.hdf5"
    first = EpisodeParts(out, {"task": "stack_blocks"})
    first.save({"success": True, "duration_s": 0.3}, **fake_episode(3, 1.0))
    first.save({"success": False}, **fake_episode(4, 2.0))
    with pytest.raises(UserError, match=r"real.hdf5.parts holds an unfinished recording with other settings"):
        EpisodeParts(out, {"task": "assembly"})
    again = EpisodeParts(out, {"task": "stack_blocks"})
    assert [a["success"] for a, _ in again.episodes()] == [True, False]
    assert again.write({"type": "piper_dry_run"}) == 2 and not again.dir.exists()
    nxt = EpisodeParts(out, {"task": "stack_blocks"})
    assert nxt.adopt(out) == 2
    nxt.save({"success": True}, **fake_episode(2, 3.0))
    nxt.write({"type": "piper_dry_run"})
    with h5py.File(out) as f:
        assert list(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        assert [list(f[f"mask/{m}"][:]) for m in ("train", "valid", "failure")] == [[b"demo_0"], [b"demo_2"], [b"demo_1"]]
        g = f["data/demo_1"]
        assert g.attrs["num_samples"] == 4 and not g.attrs["success"]
        np.testing.assert_array_equal(g["rig/t_camera"][:], np.arange(4) * 0.1 + 2.0)
        np.testing.assert_array_equal(g["obs/point_cloud"][:], np.full((4, 1024, 6), 2.0, np.float32))
        assert f["data/demo_0"].attrs["duration_s"] == 0.3
