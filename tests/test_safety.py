"""deploy/safety.py: out-of-limit targets, jumps, the tcp workspace and the watchdog all stop the arm."""

import numpy as np
import pytest

from deploy.safety import SafetyError, SafetyLayer
from robots.piper import READY_QPOS


@pytest.fixture()
def safety():
    s = SafetyLayer.for_piper()
    s.observed(0.0, READY_QPOS)
    return s


def test_small_steps_inside_the_limits_pass_unchanged(safety):
    q = READY_QPOS.copy()
    for k in range(1, 20):
        q = q + np.array([0.01, 0.01, 0.01, 0.01, -0.01, 0.01])
        safety.observed(k * 0.005)
        np.testing.assert_array_equal(safety.check(q, k * 0.005), q)


def test_out_of_limit_target_is_refused_naming_the_joint(safety):
    q = READY_QPOS.copy()
    q[4] = 1.2205  # J5 stops at 1.22 rad (the ready pose sits at 1.2171)
    with pytest.raises(SafetyError, match="joint5 target 1.2205 rad is outside"):
        safety.check(q, 0.0)
    with pytest.raises(SafetyError, match="6 finite values"):
        safety.check([0, 0, np.nan, 0, 0, 0], 0.0)


def test_a_jump_is_refused(safety):
    q = READY_QPOS.copy()
    q[0] += 0.02  # more than 0.015 rad in one 5 ms tick
    with pytest.raises(SafetyError, match="joint1 would jump 0.0200"):
        safety.check(q, 0.0)


def test_tcp_below_the_table_is_refused():
    safety = SafetyLayer.for_piper(max_step=10.0)  # isolate the workspace check
    safety.observed(0.0, READY_QPOS)
    q = READY_QPOS.copy()
    q[1] += 0.8  # shoulder down: the tcp goes through the table
    assert safety.fk(q)[2, 3] < 0
    with pytest.raises(SafetyError, match="tcp z = .* would leave the workspace"):
        safety.check(q, 0.0)


def test_watchdog_stops_on_stale_feedback_and_stale_commands(safety):
    safety.check(READY_QPOS, 0.04)  # 40 ms old: still fresh
    with pytest.raises(SafetyError, match="stale joint feedback: the last frame is 60 ms old"):
        safety.check(READY_QPOS, 0.06)
    safety.observed(1.0)
    safety.commanded(0.4)
    with pytest.raises(SafetyError, match="stale commands"):
        safety.check(READY_QPOS, 1.0)
    fresh = SafetyLayer.for_piper()
    with pytest.raises(SafetyError, match="no joint feedback yet"):
        fresh.check(READY_QPOS, 0.0)


def test_parking_may_leave_a_limit_only_towards_the_inside():
    s = SafetyLayer.for_piper()
    hi5 = s.q_hi[4]
    q = READY_QPOS.copy()
    q[4] = hi5 + 0.004  # measured just past joint5's limit (e.g. a limit with a margin)
    s.observed(0.0, q)
    inward, outward = q.copy(), q.copy()
    inward[4] -= 0.002
    outward[4] += 0.001
    with pytest.raises(SafetyError, match="joint5 target"):
        s.check(inward, 0.0)  # not while running
    with pytest.raises(SafetyError, match="joint5 target"):
        s.check(outward, 0.0, watchdog=False, parking=True)
    np.testing.assert_array_equal(s.check(inward, 0.0, watchdog=False, parking=True), inward)


def test_a_joint_that_stops_following_its_commands_is_a_jam():
    s = SafetyLayer.for_piper()
    s.observed(0.0, READY_QPOS)
    q = READY_QPOS.copy()
    for k in range(1, 60):  # joint1 commanded at 2 rad/s while the arm stays put
        q = q + np.array([0.01, 0, 0, 0, 0, 0])
        s.check(q, k * 0.005, watchdog=False)
        if k < 20:  # within 0.1 rad + 0.2 s x 2 rad/s of its command: normal lag
            s.observed(k * 0.005, READY_QPOS)
    with pytest.raises(SafetyError, match="joint1 measured .* from its command .*: a jam"):
        s.observed(60 * 0.005, READY_QPOS)


def test_the_ready_pose_keeps_a_margin_from_every_limit():
    s = SafetyLayer.for_piper()
    assert np.minimum(READY_QPOS - s.q_lo, s.q_hi - READY_QPOS).min() >= 0.05
