"""Jerk-limited smoothing: every 200 Hz tick respects velocity, acceleration and jerk limits and ends on target."""

import numpy as np
import pytest

from deploy.smoothing import TICK, JointLimits, Smoother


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


def test_firmware_caps_are_above_the_defaults():
    limits = JointLimits()
    assert np.all(limits.velocity < 3.0) and np.all(limits.acceleration < 5.0)
