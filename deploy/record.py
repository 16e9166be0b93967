"""Record teleoperated demonstrations from the PIPER leader/follower pair into a training file.

    python deploy/record.py --task stack_blocks --can can0 --cameras rig.json --out data/real_stack_blocks.hdf5
    python deploy/record.py --task stack_blocks --dry-run --out /tmp/dry.hdf5   # virtual bus, simulated pair, twin

The pair (piper_sdk's ``MasterSlaveConfig``: 0xFA the leader, 0xFC the follower) shares one CAN bus; this PC only
listens on it (piper_sdk's C_PiperInterface_V2, nothing sent): the leader's control frames
(``GetArmJointCtrl`` 0x155-0x157, ``GetArmGripperCtrl`` 0x159) are the demonstration's action, the follower's
feedback (``GetArmJointMsgs`` 0x2A5-0x2A7, ``GetArmGripperMsgs`` 0x2A8) its proprioception, read each time the SDK
has parsed the last joint frame of a set. At the policy's 10 Hz
each step takes one camera frame set (head D435 RGB-D, wrist D435 RGB) and aligns both arms to the frame's time:

    observation = envs/observation.policy_observation(head cloud, wrist image, tcp = URDF FK of the follower's
                  joints, gripper = the follower's finger opening)            (the twin's own function)
    action      = [FK of the leader's joints: position, rotation columns 1, 2; the leader's finger command] (10,)

Alignment: each arm's joint sets (at the python-can receive timestamp, host clock, of their last frame) are
linearly interpolated to the camera frame's timestamp (host clock when the frame set arrived, less ``--camera-latency-ms``); the file's env_args
``alignment`` says so, and ``rig/t_*`` hold every step's times.

Keys (a foot pedal set to send Space or Enter works as the one key): Space / Enter start an episode, and while
recording stop and keep it; ``s`` start, ``k`` keep, ``d`` or Backspace discard the episode in progress, ``q``
quit. After each kept episode: success? ``y`` / ``n``. Without a terminal (a pipe) each line of stdin is one key
(an empty line is Enter). A live line shows the episode, its duration, frame rate and dropped frames.

The file is envs/collect.py's (e3flow/demo_file.py): each episode is saved under ``OUT.parts/`` as soon as it is
labelled, so a crash loses at most the episode in progress and a re-run with the same arguments continues;
OUT is written (whole, atomically) when the session ends (``q``, Ctrl-C, ``--num-demos`` reached). An existing
OUT is extended only with ``--append`` and replaced only with ``--overwrite``. mask/train and mask/valid hold the
successful episodes, mask/failure the others. Per demo beside the observations: ``rig/t_camera``, ``rig/t_leader``,
``rig/t_follower`` (T,) s, ``rig/leader_q``, ``rig/follower_q`` (T, 6) rad, ``rig/leader_finger``,
``rig/follower_finger`` (T,) m.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import os
import queue
import select
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import numpy as np  # noqa: E402  (after the path)

import envs  # noqa: E402,F401  (Vulkan driver, registrations)
from contract.actions import matrix_to_action  # noqa: E402
from contract.observation import IMAGE_KEYS, OBS_KEYS, OPTIONAL_KEYS  # noqa: E402
from deploy.backends import from_mdeg  # noqa: E402
from deploy.cameras import RealSenseRig, load_camera_file  # noqa: E402
from e3flow.demo_file import EpisodeParts, check_output_path, output_lock  # noqa: E402
from e3flow.errors import UserError, add_debug_argument, run_main  # noqa: E402
from envs import TASK_ENVS  # noqa: E402
from envs.collect import FORMAT_VERSION  # noqa: E402
from envs.observation import policy_observation  # noqa: E402
from robots.piper import FINGER_OPEN  # noqa: E402
from robots.piper.kinematics import PiperIK  # noqa: E402

RATE_HZ = 10  # the policy's rate
CAN_STALE_S = 0.05  # a CAN sample further than this from the frame's time does not count (the arms report at 200 Hz)
ALIGNMENT = ("linear interpolation of each arm's joint-set samples (the python-can receive timestamp, host clock, of "
             "the set's last joint frame: leader 0x157, follower 0x2A7) to the camera frame set's timestamp (host "
             "clock at its arrival, less camera_latency_s)")


# ---- the bus ---------------------------------------------------------------------------------------------------
class Track:
    """One arm's samples (t s, values (7,): 6 joints rad + finger opening m), thread-safe, the last 20 s."""

    def __init__(self, name: str):
        self.name = name
        self._samples: deque[tuple[float, np.ndarray]] = deque(maxlen=4000)
        self._new = threading.Condition()

    def add(self, t: float, values) -> None:
        with self._new:
            self._samples.append((float(t), np.asarray(values, float)))
            self._new.notify_all()

    def latest(self) -> tuple[float, np.ndarray] | None:
        with self._new:
            return self._samples[-1] if self._samples else None

    def at(self, t: float, wait_s: float = 2 * CAN_STALE_S) -> tuple[np.ndarray, float] | None:
        """(values (7,) at time t, the time of the nearest sample used), waiting up to ``wait_s`` for a sample
        after t; linear between the samples around t when they are at most CAN_STALE_S apart, else the nearest one
        (never across a gap in the stream); None when that is more than CAN_STALE_S from t (the arm is silent)."""
        with self._new:
            self._new.wait_for(lambda: self._samples and self._samples[-1][0] >= t, timeout=wait_s)
            samples = list(self._samples)
        if not samples:
            return None
        times = np.array([s for s, _ in samples])
        k = int(np.searchsorted(times, t))
        if k == 0 or k == len(times):
            j = min(k, len(times) - 1)
            return (samples[j][1], times[j]) if abs(times[j] - t) <= CAN_STALE_S else None
        (t0, v0), (t1, v1) = samples[k - 1], samples[k]
        if t1 - t0 > CAN_STALE_S:
            near = (t0, v0) if t - t0 <= t1 - t else (t1, v1)
            return (near[1], near[0]) if abs(near[0] - t) <= CAN_STALE_S else None
        w = (t - t0) / max(t1 - t0, 1e-9)
        return (1 - w) * v0 + w * v1, (t0 if t - t0 <= t1 - t else t1)


