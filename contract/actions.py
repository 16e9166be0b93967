"""The 10-D action: an absolute TCP pose [position (3), rotation column 1 (3), rotation column 2 (3), gripper (1)],
and its one conversion to and from homogeneous 4x4 poses."""

from __future__ import annotations

import numpy as np
import torch

ACTION_DIM = 10
ACTION_PARTS = {"position": slice(0, 3), "rotation": slice(3, 9), "gripper": slice(9, 10)}


def gram_schmidt(cols: torch.Tensor) -> torch.Tensor:
    """Two rotation columns (..., 6), possibly noisy -> the orthonormalised pair (..., 6)."""
    a, b = cols[..., :3], cols[..., 3:]
    c1 = a / a.norm(dim=-1, keepdim=True)
    b = b - (c1 * b).sum(-1, keepdim=True) * c1
    return torch.cat([c1, b / b.norm(dim=-1, keepdim=True)], -1)


def action_to_matrix(action: np.ndarray | torch.Tensor) -> torch.Tensor:
    """10-D actions (..., 10) [position, column 1, column 2, gripper] -> homogeneous TCP poses (..., 4, 4);
    ValueError naming the pose for a non-finite one or for rotation columns that are zero or parallel."""
    a = torch.as_tensor(action, dtype=torch.float64)
    check_pose_actions(a)
    cols = gram_schmidt(a[..., 3:9])
    c1, c2 = cols[..., :3], cols[..., 3:]
    T = torch.zeros(*a.shape[:-1], 4, 4, dtype=torch.float64)
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = c1, c2, torch.linalg.cross(c1, c2)
    T[..., :3, 3] = a[..., :3]
    T[..., 3, 3] = 1.0
    return T


def check_pose_actions(a: torch.Tensor, min_norm: float = 1e-6) -> None:
    """ValueError naming the first of the actions (..., 10) that is non-finite or whose rotation columns are
    zero or parallel (nothing to orthonormalise: Gram-Schmidt would return NaN)."""
    if a.shape[-1:] != (ACTION_DIM,):
        raise ValueError(f"pose actions must be (..., 10), got shape {tuple(a.shape)}")
    flat = a.reshape(-1, ACTION_DIM)
    c1, c2 = flat[:, 3:6], flat[:, 6:9]
    finite = torch.isfinite(flat).all(-1)
    rank_two = (c1.norm(dim=-1) > min_norm) & (torch.linalg.cross(c1, c2).norm(dim=-1) > min_norm * c2.norm(dim=-1))
    for k in torch.nonzero(~finite | ~rank_two).flatten().tolist():
        what = "is not finite" if not finite[k] else "has rotation columns that are zero or parallel"
        raise ValueError(f"pose action {k} {what}: {np.round(flat[k].numpy(), 4).tolist()}")


def matrix_to_action(T: np.ndarray | torch.Tensor, gripper) -> np.ndarray:
    """Poses (..., 4, 4) and gripper values (...) -> 10-D actions (..., 10)."""
    T = np.asarray(T)
    return np.concatenate([T[..., :3, 3], T[..., :3, 0], T[..., :3, 1], np.asarray(gripper)[..., None]], -1)
