"""robots/piper/kinematics.py: FK of the IK solution reproduces random reachable chunks; bad chunks are reported, not executed."""

import numpy as np
import pytest
import torch

from contract.actions import matrix_to_action
from robots.piper import READY_QPOS
from robots.piper.kinematics import PROJECT_POS, PROJECT_ROT, PiperIK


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


# ---- solve_nearest: the rule the twin and the deploy loop share for imperfect poses -----------------------------
def bound_miss(ik, q, T):
    pos, rot = ik.pose_error(q, np.broadcast_to(T, (*np.shape(q)[:-1], 4, 4)))
    return np.hypot(pos / PROJECT_POS, rot / PROJECT_ROT)  # what solve_nearest's refinement minimises


def test_a_pose_2_cm_out_of_reach_is_projected_onto_the_nearest_reachable_one():
    ik = PiperIK()
    lo, hi = ik.limits.numpy().T
    T = ik.forward(READY_QPOS)
    T[0, 3] += 0.064 + 0.02  # 6.4 cm ahead of the ready tcp (same orientation) is the edge of reach, measured
    assert not ik.solve(T[None], READY_QPOS, extra_seeds=ik.nearby_seeds(T, 32)).ok  # out of reach from anywhere
    res = ik.solve_nearest(T[None], READY_QPOS)
    assert res.status == ("projected",) and not res.ok and "projected" in res.message
    assert np.all(res.q >= lo) and np.all(res.q <= hi) and np.abs(res.q[0] - READY_QPOS).max() <= ik.max_step
    pos, rot = ik.pose_error(res.q, T[None])
    np.testing.assert_allclose([pos[0], rot[0]], [res.pos_err[0], res.rot_err[0]])  # the reported miss is FK's
    assert pos[0] <= PROJECT_POS and rot[0] <= PROJECT_ROT
    # the nearest found, up to the refinement's 15 iterations: no joints 0.005-0.02 rad around it come closer by more
    # than 0.03 in the bound's metric (3 cm weighs like 20 deg: 0.03 = 0.9 mm or 0.6 deg), no atlas sample closer at all
    m = bound_miss(ik, res.q[0], T)
    rng = np.random.default_rng(0)
    around = np.clip(res.q[0] + rng.normal(0, 1, (3000, 6)) * rng.choice([0.005, 0.01, 0.02], (3000, 1)), lo, hi)
    assert bound_miss(ik, around, T).min() > m - 0.03
    ik.nearby_seeds(T)
    assert bound_miss(ik, ik._atlas[0], T).min() > m


def test_a_pose_20_cm_out_of_reach_is_held_and_the_chunk_goes_on_from_there():
    ik = PiperIK()
    T = np.repeat(ik.forward(READY_QPOS)[None], 3, axis=0)
    T[1, 0, 3] += 0.064 + 0.2
    T[2, 1, 3] += 0.01  # reachable again: solved from the held joints
    res = ik.solve_nearest(T, READY_QPOS)
    assert res.status == ("exact", "held", "exact"), res.status
    np.testing.assert_array_equal(res.q[1], res.q[0])
    assert res.pos_err[1] > 0.1 and res.message.startswith("pose 1 of 3 is unreachable: held")
    assert ik.solve_nearest(T[:1], READY_QPOS).ok


def test_a_pose_only_reachable_past_a_joint_limit_is_projected_inside_the_limits():
    """joint6 0.15 rad past its limit: the nearest reachable pose has joint6 at the limit, ~8.6 deg about the tool
    axis short (joint 1 and 4 buy back a few degrees); the other wrist branch would be a jump."""
    ik = PiperIK()
    lo, hi = ik.limits.numpy().T
    q_past = READY_QPOS.copy()
    q_past[5] = hi[5] + 0.15
    seed = q_past.copy()
    seed[5] = hi[5] - 0.05
    res = ik.solve_nearest(ik.forward(q_past)[None], seed)
    assert res.status == ("projected",)
    assert np.all(res.q >= lo) and np.all(res.q <= hi) and res.q[0, 5] == pytest.approx(hi[5])
    assert res.pos_err[0] < 0.005 and np.radians(3) < res.rot_err[0] < 0.15


def test_a_pose_reachable_only_by_a_jump_is_held_not_labelled_exact():
    """The wrist turned 80 deg in one policy step: the solver converges, but only 1.4 rad from the previous waypoint
    (more than max_step), so the rule holds. It came back "exact" and was executed while np.nan_to_num turned the
    "no candidate" score inf into the largest finite float."""
    ik = PiperIK()
    q_far = READY_QPOS.copy()
    q_far[5] += np.radians(80)
    T = ik.forward(q_far)
    assert ik.solve(T[None], q_far).ok  # reachable
    res = ik.solve_nearest(T[None], READY_QPOS)
    assert res.status == ("held",) and not res.ok, res.status
    np.testing.assert_array_equal(res.q[0], READY_QPOS)
    assert res.rot_err[0] == pytest.approx(np.radians(80), abs=1e-3)  # the held joints' miss, measured against the pose