class PairReader:
    """A PC on the leader/follower bus, listening only, through piper_sdk: after the SDK has parsed the last joint
    frame of a set (the leader's 0x157, the follower's 0x2A7) its getters hold the whole set, which becomes one
    sample (6 joints + the latest gripper value) at that frame's receive timestamp. Event-driven, in the SDK's
    read thread: no tick is missed and no sample mixes two ticks, however late the thread runs."""

    LEADER_LAST, FOLLOWER_LAST = 0x157, 0x2A7

    def __init__(self, can_name: str, virtual: bool = False):
        self.can_name, self.virtual = can_name, virtual
        self.leader, self.follower = Track("leader"), Track("follower")
        self.piper = None

    def connect(self) -> None:
        self.piper = listening_interface()(self.can_name, judge_flag=False, can_auto_init=False)
        self.piper.on_frame = self._on_frame
        if self.virtual:
            self.piper.CreateCanBus(self.can_name, bustype="virtual", judge_flag=False)
        else:  # SocketCAN, checked to exist and be up (judge_flag) as piper_sdk does by default
            try:
                self.piper.CreateCanBus(self.can_name, bustype="socketcan", judge_flag=True)
            except ConnectionError as e:
                raise UserError(f"--can {self.can_name}: cannot open the CAN interface ({e}); is it up? "
                                f"sudo ip link set {self.can_name} up type can bitrate 1000000") from e
        self.piper.ConnectPort(piper_init=False)  # no start-up queries: the PC must not talk to the pair

    def _on_frame(self, can_id: int, t: float) -> None:
        if can_id == self.LEADER_LAST:
            um = self.piper.GetArmGripperCtrl().gripper_ctrl.grippers_angle  # total opening, 0.001 mm
            self.leader.add(t, [*from_mdeg(self.piper.GetArmJointCtrl().joint_ctrl), um / 2e6])
        elif can_id == self.FOLLOWER_LAST:
            um = self.piper.GetArmGripperMsgs().gripper_state.grippers_angle
            self.follower.add(t, [*from_mdeg(self.piper.GetArmJointMsgs().joint_state), um / 2e6])

    def silent(self, now: float, within_s: float = 0.5) -> list[str]:
        """The arms that sent nothing in the last ``within_s`` seconds."""
        return [tr.name for tr in (self.leader, self.follower) if (s := tr.latest()) is None or now - s[0] > within_s]

    def close(self) -> None:
        if self.piper is not None:
            self.piper.on_frame = None
            self.piper.DisconnectPort()


