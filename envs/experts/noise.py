"""Execution noise for demonstrations (DART, Laskey et al. 2017): the arm executes the expert's pose plus a slowly
drifting offset, while the file records the expert's own pose. The observations then show the arm off the expert's
path and the labels lead back to it - the corrections a cloned policy needs once its own small errors add up.

    noise = ExecutionNoise(seed, pos_sigma=0.006, rot_sigma_deg=3.0)
    executed = noise(action)                      # action (10,): the expert's; the offset drifts once per call

The offset is an Ornstein-Uhlenbeck process per episode (stationary standard deviation ``pos_sigma`` metres per
world axis and ``rot_sigma_deg`` per rotation-vector axis, correlation time ``tau`` steps), starting at zero and
seeded by the episode's seed, so a file does not depend on the number of workers. The finger opening is untouched.
"""

from __future__ import annotations

import math

import numpy as np

from contract.actions import action_to_matrix, matrix_to_action
from envs.experts.geometry import rotation

TAU_STEPS = 5.0  # correlation time: an offset lasts about the arm's 3-step lag and a few steps more


class ExecutionNoise:
    def __init__(self, seed: int, pos_sigma: float, rot_sigma_deg: float, tau: float = TAU_STEPS):
        if pos_sigma < 0 or rot_sigma_deg < 0 or tau <= 0:
            raise ValueError(f"ExecutionNoise: pos_sigma {pos_sigma}, rot_sigma_deg {rot_sigma_deg} must be >= 0 "
                             f"and tau {tau} > 0")
        self.rng = np.random.default_rng(seed)
        self.decay = math.exp(-1.0 / tau)
        self.sigma = np.r_[np.full(3, pos_sigma), np.full(3, math.radians(rot_sigma_deg))]
        self.offset = np.zeros(6)  # position (m) and rotation vector (rad), world frame

    def __call__(self, action: np.ndarray) -> np.ndarray:
        """The expert's 10-D action (10,) -> the one to execute (10,) float32, the offset drifted one step."""
        self.offset = self.decay * self.offset + math.sqrt(1 - self.decay ** 2) * self.sigma * self.rng.standard_normal(6)
        T = action_to_matrix(np.asarray(action, np.float64)).numpy()
        T[:3, 3] += self.offset[:3]
        angle = float(np.linalg.norm(self.offset[3:]))
        if angle > 1e-12:
            T[:3, :3] = rotation(self.offset[3:] / angle, angle) @ T[:3, :3]
        return matrix_to_action(T, action[9]).astype(np.float32)
