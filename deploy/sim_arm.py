"""A simulated PIPER on python-can's virtual bus, answering piper_sdk like the real arm does (for --dry-run and
tests, where no CAN hardware exists). It decodes the frames itself from the protocol (big-endian int32 joint
targets in 0.001 deg on 0x155-0x157, gripper opening in 0.001 mm on 0x159, enable on 0x471, mode on 0x151),
moves its joints towards the targets at the firmware's 3 rad/s cap, and reports at 200 Hz: joints 0x2A5-0x2A7
(0.001 deg), gripper 0x2A8 (0.001 mm), motor enable bits 0x261-0x266, status 0x2A1.

    arm = SimulatedPiper("piper_dry_run", q0)    # then C_PiperInterface_V2 on the same virtual channel
    ...
    arm.frames        # the latest decoded command frames, for tests: (can_id, dict)

Leader mode (a leader/follower pair, ``MasterSlaveConfig(0xFA, ...)`` on the real leader): ``SimulatedLeader``
plays a scripted joint trajectory and sends what the real leader sends, control frames only, at 200 Hz: mode 0x151
(CAN command, joint moves), joints 0x155-0x157, gripper 0x159; a ``SimulatedPiper(..., enabled=True)`` on the same
channel is the follower, which moves to those targets and reports feedback (a PC on the bus reads both).

    follower = SimulatedPiper("rig", q0, enabled=True)
    leader = SimulatedLeader("rig", times, q, opening)   # (N,) s, (N, 6) rad, (N,) m total; played back and forth
    leader.sent       # (t, q (6,) rad as sent, opening m) of every frame set (t: its frames' bus timestamp)
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque

import can
import numpy as np

JOINT_CTRL = (0x155, 0x156, 0x157)
GRIPPER_CTRL, MOTION_CTRL_2, ENABLE = 0x159, 0x151, 0x471
JOINT_FEEDBACK = (0x2A5, 0x2A6, 0x2A7)
GRIPPER_FEEDBACK, STATUS_FEEDBACK, LOW_SPEED_FEEDBACK = 0x2A8, 0x2A1, 0x261  # 0x261..0x266, one per motor
MAX_SPEED = 3.0  # rad/s, firmware cap
GRIPPER_SPEED = 0.1  # m/s of total opening


class BusDevice:
    """A simulated device on a python-can virtual channel: ``_tick()`` every 1 / rate_hz s in a daemon thread.
    Its frames of one tick share one timestamp (the real arms send them within microseconds)."""

    def _start(self, channel: str, rate_hz: float, name: str) -> None:
        self.dt = 1.0 / rate_hz
        self.bus = can.Bus(channel=channel, interface="virtual", receive_own_messages=False, preserve_timestamps=True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    def _tick(self) -> None:
        raise NotImplementedError

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._tick()
            next_t += self.dt
            time.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.bus.shutdown()


class SimulatedPiper(BusDevice):
    def __init__(self, channel: str, q0, opening_m: float = 0.07, rate_hz: float = 200.0, enabled: bool = False):
        """``enabled``: motors on from the start (a follower of a leader/follower pair, powered by its own
        controller; the leader's 0x151 frames put it in CAN command mode)."""
        self.q = np.asarray(q0, float).copy()
        self.q_target = self.q.copy()
        self.opening = float(opening_m)  # total finger opening, m
        self.opening_target = self.opening
        self.enabled = np.full(6, bool(enabled))
        self.mode: dict | None = None
        self.frames: deque[tuple[int, dict]] = deque(maxlen=10_000)  # the latest decoded commands (4 per tick)
        self.t_step = 0.0  # the bus timestamp of the last tick's feedback frames (one for all, as for the leader)
        self._start(channel, rate_hz, "simulated-piper")

    # ---- decoding the SDK's commands --------------------------------------------------------------------------
    def _handle(self, msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid in JOINT_CTRL:
            k = JOINT_CTRL.index(cid)
            a, b = struct.unpack(">ii", data[:8])
            self.q_target[2 * k: 2 * k + 2] = np.radians([a / 1000.0, b / 1000.0])
            self.frames.append((cid, {"mdeg": (a, b)}))
        elif cid == GRIPPER_CTRL:
            opening_um, effort = struct.unpack(">iH", data[:6])
            self.opening_target = opening_um / 1e6
            self.frames.append((cid, {"um": opening_um, "effort": effort, "code": data[6]}))
        elif cid == ENABLE:
            motor, flag = data[0], data[1]
            sel = slice(None) if motor in (7, 0xFF) else slice(motor - 1, motor)
            self.enabled[sel] = flag == 0x02
            self.frames.append((cid, {"motor": motor, "flag": flag}))
        elif cid == MOTION_CTRL_2:
            self.mode = {"ctrl_mode": data[0], "move_mode": data[1], "speed_percent": data[2]}
            self.frames.append((cid, dict(self.mode)))

    # ---- the arm ----------------------------------------------------------------------------------------------
    def _send(self, cid: int, data: bytes) -> None:
        self.bus.send(can.Message(timestamp=self.t_step, arbitration_id=cid, data=data, is_extended_id=False))

    def _step(self) -> None:
        self.t_step = time.time()
        streaming = self.mode is not None and self.mode["ctrl_mode"] == 0x01
        if self.enabled.all() and streaming:  # the real arm ignores targets until enabled and in CAN mode
            self.q += np.clip(self.q_target - self.q, -MAX_SPEED * self.dt, MAX_SPEED * self.dt)
            d = GRIPPER_SPEED * self.dt
            self.opening += float(np.clip(self.opening_target - self.opening, -d, d))
        mdeg = [round(math.degrees(x) * 1000) for x in self.q]
        for k, cid in enumerate(JOINT_FEEDBACK):
            self._send(cid, struct.pack(">ii", mdeg[2 * k], mdeg[2 * k + 1]))
        self._send(GRIPPER_FEEDBACK, struct.pack(">ihBB", round(self.opening * 1e6), 0, 0, 0))
        for i in range(6):  # voltage, driver temperature, motor temperature, status (bit 6: enabled), current
            status = 0x40 if self.enabled[i] else 0x00
            self._send(LOW_SPEED_FEEDBACK + i, struct.pack(">HhbBH", 240, 30, 30, status, 0))
        self._send(STATUS_FEEDBACK, bytes([0x01 if streaming else 0x00, 0, 0, 0, 0, 0, 0, 0]))

    def _tick(self) -> None:
        while (msg := self.bus.recv(timeout=0)) is not None:
            self._handle(msg)
        self._step()


class SimulatedLeader(BusDevice):
    """The leader arm of a leader/follower pair, moved along a scripted trajectory: ``times`` (N,) s increasing,
    ``q`` (N, 6) rad, ``opening`` (N,) total gripper opening in m, linearly interpolated and played forwards, then
    backwards, and so on (no jump at the ends), from construction. It sends control frames only, as the real
    leader does: 0x151, then 0x155-0x157 and 0x159 every tick; it never answers and reports no feedback."""

    def __init__(self, channel: str, times, q, opening, rate_hz: float = 200.0):
        self.times = np.asarray(times, float)
        self.q, self.opening = np.asarray(q, float), np.asarray(opening, float)
        if self.q.shape != (len(self.times), 6) or self.opening.shape != self.times.shape or len(self.times) < 2:
            raise ValueError(f"leader trajectory: times (N,), q (N, 6), opening (N,) with N >= 2, got "
                             f"{self.times.shape}, {self.q.shape}, {self.opening.shape}")
        self.sent: deque[tuple[float, np.ndarray, float]] = deque(maxlen=100_000)  # (time, q rad, opening m)
        self.t0 = time.time()
        self._start(channel, rate_hz, "simulated-leader")

    def position(self, t: float) -> tuple[np.ndarray, float]:
        """The leader's joints (6,) rad and total opening (m) at wall time t (s), before quantisation."""
        span = self.times[-1] - self.times[0]
        phase = (t - self.t0) % (2 * span)
        s = self.times[0] + (phase if phase <= span else 2 * span - phase)
        q = np.array([np.interp(s, self.times, self.q[:, j]) for j in range(6)])
        return q, float(np.interp(s, self.times, self.opening))

    def _send(self, cid: int, data: bytes, t: float) -> None:
        self.bus.send(can.Message(timestamp=t, arbitration_id=cid, data=data, is_extended_id=False))

    def _tick(self) -> None:
        t = time.time()
        q, opening = self.position(t)
        mdeg = [round(math.degrees(x) * 1000) for x in q]
        um = round(opening * 1e6)
        self._send(MOTION_CTRL_2, bytes([0x01, 0x01, 100, 0x00, 0, 0, 0, 0]), t)  # CAN command mode, joint moves
        for k, cid in enumerate(JOINT_CTRL):
            self._send(cid, struct.pack(">ii", mdeg[2 * k], mdeg[2 * k + 1]), t)
        self._send(GRIPPER_CTRL, struct.pack(">iHBB", um, 1000, 0x01, 0), t)
        self.sent.append((t, np.radians(np.asarray(mdeg, float) / 1000.0), um / 1e6))