@functools.lru_cache(maxsize=None)
def listening_interface():
    """piper_sdk's C_PiperInterface_V2 that calls ``on_frame(can_id, timestamp)`` after parsing each frame (its own
    singleton registry: one per CAN name, apart from plain interfaces)."""
    from piper_sdk import C_PiperInterface_V2  # the optional hardware extra: imported only to read the bus

    class ListeningPiper(C_PiperInterface_V2):
        _instances: dict = {}
        on_frame = None

        def ParseCANFrame(self, rx_message):
            super().ParseCANFrame(rx_message)
            if self.on_frame is not None and rx_message is not None:
                self.on_frame(rx_message.arbitration_id, rx_message.timestamp)

    return ListeningPiper


# ---- the cameras -----------------------------------------------------------------------------------------------
@dataclass
class Frame:
    t: float  # s, host clock: when the images were taken
    head_rgb: np.ndarray  # (H, W, 3) uint8
    head_depth_mm: np.ndarray  # (H, W) uint16, aligned to colour
    hand_rgb: np.ndarray  # (h, w, 3) uint8
    drop: np.ndarray | None = None  # (H, W) bool head pixels of the robot (the twin knows them; the rig not yet)


class RigCameras:
    """The rig's D435s (deploy/cameras.py); a frame set is stamped on arrival, less the cameras' latency."""

    def __init__(self, rig: RealSenseRig, latency_s: float = 0.0):
        self.rig, self.latency_s = rig, latency_s
        self.K, self.cam_to_base = rig.K, rig.cfg["head"]["cam_to_base"]
        self.table_pose = rig.cfg.get("table_to_base")  # the calibrated table plane (None: the base's z = 0)

    def grab(self) -> Frame:
        rgb, depth, hand = self.rig.frames()
        return Frame(time.time() - self.latency_s, rgb, depth, hand)


class TwinCameras:
    """The twin's head and wrist cameras standing in for the D435s (--dry-run, tests): each frame set renders the
    twin's robot at the follower's joints at the frame's time (the twin's world frame is the untilted rig's base)."""

    def __init__(self, env, follower: Track):
        self.u, self.follower = env.unwrapped, follower
        if self.u.tilt_deg:
            raise ValueError("TwinCameras needs the untilted twin (its world frame is then the robot base)")
        params = self.u.get_sensor_params()["head_camera"]
        world_to_cam = np.eye(4)
        world_to_cam[:3] = params["extrinsic_cv"][0].cpu().numpy()
        self.K, self.cam_to_base = params["intrinsic_cv"][0].cpu().numpy(), np.linalg.inv(world_to_cam)
        self.table_pose = None  # the untilted table: its top is the base's z = 0

    def grab(self) -> Frame:
        import torch  # the twin's tensors

        t = time.time()
        got = self.follower.at(t)
        if got is not None:  # a silent follower: the robot stays where it was (the step is dropped anyway)
            q, finger = got[0][:6], got[0][6]
            self.u.agent.robot.set_qpos(torch.tensor([[*q, finger, finger]], dtype=torch.float32))
        sensors = self.u._get_obs_sensor_data()
        head = sensors["head_camera"]
        return Frame(t, head["rgb"][0].cpu().numpy(), head["depth"][0, ..., 0].cpu().numpy(),
                     sensors["hand_camera"]["rgb"][0].cpu().numpy(), self.u.robot_pixels(head))


# ---- the operator's keys ---------------------------------------------------------------------------------------
KEYMAP = {" ": "toggle", "\n": "toggle", "\r": "toggle", "s": "start", "k": "keep", "d": "discard", "\x7f": "discard",
          "\b": "discard", "q": "quit", "y": "yes", "n": "no"}


class QueueKeys:
    """Key presses as operator commands (KEYMAP); ``press`` feeds it (tests, the readers below)."""

    def __init__(self):
        self._q: queue.Queue[str] = queue.Queue()

    def press(self, key: str) -> None:
        if key in KEYMAP:
            self._q.put(KEYMAP[key])

    def poll(self) -> str | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def wait(self, timeout: float | None = None) -> str | None:
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        pass


