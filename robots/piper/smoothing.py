"""Jerk-limited joint trajectories at 200 Hz through the IK waypoints of an action chunk (ruckig, online).

    smoother = Smoother(q_now)
    q = smoother.tick(target)                                  # one 200 Hz tick towards a waypoint (6,)
    ticks = smoother.follow(waypoints, waypoint_dt=0.1)        # (T, 6) at the policy's 10 Hz -> (N, 6) at 200 Hz

Every tick asks ruckig for the time-optimal next state that comes to rest at the current waypoint; the next
waypoint replaces it when its 10 Hz slot begins. This is how the twin executes its pose actions and so how every
demonstration was executed, and it cannot overshoot: at each tick the arm can still stop at its current waypoint,
so along a monotone run of waypoints a joint never passes the last one, and where they turn back it stops at or
before the waypoint it was heading for. The commanded joints stay inside the per-joint range of the start and
the waypoints (a target *velocity* towards the next waypoint, tried before, wound joints the other way first when
the arm started from rest, towards a limit). Velocity, acceleration and jerk stay within ``JointLimits`` (below
the PIPER firmware's caps of 3 rad/s and 5 rad/s^2). Never use ruckig's ``intermediate_positions``: the community
build sends those to a cloud service.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig, RuckigError

TICK = 1 / 200
SNAP = 1e-9  # rad, rad/s, rad/s^2: round-off below this is snapped to zero (ruckig fails on it at rest)


@dataclass
class JointLimits:
    """Per-joint limits for the smoothed trajectory (rad/s, rad/s^2, rad/s^3); defaults sit below the firmware caps."""

    velocity: np.ndarray = field(default_factory=lambda: np.full(6, 2.5))
    acceleration: np.ndarray = field(default_factory=lambda: np.full(6, 4.0))
    jerk: np.ndarray = field(default_factory=lambda: np.full(6, 40.0))


class Smoother:
    def __init__(self, q: np.ndarray, limits: JointLimits | None = None, dt: float = TICK):
        self.limits = limits or JointLimits()
        self.dt = dt
        self.otg = Ruckig(6, dt)
        self.inp, self.out = InputParameter(6), OutputParameter(6)
        self.inp.max_velocity = list(self.limits.velocity)
        self.inp.max_acceleration = list(self.limits.acceleration)
        self.inp.max_jerk = list(self.limits.jerk)
        self.reset(q)

    def reset(self, q, dq=None, ddq=None) -> None:
        """Start from joint state q (and velocity, acceleration; default at rest)."""
        self.inp.current_position = list(np.asarray(q, float))
        self.inp.current_velocity = list(np.zeros(6) if dq is None else np.asarray(dq, float))
        self.inp.current_acceleration = list(np.zeros(6) if ddq is None else np.asarray(ddq, float))

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) after the last tick."""
        return (np.array(self.inp.current_position), np.array(self.inp.current_velocity),
                np.array(self.inp.current_acceleration))

    def tick(self, target: np.ndarray) -> np.ndarray:
        """One 200 Hz step towards rest at ``target`` (6,); returns the new position."""
        target = [float(x) for x in target]
        # Round-off (1e-15 rad/s, 1e-16 rad off the target at rest) makes ruckig fail to find a profile: snap such
        # values (1e-9 rad is far below the encoders' 1e-5 rad). Plain floats: six of them cost less than numpy's
        # per-call overhead on this 200 Hz path.
        inp = self.inp
        q, dq, ddq = inp.current_position, inp.current_velocity, inp.current_acceleration
        for i in range(6):
            dq[i] = 0.0 if abs(dq[i]) < SNAP else dq[i]
            ddq[i] = 0.0 if abs(ddq[i]) < SNAP else ddq[i]
            if dq[i] == ddq[i] == 0.0 and abs(q[i] - target[i]) < SNAP:
                q[i] = target[i]
        inp.current_position, inp.current_velocity, inp.current_acceleration = q, dq, ddq
        inp.target_position = target
        inp.target_velocity = [0.0] * 6
        inp.target_acceleration = [0.0] * 6
        try:
            result = self.otg.update(self.inp, self.out)
        except RuckigError as e:  # its message holds the full input
            raise RuntimeError(f"ruckig failed towards {np.round(target, 4).tolist()}: {e}") from e
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig failed ({result}) towards {np.round(target, 4).tolist()}")
        self.out.pass_to_input(self.inp)
        return np.array(self.out.new_position)

    def follow(self, waypoints: np.ndarray, waypoint_dt: float = 0.1, settle: bool = True) -> np.ndarray:
        """Waypoints (T, 6), each the target for ``waypoint_dt`` seconds -> positions (N, 6) at 200 Hz; with
        ``settle`` the last waypoint is held until the arm is at rest there."""
        waypoints = np.asarray(waypoints, float)
        ticks_per = max(1, round(waypoint_dt / self.dt))
        out = [self.tick(target) for target in waypoints for _ in range(ticks_per)]
        while settle and not self.at_rest(waypoints[-1]):
            out.append(self.tick(waypoints[-1]))
            if len(out) > 200 * 60:
                raise RuntimeError("trajectory did not settle within a minute")
        return np.array(out)

    def at_rest(self, q, tol: float = 1e-6) -> bool:
        """At rest on q (6,), within tol (rad and rad/s)."""
        pos, vel, _ = self.state
        return bool(np.abs(pos - q).max() < tol and np.abs(vel).max() < tol)
