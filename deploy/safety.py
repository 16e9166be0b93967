"""The safety layer between the smoother and the arm, always on: every joint target of every 200 Hz tick passes
through ``SafetyLayer.check`` before a backend may send it.

    safety = SafetyLayer.for_piper()
    safety.observed(t)               # each joint feedback frame
    q_send = safety.check(q_target, now)  # raises SafetyError: outside a joint limit, a jump, tcp outside the
                                          # workspace, stale feedback or stale commands

A SafetyError is never caught inside the loop: the run stops the arm (holds the last safe target), parks and
only then disables the motors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class SafetyError(RuntimeError):
    """A target or the loop's state that must stop the arm."""


@dataclass(frozen=True)
class SafetyLimits:
    q_lo: tuple  # rad, per joint: the URDF's (= the SDK's) limits, which the IK also keeps, less any margin
    q_hi: tuple
    max_step: float = 0.015  # rad per 200 Hz tick for any joint (3 rad/s, the firmware's cap)
    tcp_lo: tuple = (-0.05, -0.45, 0.003)  # m, base frame: the table top is z = 0
    tcp_hi: tuple = (0.60, 0.45, 0.60)
    stale_feedback_s: float = 0.05  # joint feedback older than this stops the arm (the arm reports at 200 Hz)
    stale_command_s: float = 0.5  # no new chunk for this long after the last waypoint was consumed


class SafetyLayer:
    def __init__(self, limits: SafetyLimits, forward_kinematics):
        self.limits = limits
        self.fk = forward_kinematics  # (6,) joints -> (4, 4) tcp pose in the base frame
        self.q_lo, self.q_hi = np.asarray(limits.q_lo, float), np.asarray(limits.q_hi, float)
        self.last_sent: np.ndarray | None = None
        self.last_feedback_t: float | None = None
        self.last_command_t: float | None = None

    @classmethod
    def for_piper(cls, margin: float = 0.0, ik=None, **overrides) -> "SafetyLayer":
        """Limits from the PIPER URDF; ``ik`` (a PiperIK) lends its chain for the tcp check."""
        from deploy.ik import PiperIK

        ik = ik or PiperIK()
        lo, hi = ik.limits.numpy().T
        limits = SafetyLimits(tuple(lo + margin), tuple(hi - margin), **overrides)
        return cls(limits, lambda q: ik.forward(np.asarray(q, float)))

    # ---- the watchdog ------------------------------------------------------------------------------------------
    def observed(self, t: float, q: np.ndarray | None = None) -> None:
        """A joint feedback frame arrived at time t (s); the first one also anchors the step check."""
        self.last_feedback_t = t
        if self.last_sent is None and q is not None:
            self.last_sent = np.asarray(q, float).copy()

    def commanded(self, t: float) -> None:
        """A new chunk of waypoints arrived at time t (s)."""
        self.last_command_t = t

    def check_fresh(self, now: float) -> None:
        if self.last_feedback_t is None:
            raise SafetyError("no joint feedback yet: the arm's state is unknown")
        age = now - self.last_feedback_t
        if age > self.limits.stale_feedback_s:
            raise SafetyError(f"stale joint feedback: the last frame is {age * 1000:.0f} ms old "
                              f"(limit {self.limits.stale_feedback_s * 1000:.0f} ms)")
        if self.last_command_t is not None and now - self.last_command_t > self.limits.stale_command_s:
            raise SafetyError(f"stale commands: no new chunk for {now - self.last_command_t:.2f} s "
                              f"(limit {self.limits.stale_command_s} s)")

    # ---- targets -----------------------------------------------------------------------------------------------
    def check(self, q_target, now: float, watchdog: bool = True) -> np.ndarray:
        """The target to send this tick, unchanged, or SafetyError naming what is wrong. ``watchdog=False``
        (parking only) skips the staleness checks: the way home must not stop half-way."""
        q = np.asarray(q_target, float).reshape(-1)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise SafetyError(f"joint target must be 6 finite values, got {np.asarray(q_target).tolist()}")
        if watchdog:
            self.check_fresh(now)
        for i in np.flatnonzero((q < self.q_lo) | (q > self.q_hi)):
            raise SafetyError(f"joint{i + 1} target {q[i]:.4f} rad is outside its limits "
                              f"[{self.q_lo[i]:.4f}, {self.q_hi[i]:.4f}]")
        if self.last_sent is None:
            raise SafetyError("no reference for the step check: call observed(t, q) with the measured joints first")
        step = np.abs(q - self.last_sent)
        if step.max() > self.limits.max_step:
            i = int(step.argmax())
            raise SafetyError(f"joint{i + 1} would jump {step[i]:.4f} rad in one tick (limit {self.limits.max_step})")
        p = self.fk(q)[:3, 3]
        lo, hi = np.asarray(self.limits.tcp_lo), np.asarray(self.limits.tcp_hi)
        for k in np.flatnonzero((p < lo) | (p > hi)):
            raise SafetyError(f"tcp {'xyz'[k]} = {p[k]:.3f} m would leave the workspace [{lo[k]}, {hi[k]}]")
        self.last_sent = q.copy()
        return q