class StreamKeys(QueueKeys):
    """Each line of a text stream (stdin as a pipe) is one key: its first character, an empty line Enter."""

    def __init__(self, stream):
        super().__init__()
        threading.Thread(target=self._read, args=(stream,), daemon=True, name="keys").start()

    def _read(self, stream) -> None:
        for line in stream:
            self.press(line.rstrip("\n")[:1].lower() or "\n")


class TerminalKeys(QueueKeys):
    """Single key presses from the terminal (no Enter needed): stdin in cbreak mode until ``close``."""

    def __init__(self):
        import termios
        import tty

        super().__init__()
        self.fd = sys.stdin.fileno()
        self._saved, self._stop = termios.tcgetattr(self.fd), threading.Event()
        tty.setcbreak(self.fd)
        threading.Thread(target=self._read, daemon=True, name="keys").start()

    def _read(self) -> None:
        while not self._stop.is_set():
            if select.select([self.fd], [], [], 0.1)[0]:
                self.press(os.read(self.fd, 1).decode(errors="ignore").lower())

    def close(self) -> None:
        import termios

        self._stop.set()
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


# ---- the session -----------------------------------------------------------------------------------------------
RIG_KEYS = ("t_camera", "t_leader", "t_follower", "leader_q", "follower_q", "leader_finger", "follower_finger")


class Episode:
    """The steps of the episode in progress."""

    def __init__(self, index: int):
        self.index, self.started = index, time.time()
        self.obs: dict[str, list] = {k: [] for k in (*OBS_KEYS, *OPTIONAL_KEYS)}
        self.actions, self.rig, self.dropped = [], {k: [] for k in RIG_KEYS}, 0

    def __len__(self) -> int:
        return len(self.actions)

    def arrays(self) -> dict:
        return {"actions": np.asarray(self.actions, np.float32), **{k: np.stack(v) for k, v in self.obs.items()},
                **{f"rig/{k}": np.asarray(v) for k, v in self.rig.items()}}


