"""Jerk-limited smoothing: every 200 Hz tick respects velocity, acceleration and jerk limits, follows monotone runs of
waypoints monotonically, never leaves the range of the waypoints, and ends on target."""

import numpy as np
import pytest

from robots.piper.smoothing import TICK, JointLimits, Smoother


def finite_differences(q: np.ndarray, q0: np.ndarray):
    q = np.vstack([q0, q0, q0, q])  # the arm starts at rest at q0
    v = np.diff(q, axis=0) / TICK
    a = np.diff(v, axis=0) / TICK
    j = np.diff(a, axis=0) / TICK
    return v, a, j


@pytest.mark.parametrize("seed", range(5))
def test_chunks_respect_every_limit_and_end_on_target(seed):
    rng = np.random.default_rng(seed)
    limits = JointLimits()
    q0 = rng.uniform(-1, 1, 6)
    # a 16-waypoint chunk at 10 Hz with a random smooth motion, plus one abrupt jump the smoother must absorb
    waypoints = q0 + np.cumsum(rng.uniform(-0.08, 0.08, (16, 6)), axis=0)
    waypoints[8:] += rng.uniform(-0.3, 0.3, 6)
    s = Smoother(q0, limits)
    q = s.follow(waypoints)
    v, a, j = finite_differences(q, q0)
    # ruckig's own state and the finite differences of what it commanded both stay inside the limits
    assert np.abs(v).max(0).max() <= limits.velocity.max() * (1 + 1e-3)
    assert np.all(np.abs(a).max(0) <= limits.acceleration * (1 + 1e-2) + 1e-6)
    assert np.all(np.abs(j).max(0) <= limits.jerk * (1 + 1e-2) + 1e-3)
    np.testing.assert_allclose(q[-1], waypoints[-1], atol=1e-6)
    assert len(q) >= 16 * 20  # 200 Hz over the chunk's 1.6 s
    assert np.abs(v).max() > 0.1  # it actually moves (not a trivially limit-respecting no-op)
    # never outside the per-joint range of the start and the waypoints (no winding up the other way first)
    span = np.vstack([q0, waypoints])
    assert np.all(q >= span.min(0) - 1e-9) and np.all(q <= span.max(0) + 1e-9)


def test_a_monotone_run_of_waypoints_is_followed_monotonically():
    """Along waypoints that only advance (per joint), every tick advances too and none passes the next waypoint's
    joint value before that waypoint's slot: no overshoot, no going back."""
    rng = np.random.default_rng(7)
    q0 = rng.uniform(-1, 1, 6)
    direction = rng.choice([-1.0, 1.0], 6)
    waypoints = q0 + direction * np.cumsum(rng.uniform(0.0, 0.08, (12, 6)), axis=0)
    q = Smoother(q0).follow(waypoints)
    steps = np.diff(np.vstack([q0, q]), axis=0) * direction
    assert steps.min() >= -1e-12
    for k in range(len(waypoints)):  # during slot k the arm heads for waypoint k and may not pass it
        assert np.all((q[20 * k: 20 * (k + 1)] - waypoints[k]) * direction <= 1e-9)


def test_starting_from_rest_next_to_a_limit_it_moves_away_without_passing_it():
    """The failure seen with target velocities: from rest, a chunk leading away from joint5's limit first wound
    towards it. Each tick stays between the start and the waypoints."""
    q0 = np.array([0.0, 1.6369, -1.1959, 0.0, 1.2171, 0.0])  # the old ready pose, 2.9 mrad from joint5's limit
    waypoints = q0 + np.linspace(0, 1, 8)[:, None] * np.array([0.0, -0.1, 0.05, 0.0, -0.6, 0.0])
    q = Smoother(q0).follow(waypoints)
    assert q[:, 4].max() <= q0[4] + 1e-12


def test_firmware_caps_are_above_the_defaults():
    limits = JointLimits()
    assert np.all(limits.velocity < 3.0) and np.all(limits.acceleration < 5.0)


def test_resting_on_target_with_round_off_velocity():
    """1e-15 rad/s of round-off in the state at rest on target made ruckig fail (seen in the twin: this is that
    state, digit for digit)."""
    q = np.array([0.665953998555305, 1.84583871502652, -1.396299844835602, 2.490785453503157e-05, 1.208552770875315,
                  0.665944970059083])
    s = Smoother(q)
    s.reset(q, [0, 4.640431860751627e-20, -4.235164736271502e-22, 8.788898564005346e-17, -2.220415806537755e-15, 0],
            [0, 0, 0, 0, 3.117081245895825e-19, 0])
    target = np.array([0.6659539985553052, 1.84583871502652, -1.396299844835603, 2.490785453505179e-05,
                       1.208552770875316, 0.6659449700590833])
    out = s.tick(target)
    np.testing.assert_allclose(out, target, atol=1e-12)


def test_at_rest_on_target_with_round_off_state():
    """The second round-off failure seen in the twin: 1e-16 rad/s^2 left in the state at rest on target."""
    q = np.array([0.1778469190998432, 1.736716687901541, -1.125188656272814, -0.007635899304358468,
                  1.023817201514955, 0.1826086199906987])
    s = Smoother(q)
    s.reset(q, [-8.673617379884035e-19, 0, 0, 0, 6.794863906958102e-18, 0], [0, 0, 0, 0, -2.220446049250313e-16, 0])
    target = q.copy()
    target[3] = -0.00763589930435845
    np.testing.assert_allclose(s.tick(target), target, atol=1e-12)
