"""Rotations: unit quaternions in xyzw order <-> rotation matrices (one torch implementation; numpy arrays go
through it in float64), and the elementary rotations about x, y and z."""

from __future__ import annotations

import math

import numpy as np
import torch


def quat_xyzw_to_matrix(q):
    """Unit quaternions (..., 4) in xyzw order -> rotation matrices (..., 3, 3); q and -q give the same R.
    A torch tensor gives a tensor of its dtype; a numpy array (or list) gives a float64 array."""
    if not torch.is_tensor(q):
        return quat_xyzw_to_matrix(torch.as_tensor(q, dtype=torch.float64)).numpy()
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).unflatten(-1, (3, 3))


def matrix_to_quat_xyzw(R):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) xyzw with w >= 0 (Shepperd's method).
    A torch tensor gives a tensor of its dtype; a numpy array (or list) gives a float64 array."""
    if not torch.is_tensor(R):
        return matrix_to_quat_xyzw(torch.as_tensor(R, dtype=torch.float64)).numpy()
    m = R
    diag = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    trace = diag.sum(-1)
    # four candidate solutions; take the numerically largest denominator per matrix
    cands = torch.stack([
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
        torch.stack([1 + 2 * diag[..., 0] - trace, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
        torch.stack([m[..., 0, 1] + m[..., 1, 0], 1 + 2 * diag[..., 1] - trace, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * diag[..., 2] - trace, m[..., 1, 0] - m[..., 0, 1]], -1),
    ], -2)
    best = torch.stack([trace, diag[..., 0], diag[..., 1], diag[..., 2]], -1).argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return q * torch.where(q[..., 3:] < 0, -1.0, 1.0)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