class Recorder:
    """The 10 Hz recording loop and the operator's controls.

    reader: PairReader (connected); cameras: RigCameras or TwinCameras; keys: a QueueKeys; parts: EpisodeParts.
    ``run()`` -> {"episodes", "successful", "interrupted"}, the episodes saved in ``parts``."""

    def __init__(self, reader: PairReader, cameras, keys: QueueKeys, parts: EpisodeParts, num_demos: int | None = None,
                 status=sys.stderr, rate_hz: float = RATE_HZ):
        self.reader, self.cameras, self.keys, self.parts = reader, cameras, keys, parts
        self.num_demos, self.status, self.period = num_demos, status, 1.0 / rate_hz
        self.ik = PiperIK()
        self.episode: Episode | None = None
        self._last_line, self.camera_error = 0.0, ""

    # ---- one step ----------------------------------------------------------------------------------------------
    def step(self) -> bool:
        """One frame set and both arms at its time into the episode; False (a dropped frame) when an arm is
        silent at that time."""
        try:
            frame = self.cameras.grab()
        except RuntimeError as e:  # a RealSense frame that did not arrive in time: one dropped frame
            self.camera_error = str(e)
            return False
        lead, fol = self.reader.leader.at(frame.t), self.reader.follower.at(frame.t)
        if lead is None or fol is None:
            return False
        (lq, t_lead), (fq, t_fol) = lead, fol
        obs = policy_observation(head_rgb=frame.head_rgb, head_depth_mm=frame.head_depth_mm, K=self.cameras.K,
                                 cam_to_world=self.cameras.cam_to_base, hand_rgb=frame.hand_rgb,
                                 tcp_pose=self.ik.forward(fq[:6]), gripper_qpos=np.array([fq[6], fq[6]]),
                                 drop=frame.drop, table_pose=self.cameras.table_pose)
        ep = self.episode
        for k in ep.obs:
            ep.obs[k].append(obs[k])
        ep.actions.append(matrix_to_action(self.ik.forward(lq[:6]), lq[6]))
        for k, v in zip(RIG_KEYS, (frame.t, t_lead, t_fol, lq[:6], fq[:6], lq[6], fq[6])):
            ep.rig[k].append(v)
        return True

    # ---- the operator ------------------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        print(("\n" if self.status.isatty() else "") + text, file=self.status, flush=True)

    def _progress(self, now: float) -> None:
        ep = self.episode
        if not self.status.isatty() and now - self._last_line < 1.0:  # a pipe: one line a second
            return
        self._last_line = now
        dur = now - ep.started
        rate = (len(ep) - 1) / (ep.rig["t_camera"][-1] - ep.rig["t_camera"][0]) if len(ep) > 1 else 0.0
        line = (f"episode {ep.index} | {dur:5.1f} s | {rate:4.1f} Hz | {len(ep)} frames | "
                f"dropped {ep.dropped}" + (f" | last camera error: {self.camera_error}" if self.camera_error else ""))
        print(("\r" + line) if self.status.isatty() else line, end="" if self.status.isatty() else "\n",
              file=self.status, flush=True)

    def _start(self) -> None:
        silent = self.reader.silent(time.time())
        if silent:
            self._say(f"cannot start: no CAN frames from the {' and the '.join(silent)} on {self.reader.can_name} "
                      f"in the last 0.5 s (leader: MasterSlaveConfig(0xFA, 0, 0, 0); follower: 0xFC, powered)")
            return
        self.episode = Episode(len(self.parts.finished()))
        self._say(f"episode {self.episode.index}: recording (Space/Enter/k keep, d discard)")

    def _stop(self, keep: bool) -> None:
        ep = self.episode  # still in progress until saved: Ctrl-C while asking loses it, and says so
        if not keep or len(ep) < 2:
            self.episode = None
            self._say(f"episode {ep.index} discarded" + ("" if not keep else f": {len(ep)} frames, nothing to keep"))
            return
        self._say(f"episode {ep.index}: {len(ep)} frames, {time.time() - ep.started:.1f} s. Success? [y/n]")
        label = None
        while label not in ("yes", "no"):
            label = self.keys.wait()
        dur = float(ep.rig["t_camera"][-1] - ep.rig["t_camera"][0])
        attrs = {"success": label == "yes", "duration_s": dur, "dropped_frames": ep.dropped,
                 "frame_rate_hz": (len(ep) - 1) / max(dur, 1e-9),
                 "started": datetime.datetime.fromtimestamp(ep.started, datetime.timezone.utc).isoformat()}
        self.parts.save(attrs, **ep.arrays())
        self.episode = None
        self._say(f"episode {ep.index} saved ({'success' if attrs['success'] else 'failure'})")

    def _successful(self) -> int:
        return sum(bool(a.get("success")) for a, _ in self.parts.episodes())

    def run(self) -> dict:
        interrupted = False
        self._say(f"{len(self.parts.finished())} episodes recorded so far. Space/Enter/s: start, q: quit")
        next_t = time.time()
        try:
            while True:
                key = self.keys.poll()
                if key == "quit":
                    if self.episode is not None:
                        self._stop(keep=False)
                    break
                if self.episode is None and key in ("start", "toggle"):
                    self._start()
                elif self.episode is not None and key in ("keep", "toggle", "discard"):
                    self._stop(keep=key != "discard")
                    if self.num_demos is not None and self._successful() >= self.num_demos:
                        break
                    next_t = time.time()
                    continue
                if self.episode is not None:
                    if not self.step():
                        self.episode.dropped += 1
                    self._progress(time.time())
                next_t += self.period
                behind = time.time() - next_t
                if behind >= self.period:  # the step overran by whole slots: those are dropped frames
                    missed = math.floor(behind / self.period)
                    next_t += missed * self.period
                    if self.episode is not None:
                        self.episode.dropped += missed
                time.sleep(max(0.0, next_t - time.time()))  # a little late: the next step starts at once
        except KeyboardInterrupt:
            interrupted = True
            if self.episode is not None:
                self._say(f"interrupted: episode {self.episode.index} in progress discarded")
                self.episode = None
        return {"episodes": len(self.parts.finished()), "successful": self._successful(), "interrupted": interrupted}


# ---- the policy's own episodes (deploy/run_piper.py --record) --------------------------------------------------
IK_STATUS = {"exact": 0, "projected": 1, "held": 2}


