"""The deploy loop, one code path for the real PIPER and its twin:

    observation -> policy chunk (n_action_steps 10-D poses) -> IK (seeded from the commanded joints; a pose it
    misses is projected onto the nearest reachable one within 3 cm / 20 deg, else held; a chunk of held poses only
    is reported and not executed) -> ruckig at 200 Hz -> safety layer -> backend

Ends after ``max_steps`` policy steps, on success (twin), or on a SafetyError (a limit, a jump, stale data, a
jam: measured joints far from their command), an exception or Ctrl-C - also one raised by ``connect()`` or
``enable()``; in every case the arm is parked (smoothly, through the same safety layer, which lets it move only
towards the inside of the limits) and its motors are disabled only once the *measured* joints are at the park
pose. If parking fails, the arm gets an emergency stop and the motors stay on (disabling them would let it
drop). Ctrl-C during the shutdown is ignored, so it cannot skip the disable or the quick stop.

Execution: each waypoint is the smoother's target for its 10 Hz slot (ruckig, coming to rest at it: the twin's
pose actions run the same way, so every demonstration did); a refused tick leaves the smoother at rest at the
last *sent* target, where the arm holds.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from contract.actions import action_to_matrix
from contract.observation import ObservationHistory
from deploy.backends import ArmState
from deploy.safety import SafetyError, SafetyLayer, SafetyLimits
from robots.piper import FINGER_OPEN, FINGER_SQUEEZE, READY_QPOS
from robots.piper.kinematics import PiperIK
from robots.piper.smoothing import TICK, Smoother

CONTROL_HZ = 10
TICKS_PER_STEP = round(1 / (CONTROL_HZ * TICK))  # 20
PARK_TIMEOUT_S = 20.0  # the smoothed way home from anywhere in reach takes a few seconds
PARK_TOLERANCE = 0.02  # rad, any joint: measured this close to the park pose counts as parked
PARK_CONFIRM_S = 2.0  # s the measured joints get to arrive once the commands are at the park pose


class WallClock:
    """Real time: ticks wait for their slot (the real arm and --dry-run)."""

    def now(self) -> float:
        return time.time()

    def wait_until(self, t: float) -> None:
        time.sleep(max(0.0, t - time.time()))


class SimClock:
    """The twin's own time: it advances as the twin steps, nothing waits."""

    def __init__(self, backend):
        self.backend = backend

    def now(self) -> float:
        return self.backend.t

    def wait_until(self, t: float) -> None:
        pass


@dataclass
class RunResult:
    steps: int = 0  # policy steps executed
    chunks: int = 0
    refused_chunks: list = field(default_factory=list)  # (step, IK message): every pose held, nothing executed
    projected_poses: list = field(default_factory=list)  # steps executed at the nearest reachable pose
    held_poses: list = field(default_factory=list)  # steps held inside an executed chunk (a pose too far off)
    success: bool = False
    stopped_by: str = ""  # "" = finished normally, else the exception that stopped the arm
    parked: bool = False  # the measured joints reached the park pose (then the motors were disabled)
    inference_ms: list = field(default_factory=list)


