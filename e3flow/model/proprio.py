"""Proprioception as spherical features, and 10-D actions <-> irreps."""

from __future__ import annotations

import torch

from e3flow.model.irreps import num_coefficients

#: irreps channels per observation step: ch0 = (gripper[0], eef position), ch1..3 = (gripper[1] | 0, column i)
PROPRIO_CHANNELS = 4
#: irreps channels of one action step: ch0 = (gripper, position), ch1 = column 1, ch2 = column 2
ACTION_CHANNELS = 3


def quat_xyzw_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) in xyzw order -> rotation matrices (..., 3, 3); q and -q give the same R."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).unflatten(-1, (3, 3))


def matrix_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) xyzw with w >= 0 (Shepperd's method)."""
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


def proprio_to_irreps(eef_pos: torch.Tensor, eef_rot: torch.Tensor, gripper: torch.Tensor, lmax: int) -> torch.Tensor:
    """eef_pos (..., 3) (centred), eef_rot (..., 3, 3), gripper (..., 2) -> (..., (lmax+1)^2, 4).

    Position and the three rotation columns are l=1 vectors (columns rotate with the world: R -> gR); the two
    gripper finger positions are l=0 scalars.
    """
    x = eef_pos.new_zeros(*eef_pos.shape[:-1], num_coefficients(lmax), PROPRIO_CHANNELS)
    x[..., 1:4, 0] = eef_pos
    x[..., 1:4, 1:4] = eef_rot
    x[..., 0, 0:2] = gripper
    return x


def action_to_irreps(action: torch.Tensor, lmax: int) -> torch.Tensor:
    """Actions (..., 10) = [position, column 1, column 2, gripper] -> (..., (lmax+1)^2, 3)."""
    x = action.new_zeros(*action.shape[:-1], num_coefficients(lmax), ACTION_CHANNELS)
    x[..., 1:4, :] = action[..., :9].unflatten(-1, (3, 3)).transpose(-1, -2)
    x[..., 0, 0] = action[..., 9]
    return x


def irreps_to_action(x: torch.Tensor) -> torch.Tensor:
    """(..., (lmax+1)^2, 3) -> (..., 10); the inverse of :func:`action_to_irreps` on its image."""
    return torch.cat([x[..., 1:4, :].transpose(-1, -2).flatten(-2), x[..., 0, :1]], dim=-1)