class RolloutRecorder:
    """A policy episode from DeployLoop's hooks, in the same file layout. Its samples are the policy's decisions:
    per chunk the observation it was predicted from (obs/*, (C, *)), ``actions`` (C, 10) the chunk's first pose,
    ``rollout/chunks`` (C, Ta, 10), ``rollout/chunk_step`` (C,) the policy step it started at, ``rollout/ik_status``
    (C, Ta) uint8 (IK_STATUS), ``rollout/refused`` (C,) bool (every pose held: nothing executed); per executed
    policy step ``rollout/step`` (S,), ``rollout/t`` (S,) s of the measurement, ``rollout/q_cmd``,
    ``rollout/q_measured`` (S, 6) rad, ``rollout/finger_measured`` (S,) m."""

    def __init__(self):
        self.obs: dict[str, list] = {}
        self.chunks, self.chunk_step, self.status = [], [], []
        self.steps = {k: [] for k in ("step", "t", "q_cmd", "q_measured", "finger_measured")}

    def on_chunk(self, step: int, obs: dict, chunk: np.ndarray, status: list[str]) -> None:
        for k, v in obs.items():  # the policy's (1, *) floats -> the file's: images (84, 84, 3) uint8
            v = v[0].detach().cpu()
            arr = (v.permute(1, 2, 0) * 255).round().clamp(0, 255).byte().numpy() if k in IMAGE_KEYS else v.numpy()
            self.obs.setdefault(k, []).append(arr)
        self.chunks.append(np.asarray(chunk, np.float32))
        self.chunk_step.append(step)
        self.status.append([IK_STATUS[s] for s in status])

    def on_step(self, step: int, q_cmd, measured) -> None:
        for k, v in zip(self.steps, (step, measured.t, q_cmd, measured.q, measured.finger)):
            self.steps[k].append(np.asarray(v, float))

    def __len__(self) -> int:
        return len(self.chunks)

    def arrays(self) -> dict:
        status, st = np.array(self.status, np.uint8), self.steps
        return {"actions": np.stack(self.chunks)[:, 0], **{k: np.stack(v) for k, v in self.obs.items()},
                "rollout/chunks": np.stack(self.chunks), "rollout/chunk_step": np.array(self.chunk_step),
                "rollout/ik_status": status, "rollout/refused": (status == IK_STATUS["held"]).all(1),
                "rollout/step": np.array(st["step"], np.int64), "rollout/t": np.array(st["t"], float),
                "rollout/q_cmd": np.array(st["q_cmd"], float).reshape(-1, 6),
                "rollout/q_measured": np.array(st["q_measured"], float).reshape(-1, 6),
                "rollout/finger_measured": np.array(st["finger_measured"], float)}


# ---- the application -------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASK_ENVS), help="the task being demonstrated")
    p.add_argument("--out", required=True, type=Path, help="output .hdf5 file (written when the session ends)")
    p.add_argument("--can", default="can0", help="SocketCAN interface of the pair's bus (default: %(default)s)")
    p.add_argument("--cameras", type=Path, help="camera file of the real rig (deploy/cameras.py)")
    p.add_argument("--dry-run", action="store_true",
                   help="python-can's virtual bus with a simulated pair (the leader replays a scripted expert "
                        "episode of --task on the twin) and the twin's cameras")
    p.add_argument("--seed", type=int, default=0, help="--dry-run: the twin episode (default: %(default)s)")
    p.add_argument("--num-demos", type=int, help="end the session after this many successful episodes")
    p.add_argument("--camera-latency-ms", type=float, default=0.0,
                   help="camera exposure to arrival, subtracted from each frame's time (default: %(default)s)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--append", action="store_true", help="add the episodes to an existing OUT")
    out.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    add_debug_argument(p)
    return p


def env_args(args, rig_cfg: dict | None, cameras, reader: PairReader) -> dict:
    """What the file's data is and how it was recorded (robomimic's ``env_args``)."""
    try:
        sdk = metadata.version("piper_sdk")
    except metadata.PackageNotFoundError:
        sdk = "not installed"
    return {"env_name": TASK_ENVS[args.task], "task": args.task, "format_version": FORMAT_VERSION,
            "type": "piper_dry_run" if args.dry_run else "piper_real", "real": not args.dry_run,
            "rig_file": None if args.cameras is None else str(args.cameras.resolve()),
            "rig": None if rig_cfg is None else json.loads(json.dumps(rig_cfg, default=lambda a: a.tolist())),
            "can": reader.can_name, "piper_sdk": sdk,
            "alignment": {"method": ALIGNMENT, "camera_latency_s": args.camera_latency_ms / 1000.0,
                          "can_stale_s": CAN_STALE_S, "rate_hz": RATE_HZ},
            "env_kwargs": {"control_freq": RATE_HZ, "robot": "piper", "frame": "robot base",
                           "action": "the leader's command: 10-D absolute tcp pose (URDF FK of its joints: position, "
                                     "rotation column 1, column 2) and finger opening (m)",
                           "observation": "the follower's joints through the URDF FK; its finger opening",
                           "head_camera": {"K": np.asarray(cameras.K).tolist(),
                                           "cam_to_base": np.asarray(cameras.cam_to_base).tolist()}}}