class DeployLoop:
    """``policy.predict_action(obs)`` with obs: key -> (1, To, *) tensors (E3FlowPolicy's convention);
    ``observe()`` -> the policy's per-step observation, key -> (1, *) tensors; ``base_from_world`` (4, 4) maps
    the policy's world frame to the robot base frame (identity on the real rig)."""

    def __init__(self, policy, backend, observe, clock=None, safety: SafetyLayer | None = None,
                 n_obs_steps: int = 2, base_from_world=None, is_success=None, park_qpos=READY_QPOS, recorder=None):
        """``recorder`` (deploy/record.py's RolloutRecorder, optional) is told each chunk and each executed step:
        ``on_chunk(step, obs, chunk (Ta, 10), ik_status [Ta])``, ``on_step(step, q_cmd (6,), measured ArmState)``."""
        self.policy, self.backend, self.observe = policy, backend, observe
        self.recorder = recorder
        self.clock = clock or WallClock()
        self.ik = PiperIK()
        # feedback counts as stale after 50 ms, or after 1.5 feedback periods of a backend that reports slower
        stale_s = max(SafetyLimits.stale_feedback_s, 1.5 * backend.feedback_period_s)
        self.safety = safety or SafetyLayer.for_piper(ik=self.ik, stale_feedback_s=stale_s)
        self.n_obs_steps = n_obs_steps
        self.base_from_world = np.eye(4) if base_from_world is None else np.asarray(base_from_world, float)
        self.is_success = is_success or (lambda: False)
        self.park_qpos = np.asarray(park_qpos, float)
        self.smoother: Smoother | None = None

    # ---- one 200 Hz tick --------------------------------------------------------------------------------------
    def _tick(self, target, finger: float, parking: bool = False) -> ArmState:
        self._t_next += TICK
        self.clock.wait_until(self._t_next)
        try:
            self.measured = self.backend.state()
            self.safety.observed(self.measured.t, self.measured.q)
            q = self.safety.check(self.smoother.tick(target), self.clock.now(), watchdog=not parking, parking=parking)
        except SafetyError:
            self.smoother.reset(self.q_cmd)  # hold the last sent target, at rest: parking starts from there
            raise
        self.backend.command(q, finger)
        self.q_cmd, self.finger = q, finger
        return self.measured

    def _hold(self) -> None:
        """One policy step holding the last target."""
        for _ in range(TICKS_PER_STEP):
            self._tick(self.q_cmd, self.finger)

    def _execute(self, q_waypoints: np.ndarray, fingers: np.ndarray, result: RunResult, max_steps: int) -> None:
        for q_wp, finger in zip(q_waypoints, fingers):
            self.safety.commanded(self.clock.now())  # a fresh waypoint: the command stream is alive
            for _ in range(TICKS_PER_STEP):
                self._tick(q_wp, float(finger))
            result.steps += 1
            if self.recorder is not None:
                self.recorder.on_step(result.steps, self.q_cmd, self.measured)
            if result.steps >= max_steps or self.is_success():
                return

    def park(self) -> None:
        """Smoothly to the park pose and to rest there (watchdog off; limits, steps and the tracking check still
        hold), then until the *measured* joints are there; SafetyError if they do not arrive."""
        for _ in range(round(PARK_TIMEOUT_S / TICK)):
            if self.smoother.at_rest(self.park_qpos, 1e-4):
                break
            self._tick(self.park_qpos, self.finger, parking=True)
        else:
            raise SafetyError(f"parking did not finish within {PARK_TIMEOUT_S:.0f} s")
        for _ in range(round(PARK_CONFIRM_S / TICK)):
            err = np.abs(self.measured.q - self.park_qpos)
            if err.max() <= PARK_TOLERANCE:
                return
            self._tick(self.park_qpos, self.finger, parking=True)
        i = int(err.argmax())
        raise SafetyError(f"the arm did not reach the park pose: joint{i + 1} measured {self.measured.q[i]:.4f} rad, "
                          f"{err[i]:.3f} rad away after {PARK_CONFIRM_S:.0f} s (tolerance {PARK_TOLERANCE})")

    # ---- the run ----------------------------------------------------------------------------------------------
    def _start(self) -> None:
        """Anchor the smoother, the safety layer and the clock at the measured joints."""
        self.measured = self.backend.state()
        self.safety.observed(self.measured.t, self.measured.q)
        self.smoother = Smoother(self.measured.q)
        self.q_cmd, self.finger = self.measured.q, self.measured.finger
        self._t_next = self.clock.now()

    def _chunk(self, history: ObservationHistory, result: RunResult) -> np.ndarray:
        """The policy's next chunk (n_action_steps, 10), checked to be finite."""
        batch = history.stacked()
        t0 = time.perf_counter()
        with torch.inference_mode():
            chunk = self.policy.predict_action(batch)["action"][0].double().numpy()
        result.inference_ms.append(1000 * (time.perf_counter() - t0))
        for k in np.flatnonzero(~np.isfinite(chunk).all(axis=1)):
            raise SafetyError(f"the policy's action {k} at step {result.steps} is not finite: {chunk[k].tolist()}")
        return chunk

    def run(self, max_steps: int) -> RunResult:
        result = RunResult()
        self.smoother = None
        try:
            self.backend.connect()
            self.backend.enable()
            self._start()
            history = ObservationHistory(self.n_obs_steps)
            while result.steps < max_steps and not self.is_success():
                obs = self.observe()
                history.push(obs)
                chunk = self._chunk(history, result)
                # the twin's rule too: exact, else the nearest reachable pose within 3 cm / 20 deg, else hold
                ik = self.ik.solve_nearest(self._to_base(chunk), self.q_cmd)
                result.chunks += 1
                if self.recorder is not None:
                    self.recorder.on_chunk(result.steps, obs, chunk, list(ik.status))
                # The arm held its last target while the policy and the IK ran; on a wall clock that took time, so
                # the smoother restarts at rest there (in sim time nothing passed and the motion simply continues).
                if self.clock.now() - self._t_next > TICK:
                    self.smoother.reset(self.q_cmd)
                self._t_next = self.clock.now()
                self.safety.commanded(self._t_next)
                if all(st == "held" for st in ik.status):  # nothing to execute: hold, observe, ask again
                    result.refused_chunks.append((result.steps, ik.message))
                    self._hold()
                    result.steps += 1
                    if self.recorder is not None:
                        self.recorder.on_step(result.steps, self.q_cmd, self.measured)
                    continue
                result.projected_poses += [result.steps + k for k, st in enumerate(ik.status) if st == "projected"]
                result.held_poses += [result.steps + k for k, st in enumerate(ik.status) if st == "held"]
                self._execute(ik.q, np.clip(chunk[:, 9], FINGER_SQUEEZE, FINGER_OPEN), result, max_steps)
            result.success = bool(self.is_success())
        except BaseException as e:  # noqa: BLE001 - Ctrl-C and SystemExit too: the arm is parked below either way
            result.stopped_by = f"{type(e).__name__}: {e}"
        finally:
            with sigint_ignored():
                self._shut_down(result)
        return result

    def _shut_down(self, result: RunResult) -> None:
        """Park, then disable the motors; if parking fails, quick-stop and leave the motors on."""
        try:
            if self.smoother is None:  # connect() or enable() failed: start from what the arm reports, if anything
                self._start()
            self.park()
            result.parked = True
        except BaseException as e:  # noqa: BLE001 - reported; the motors stay on (below)
            result.stopped_by += f"; parking failed: {type(e).__name__}: {e}"
        try:
            if result.parked:
                self.backend.disable()
            else:  # disabling would drop the arm: quick-stop it where it is and leave the motors on
                self.backend.emergency_stop()
                result.stopped_by += "; motors left enabled after an emergency stop: park the arm by hand"
        except BaseException as e:  # noqa: BLE001
            result.stopped_by += f"; {'disabling' if result.parked else 'the emergency stop'} failed: {e}"
        finally:
            self.backend.close()

    def _to_base(self, chunk: np.ndarray) -> np.ndarray:
        return self.base_from_world @ action_to_matrix(chunk).numpy()


@contextmanager
def sigint_ignored():
    """Ctrl-C is reported, not obeyed, inside (main thread only: signal handlers live there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda *_: print("Ctrl-C ignored: parking the arm first", file=sys.stderr))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
