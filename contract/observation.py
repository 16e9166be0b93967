"""What the policy observes: the keys of an observation, the per-step input the policy takes, and the history of
the last ``n_obs_steps`` observations it is fed.

A recorded observation (the twin, the real rig, a demonstration file) holds ``point_cloud`` (N, 6),
``robot0_eye_in_hand_image`` (84, 84, 3) uint8, ``robot0_eef_pos`` (3,), ``robot0_eef_quat`` (4,) xyzw and
``robot0_gripper_qpos`` (2,), and beside them ``head_image`` (84, 84, 3) uint8, the head camera's colour image
(OPTIONAL_KEYS: recorded by the twin, the rig and collect, read only by a policy that uses it, DP); the policy
takes the same keys as float tensors, the images (3, 84, 84) in [0, 1]. Every position is in the robot base
frame (the world origin is the base); a policy input may say otherwise with ``robot0_base_pos`` (B, To, 3), the
base's position (e3flow.policy.base_position), as the equivariance tests do when they move the whole scene.
"""

from __future__ import annotations

from collections import deque

import torch

OBS_KEYS = ("point_cloud", "robot0_eye_in_hand_image", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
#: recorded where the source has them, never required of a demo file (MimicGen's have no such key)
OPTIONAL_KEYS = ("head_image",)
#: uint8 (H, W, 3) when recorded, float (3, H, W) in [0, 1] for the policy
IMAGE_KEYS = ("robot0_eye_in_hand_image", "head_image")


def to_policy_obs(obs: dict) -> dict:
    """Recorded observation (1, *) -> the policy's per-step observation (1, *): images float (1, 3, 84, 84) in [0, 1]."""
    return {k: v.permute(0, 3, 1, 2).float() / 255.0 if k in IMAGE_KEYS else v.float() for k, v in obs.items()}


class ObservationHistory:
    """The last ``n_steps`` per-step observations (key -> (B, *) tensors); the first one of an episode fills the
    whole history. ``stacked()`` gives the policy's input, key -> (B, n_steps, *)."""

    def __init__(self, n_steps: int):
        self.n_steps = n_steps
        self.reset()

    def reset(self) -> None:
        self.frames: deque = deque(maxlen=self.n_steps)

    def push(self, obs: dict) -> None:
        self.frames.append(obs)
        while len(self.frames) < self.n_steps:  # the first step fills the history
            self.frames.appendleft(obs)

    def stacked(self) -> dict:
        return {k: torch.stack([o[k] for o in self.frames], 1) for k in self.frames[-1]}
