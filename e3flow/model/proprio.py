"""Proprioception as spherical features, and 10-D actions <-> irreps."""

from __future__ import annotations

import torch

from e3flow.model.irreps import num_coefficients

#: irreps channels per observation step: ch0 = (gripper[0], eef position), ch1..3 = (gripper[1] | 0, column i),
#: with the base: ch4 = (0, robot base position)
PROPRIO_CHANNELS = 4
#: irreps channels of one action step: ch0 = (gripper, position), ch1 = column 1, ch2 = column 2
ACTION_CHANNELS = 3


def proprio_to_irreps(eef_pos: torch.Tensor, eef_rot: torch.Tensor, gripper: torch.Tensor, lmax: int,
                      base_pos: torch.Tensor | None = None) -> torch.Tensor:
    """eef_pos (..., 3) (centred), eef_rot (..., 3, 3), gripper (..., 2)[, base_pos (..., 3) (centred)]
    -> (..., (lmax+1)^2, 4 or 5).

    Position and the three rotation columns are l=1 vectors (columns rotate with the world: R -> gR); the two
    gripper finger positions are l=0 scalars; the robot base's position, when given, is one more l=1 vector.
    """
    x = eef_pos.new_zeros(*eef_pos.shape[:-1], num_coefficients(lmax), PROPRIO_CHANNELS + (base_pos is not None))
    x[..., 1:4, 0] = eef_pos
    x[..., 1:4, 1:4] = eef_rot
    x[..., 0, 0:2] = gripper
    if base_pos is not None:
        x[..., 1:4, 4] = base_pos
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
