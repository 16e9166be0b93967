"""deploy/ik.py: FK of the IK solution reproduces random reachable chunks; bad chunks are reported, not executed."""

import numpy as np
import torch

from deploy.ik import PiperIK, action_to_matrix, matrix_to_action
from envs.piper import READY_QPOS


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


def test_action_matrix_round_trip_orthonormalises():
    a = np.array([0.3, 0.0, 0.1, 1.0, 0.1, 0.0, 0.0, 1.0, 0.2, 0.02])  # slightly non-orthogonal columns
    T = action_to_matrix(a).numpy()
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(matrix_to_action(T, 0.02)[:3], a[:3])
