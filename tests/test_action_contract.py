"""The 10-D action contract [position, rotation column 1, rotation column 2, gripper] <-> 4x4 TCP pose, column by
column, for rotations that are not the identity and for rotation columns that Gram-Schmidt must repair."""

import numpy as np
import torch
from e3nn import o3

from contract.actions import action_to_matrix, matrix_to_action


def rotations_and_positions(n=4):
    torch.manual_seed(0)
    R = o3.rand_matrix(n, dtype=torch.float64).numpy()
    assert np.abs(R - np.eye(3)).max(axis=(1, 2)).min() > 0.1  # none of them close to the identity
    return R, np.random.default_rng(0).uniform(-0.5, 0.5, (n, 3))


def test_each_action_column_lands_in_its_matrix_column():
    R, p = rotations_and_positions()
    grip = np.array([0.0, 0.01, 0.02, 0.035])
    a = np.concatenate([p, R[:, :, 0], R[:, :, 1], grip[:, None]], -1)
    T = action_to_matrix(a).numpy()
    np.testing.assert_allclose(T[:, :3, 3], p, atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 0], R[:, :, 0], atol=1e-12)  # action column 1 -> matrix column 0
    np.testing.assert_allclose(T[:, :3, 1], R[:, :, 1], atol=1e-12)  # action column 2 -> matrix column 1
    np.testing.assert_allclose(T[:, :3, 2], np.cross(R[:, :, 0], R[:, :, 1]), atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 2], R[:, :, 2], atol=1e-12)  # right-handed: the rotation itself
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (4, 1)))
    np.testing.assert_allclose(matrix_to_action(T, grip), a, atol=1e-12)  # and back, gripper included


def test_gram_schmidt_normalises_column_1_and_orthogonalises_column_2_against_it():
    R, p = rotations_and_positions()
    c1 = 3.0 * R[:, :, 0]  # the right direction, the wrong length
    c2 = 0.5 * R[:, :, 1] + 0.8 * R[:, :, 0]  # leans towards column 1, the wrong length
    T = action_to_matrix(np.concatenate([p, c1, c2, np.zeros((4, 1))], -1)).numpy()
    np.testing.assert_allclose(T[:, :3, :3], R, atol=1e-12)  # column 1 kept in direction, column 2 rebuilt
    np.testing.assert_allclose(T[:, :3, 3], p, atol=1e-12)