def expert_leader_trajectory(task: str, seed: int):
    """A demo-like leader motion for --dry-run: the joint targets and finger commands of the task's scripted
    expert on the twin, 10 Hz -> (times (N,) s, q (N, 6) rad, total opening (N,) m)."""
    import gymnasium as gym

    from envs.experts import run_expert

    env = gym.make(TASK_ENVS[task], obs_mode="none")
    qs, fingers = [], []

    def on_step(obs, action):
        qs.append(env.unwrapped.joint_target)
        fingers.append(float(action[9]))

    try:
        run_expert(env, seed, on_step=on_step)
    finally:
        env.close()
    opening = 2 * np.clip(fingers, 0.0, FINGER_OPEN)  # the leader's gripper cannot command a squeeze
    return np.arange(len(qs)) / RATE_HZ, np.array(qs), opening


def open_keys() -> QueueKeys:
    return TerminalKeys() if sys.stdin.isatty() else StreamKeys(sys.stdin)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.num_demos is not None and args.num_demos < 1:
        raise UserError(f"--num-demos must be >= 1, got {args.num_demos}")
    if args.camera_latency_ms < 0:
        raise UserError(f"--camera-latency-ms must be >= 0, got {args.camera_latency_ms}")
    if not args.dry_run and args.cameras is None:
        raise UserError("the real rig needs --cameras FILE (serials and the head camera's extrinsic); "
                        "or --dry-run")
    check_output_path(args.out)
    if args.out.exists() and not (args.append or args.overwrite):
        raise UserError(f"--out {args.out} exists; pass --append to add episodes to it, --overwrite to replace it")
    rig_cfg = None if args.cameras is None else load_camera_file(args.cameras)
    sim = []  # the dry run's simulated arms and twin, closed at the end
    with output_lock(args.out):
        settings = {"task": args.task, "dry_run": args.dry_run, "can": args.can,
                    "rig_file": None if args.cameras is None else str(args.cameras.resolve())}
        parts = EpisodeParts(args.out, settings)
        if args.append and args.out.exists():
            taken = parts.adopt(args.out)
            if taken:
                print(f"--append: {taken} episodes of {args.out} come first", file=sys.stderr)
        try:
            if args.dry_run:
                reader, cameras = dry_run_rig(args, sim)
            else:
                reader = PairReader(args.can)
                reader.connect()
                sim.append(reader)
                cameras = RigCameras(RealSenseRig(rig_cfg), args.camera_latency_ms / 1000.0)
            keys = open_keys()
            try:
                summary = Recorder(reader, cameras, keys, parts, num_demos=args.num_demos).run()
            finally:
                keys.close()
            meta = env_args(args, rig_cfg, cameras, reader)
        finally:
            for thing in reversed(sim):
                thing.close()
        written = parts.write(meta)
    summary.update(out=str(args.out) if written else None)
    print(json.dumps(summary))
    if not written:
        print("no episode was kept: nothing written", file=sys.stderr)
    return 130 if summary["interrupted"] else 0


def dry_run_rig(args, opened: list):
    """The pair on python-can's virtual bus (a SimulatedLeader replaying an expert episode, a follower
    SimulatedPiper) and the twin's cameras; what it opens is appended to ``opened``."""
    import gymnasium as gym

    from deploy.sim_arm import SimulatedLeader, SimulatedPiper  # needs python-can, of the optional hardware extra

    times, q, opening = expert_leader_trajectory(args.task, args.seed)
    channel = f"record_dry_run_{os.getpid()}"
    opened.append(SimulatedPiper(channel, q[0], opening[0], enabled=True))
    opened.append(SimulatedLeader(channel, times, q, opening))
    reader = PairReader(channel, virtual=True)
    reader.connect()
    opened.append(reader)
    env = gym.make(TASK_ENVS[args.task])
    env.reset(seed=args.seed)
    opened.append(env)
    return reader, TwinCameras(env, reader.follower)


if __name__ == "__main__":
    sys.exit(run_main(main))
