"""deploy/safety.py: out-of-limit targets, jumps, the tcp workspace and the watchdog all stop the arm."""

import numpy as np
import pytest

from deploy.safety import SafetyError, SafetyLayer
from envs.piper import READY_QPOS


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
