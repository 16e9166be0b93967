"""robots/piper/kinematics.py: FK of the IK solution reproduces random reachable chunks; bad chunks are reported, not executed."""

import numpy as np
import pytest
import torch

from contract.actions import matrix_to_action
from robots.piper import READY_QPOS
from robots.piper.kinematics import PiperIK


def test_round_trip_over_random_reachable_chunks():
    torch.manual_seed(0)
    ik = PiperIK()
    lo, hi = ik.limits.numpy().T
    rng = np.random.default_rng(0)
    worst_mm = worst_deg = 0.0
    for _ in range(10):
        q_true = np.clip(READY_QPOS + np.linspace(0, 1, 16)[:, None] * rng.uniform(-0.3, 0.3, 6), lo, hi)
        T = ik.forward(q_true)
        res = ik.solve(matrix_to_action(T, np.zeros(16)), READY_QPOS)  # through the 10-D action interface
        assert res.ok, res.message
        assert np.all(res.q >= lo) and np.all(res.q <= hi)
        steps = np.abs(np.diff(np.vstack([READY_QPOS, res.q]), axis=0)).max()
        assert steps < 0.3  # continuous: no branch flips between consecutive waypoints
        pos, rot = ik.pose_error(res.q, T)
        worst_mm, worst_deg = max(worst_mm, pos.max() * 1e3), max(worst_deg, np.degrees(rot.max()))
    print(f"IK round trip: worst {worst_mm:.3f} mm, {worst_deg:.3f} deg")
    assert worst_mm < 1.0 and worst_deg < 0.5


def test_unreachable_pose_names_the_step_and_the_distance():
    ik = PiperIK()
    T = np.repeat(ik.forward(READY_QPOS)[None], 16, axis=0)
    T[5, :3, 3] += [1.0, 0.0, 0.0]
    res = ik.solve(T, READY_QPOS)
    assert not res.ok and res.message.startswith("pose 5 of 16 is unreachable: off by")


def test_nan_and_degenerate_poses_are_errors_naming_the_pose():
    ik = PiperIK()
    chunk = np.repeat(matrix_to_action(ik.forward(READY_QPOS), 0.02)[None], 4, axis=0)
    bad = chunk.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="pose action 2 is not finite"):
        ik.solve(bad, READY_QPOS)
    bad = chunk.copy()
    bad[1, 6:9] = 2 * bad[1, 3:6]  # column 2 parallel to column 1
    with pytest.raises(ValueError, match="pose action 1 has rotation columns that are zero or parallel"):
        ik.solve(bad, READY_QPOS)
    T = ik.forward(np.repeat(READY_QPOS[None], 3, axis=0))
    T[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="pose 1 is not finite"):
        ik.solve(T, READY_QPOS)


def test_a_chunk_far_from_the_current_joints_is_solved_by_continuation():
    """Waypoints leading 2 rad away in joint space (0.2 rad apart): out of the solver's reach from the current
    joints for the last ones, reached from the previous waypoint's solution."""
    ik = PiperIK()
    q_true = READY_QPOS + np.linspace(0.1, 1.0, 10)[:, None] * np.array([2.0, -0.8, 0.6, 1.4, -1.0, 1.8])
    res = ik.solve(ik.forward(q_true), READY_QPOS)
    assert res.ok, res.message
    np.testing.assert_allclose(res.q, q_true, atol=2e-3)


def test_a_branch_flip_between_waypoints_is_refused():
    """joint6 at 2.0 rad (limit 2.094) and the next pose turned 0.3 rad further about the tool axis: only the other
    wrist branch (joint4 - pi, joint5 mirrored, joint6 - pi) reaches it, a jump of pi on joint4. (The solver is
    handed that branch as a seed: from q0 alone it does not find it and reports the pose unreachable.)"""
    ik = PiperIK()
    q0 = np.array([0.0, 1.2, -1.0, 1.5, 0.5, 2.0])
    flipped = np.array([0.0, 1.2, -1.0, 1.5 - np.pi, -0.5, 2.3 - np.pi])
    np.testing.assert_allclose(ik.forward(flipped), ik.forward(q0 + [0, 0, 0, 0, 0, 0.3]), atol=1e-6)
    res = ik.solve(ik.forward(np.stack([q0, flipped])), q0, extra_seeds=flipped[None])
    assert not res.ok and res.message.startswith("pose 1 jumps"), res.message
