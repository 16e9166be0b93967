"""The deploy loop, one code path for the real PIPER and its twin:

    observation -> policy chunk (n_action_steps 10-D poses) -> IK (seeded from the commanded joints; an
    unreachable chunk is reported and not executed) -> ruckig at 200 Hz -> safety layer -> backend

Ends after ``max_steps`` policy steps, on success (twin), or on a SafetyError, an exception or Ctrl-C; in every
case the arm is parked (smoothly, through the same safety layer) before its motors are disabled. If parking
itself fails, the arm gets an emergency stop and the motors stay on (disabling them would let it drop).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch

from deploy.backends import ArmState
from deploy.ik import PiperIK, action_to_matrix
from deploy.safety import SafetyError, SafetyLayer
from deploy.smoothing import TICK, Smoother
from envs.piper import READY_QPOS

CONTROL_HZ = 10
TICKS_PER_STEP = round(1 / (CONTROL_HZ * TICK))  # 20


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
    refused_chunks: list = field(default_factory=list)  # (step, IK message)
    success: bool = False
    stopped_by: str = ""  # "" = finished normally, else the exception that stopped the arm
    parked: bool = False
    inference_ms: list = field(default_factory=list)


class DeployLoop:
    """``policy.predict_action(obs)`` with obs: key -> (1, To, *) tensors (E3FlowPolicy's convention);
    ``observe()`` -> the policy's per-step observation, key -> (1, *) tensors; ``base_from_world`` (4, 4) maps
    the policy's world frame to the robot base frame (identity on the real rig)."""

    def __init__(self, policy, backend, observe, clock=None, safety: SafetyLayer | None = None,
                 n_obs_steps: int = 2, base_from_world=None, is_success=None, park_qpos=READY_QPOS):
        self.policy, self.backend, self.observe = policy, backend, observe
        self.clock = clock or WallClock()
        self.ik = PiperIK()
        self.safety = safety or SafetyLayer.for_piper(ik=self.ik)
        self.n_obs_steps = n_obs_steps
        self.base_from_world = np.eye(4) if base_from_world is None else np.asarray(base_from_world, float)
        self.is_success = is_success or (lambda: False)
        self.park_qpos = np.asarray(park_qpos, float)

    # ---- one 200 Hz tick --------------------------------------------------------------------------------------
    def _tick(self, target, velocity, finger: float, fresh: bool = True) -> ArmState:
        self._t_next += TICK
        self.clock.wait_until(self._t_next)
        state = self.backend.state()
        self.safety.observed(state.t)
        q = self.safety.check(self.smoother.tick(target, velocity), self.clock.now(), watchdog=fresh)
        self.backend.command(q, finger)
        self.q_cmd, self.finger = q, finger
        return state

    def _execute(self, q_waypoints: np.ndarray, fingers: np.ndarray, result: RunResult, max_steps: int) -> None:
        for k, (q_wp, finger) in enumerate(zip(q_waypoints, fingers)):
            nxt = q_waypoints[k + 1] if k + 1 < len(q_waypoints) else q_wp
            v = (nxt - q_wp) * CONTROL_HZ
            self.safety.commanded(self.clock.now())  # a fresh waypoint: the command stream is alive
            for _ in range(TICKS_PER_STEP):
                self._tick(q_wp, v, float(finger))
            result.steps += 1
            if result.steps >= max_steps or self.is_success():
                return

    def park(self) -> None:
        """Smoothly to the park pose and to rest there, at the smoother's limits (watchdog off: limits and step
        size still hold)."""
        for _ in range(200 * 20):
            q, dq, _ = self.smoother.state
            if np.abs(q - self.park_qpos).max() < 1e-4 and np.abs(dq).max() < 1e-4:
                return
            self._tick(self.park_qpos, None, self.finger, fresh=False)
        raise SafetyError("parking did not finish within 20 s")

    # ---- the run ----------------------------------------------------------------------------------------------
    def run(self, max_steps: int) -> RunResult:
        result = RunResult()
        self.backend.connect()
        self.backend.enable()
        try:
            state = self.backend.state()
            self.safety.observed(state.t, state.q)
            self.smoother = Smoother(state.q)
            self.q_cmd, self.finger = state.q, state.finger
            self._t_next = self.clock.now()
            history: deque = deque(maxlen=self.n_obs_steps)
            while result.steps < max_steps and not self.is_success():
                obs = self.observe()
                history.append(obs)
                while len(history) < self.n_obs_steps:  # the first step fills the history
                    history.appendleft(obs)
                batch = {k: torch.stack([h[k] for h in history], 1) for k in obs}
                t0 = time.perf_counter()
                with torch.no_grad():
                    chunk = self.policy.predict_action(batch)["action"][0].double().numpy()  # (n_action_steps, 10)
                result.inference_ms.append(1000 * (time.perf_counter() - t0))
                self._t_next = self.clock.now()  # inference time passed while the arm held its target
                self.safety.commanded(self._t_next)
                ik = self.ik.solve(self._to_base(chunk), self.q_cmd)
                result.chunks += 1
                if not ik.ok:  # not executed: hold, observe again, ask for a new chunk
                    result.refused_chunks.append((result.steps, ik.message))
                    for _ in range(TICKS_PER_STEP):
                        self._tick(self.q_cmd, None, self.finger)
                    result.steps += 1
                    continue
                self._execute(ik.q, chunk[:, 9], result, max_steps)
            result.success = bool(self.is_success())
        except (Exception, KeyboardInterrupt) as e:
            result.stopped_by = f"{type(e).__name__}: {e}"
        finally:
            try:
                self.park()
                result.parked = True
            except Exception as e:  # noqa: BLE001 - reported; the motors stay on (see below)
                result.stopped_by += f"; parking failed: {type(e).__name__}: {e}"
            if result.parked:
                self.backend.disable()
            else:  # disabling would drop the arm: quick-stop it where it is and leave the motors on
                self.backend.emergency_stop()
                result.stopped_by += "; motors left enabled after an emergency stop: park the arm by hand"
            self.backend.close()
        return result

    def _to_base(self, chunk: np.ndarray) -> np.ndarray:
        return self.base_from_world @ action_to_matrix(chunk).numpy()
