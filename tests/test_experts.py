"""The experts' orientation maths (pure numpy; the experts themselves run in test_collect and the benchmark)."""

import math

import numpy as np
import pytest

from envs.experts import _angle, align_axis, align_to, faces_down, frame, rotation

UP = np.array([0.0, 0.0, 1.0])


def random_rotations(n: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    return q * np.linalg.det(q)[:, None, None]  # det +1


@pytest.mark.parametrize("k", [0, 1, 2])
def test_align_axis_is_the_smallest_turn_onto_the_direction(k):
    rng = np.random.default_rng(k)
    for R in random_rotations(20, k):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        out = align_axis(R, k, d)
        np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(out[:, k], d, atol=1e-12)
        # the turn from R is exactly the angle between its axis k and d: nothing more
        assert _angle((np.trace(out @ R.T) - 1) / 2) == pytest.approx(_angle(R[:, k] @ d), abs=1e-6)
    R = random_rotations(1, 9)[0]
    np.testing.assert_allclose(align_axis(R, k, -R[:, k])[:, k], -R[:, k], atol=1e-12)  # antiparallel
    np.testing.assert_allclose(align_axis(R, k, R[:, k]), R, atol=1e-12)  # already aligned


def test_faces_down_turns_a_steep_grasp_back_towards_vertical():
    """A block grasped along a 60 deg slope's normal: set down on the face nearest to up (its x, 30 deg from
    vertical on the board), the tool would be horizontal; faces_down puts first the face that stands the tool
    straight down, and every option keeps a face down."""
    slope = rotation(np.array([0.0, 1.0, 0.0]), -math.radians(60))  # the block's frame on the board
    tcp = frame(-slope[:, 2], slope[:, 1], np.zeros(3))  # tool along the normal, closing across the block
    block = np.eye(4)
    block[:3, :3] = slope
    in_hand = np.linalg.inv(tcp) @ block
    lean = lambda R: _angle(-(R @ np.linalg.inv(in_hand)[:3, :3])[:, 2] @ UP)
    nearest_up = align_to(slope, UP)
    assert lean(nearest_up) == pytest.approx(90, abs=1e-6)
    options = faces_down(UP)(nearest_up, in_hand)
    assert len(options) == 6 * 24
    assert lean(options[0]) == pytest.approx(0, abs=1e-6)
    for R in options:
        assert np.max(np.abs(R.T @ UP)) == pytest.approx(1.0, abs=1e-9)  # one of its axes is vertical
