"""The safety layer between the smoother and the arm, always on: every joint target of every 200 Hz tick passes
through ``SafetyLayer.check`` before a backend may send it.

    safety = SafetyLayer.for_piper()
    safety.observed(t, q)            # each joint feedback frame (time, measured joints): raises SafetyError on
                                     # a jam (the measured joints far from the last sent target)
    q_send = safety.check(q_target, now)  # raises SafetyError: outside a joint limit, a jump, tcp outside the
                                          # workspace, stale feedback or stale commands
    q_send = safety.check(q_home, now, parking=True)  # parking: limits may be left only towards the inside

A SafetyError is never caught inside the loop: the run stops the arm (holds the last safe target), parks and
only then disables the motors.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from robots.piper.kinematics import PiperIK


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
    # Tracking: a joint measured further than max_tracking_error + tracking_lag_s x (its fastest commanded speed
    # over the last 2 tracking_lag_s) from its command is jammed. The twin's PD drives lag 0.1-0.16 s (0.4 rad on
    # joint6 at 2.5 rad/s); the real arm's servo lag is to be measured on the rig.
    max_tracking_error: float = 0.1  # rad
    tracking_lag_s: float = 0.2


class SafetyLayer:
    def __init__(self, limits: SafetyLimits, forward_kinematics):
        self.limits = limits
        self.fk = forward_kinematics  # (6,) joints -> (4, 4) tcp pose in the base frame
        self.q_lo, self.q_hi = np.asarray(limits.q_lo, float), np.asarray(limits.q_hi, float)
        self.last_sent: np.ndarray | None = None
        self.last_tcp: np.ndarray | None = None  # (3,) tcp position of last_sent, for parking's inward rule
        self.sent: deque[tuple[float, np.ndarray]] = deque(maxlen=200)  # (time, target) of the last second
        self.last_feedback_t: float | None = None
        self.last_command_t: float | None = None

    @classmethod
    def for_piper(cls, margin: float = 0.0, ik=None, **overrides) -> "SafetyLayer":
        """Limits from the PIPER URDF; ``ik`` (a PiperIK) lends its chain for the tcp check."""
        ik = ik or PiperIK()
        lo, hi = ik.limits.numpy().T
        limits = SafetyLimits(tuple(lo + margin), tuple(hi - margin), **overrides)
        return cls(limits, lambda q: ik.forward(np.asarray(q, float)))

    # ---- the watchdog ------------------------------------------------------------------------------------------
    def observed(self, t: float, q=None) -> None:
        """A joint feedback frame measured at time t (s) with joints q (6,); the first one anchors the step check,
        later ones are compared with the target that had been sent by time t (tracking error)."""
        self.last_feedback_t = t
        if q is None:
            return
        q = np.asarray(q, float)
        if self.last_sent is None:
            self.last_sent = q.copy()
            return
        sent = self.last_sent
        for t_sent, q_sent in reversed(self.sent):  # the latest target sent at or before the measurement
            sent = q_sent
            if t_sent <= t:
                break
        err, limit = np.abs(q - sent), self.tracking_limit(t)
        if not np.isfinite(err).all() or (err > limit).any():
            i = int(np.nan_to_num(err - limit, nan=np.inf).argmax())
            raise SafetyError(f"joint{i + 1} measured {q[i]:.4f} rad is {err[i]:.3f} rad from its command "
                              f"{sent[i]:.4f} (limit {limit[i]:.3f} at its speed): a jam or a collision")

    def tracking_limit(self, t: float) -> np.ndarray:
        """(6,) rad: how far each joint may trail its command at time t, given how fast it was commanded."""
        lag = self.limits.tracking_lag_s
        recent = [(ts, q) for ts, q in self.sent if ts >= t - 2 * lag]
        speed = np.zeros(6)
        if len(recent) > 1:
            times = np.array([ts for ts, _ in recent])
            qs = np.array([q for _, q in recent])
            dt = np.maximum(np.diff(times), 1e-6)[:, None]
            speed = np.abs(np.diff(qs, axis=0) / dt).max(0)
        return self.limits.max_tracking_error + lag * speed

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
    def check(self, q_target, now: float, watchdog: bool = True, parking: bool = False) -> np.ndarray:
        """The target to send this tick, unchanged, or SafetyError naming what is wrong. ``watchdog=False``
        (parking) skips the staleness checks: the way home must not stop half-way. ``parking=True`` lets a joint
        or the tcp be outside its limits as long as it is no further outside than the last sent target: parking
        may always move towards the inside."""
        q = np.asarray(q_target, float).reshape(-1)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise SafetyError(f"joint target must be 6 finite values, got {np.asarray(q_target).tolist()}")
        if watchdog:
            self.check_fresh(now)
        if self.last_sent is None:
            raise SafetyError("no reference for the step check: call observed(t, q) with the measured joints first")
        outside = self._outside(q, self.q_lo, self.q_hi, self.last_sent, parking)
        for i in np.flatnonzero(outside):
            raise SafetyError(f"joint{i + 1} target {q[i]:.4f} rad is outside its limits "
                              f"[{self.q_lo[i]:.4f}, {self.q_hi[i]:.4f}]")
        step = np.abs(q - self.last_sent)
        if step.max() > self.limits.max_step:
            i = int(step.argmax())
            raise SafetyError(f"joint{i + 1} would jump {step[i]:.4f} rad in one tick (limit {self.limits.max_step})")
        p = self.fk(q)[:3, 3]
        lo, hi = np.asarray(self.limits.tcp_lo), np.asarray(self.limits.tcp_hi)
        if parking and self.last_tcp is None:  # nothing sent yet: the measured joints' tcp
            self.last_tcp = self.fk(self.last_sent)[:3, 3]
        for k in np.flatnonzero(self._outside(p, lo, hi, self.last_tcp, parking)):
            raise SafetyError(f"tcp {'xyz'[k]} = {p[k]:.3f} m would leave the workspace [{lo[k]}, {hi[k]}]")
        self.last_sent, self.last_tcp = q.copy(), p
        self.sent.append((now, self.last_sent))
        return q

    @staticmethod
    def _outside(x, lo, hi, x_last, parking: bool) -> np.ndarray:
        """Which entries of x break [lo, hi]; when parking, only those further outside than x_last."""
        excess = np.maximum(lo - x, x - hi)
        if not parking:
            return excess > 0
        return (excess > 0) & (excess > np.maximum(lo - x_last, x_last - hi) + 1e-12)
