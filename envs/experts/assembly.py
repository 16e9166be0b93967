"""Assembly-v1's expert: each peg picked from above near its top and lowered into its slot, upright, squared to
the square slot."""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from envs.experts.grasps import closing_axis, upright_grasp
from envs.experts.planner import Planner
from envs.experts.skills import OPEN, hold, pick_and_place
from contract.rotations import rot_z
from envs.tasks.common import actor_matrix


def nearest_quarter_turn(R_slot: np.ndarray, up: np.ndarray):
    """orient() for pick_and_place: the quarter turns of the slot's axes (3, 3), nearest to the block's own
    first."""
    def orient(R: np.ndarray, in_hand: np.ndarray) -> list[np.ndarray]:
        options = [R_slot @ rot_z(k * math.pi / 2) for k in range(4)]
        return sorted(options, key=lambda Rk: -np.trace(Rk.T @ R))

    return orient


def assembly_expert(env) -> Iterator[np.ndarray]:
    """10-D actions (10,) that insert the cylinder, then the cuboid, each in one pick."""
    planner = Planner(env)
    u, tilt, up = planner.env, planner.base, planner.up
    half_h = u.PEG_HALF_H
    for name, peg in u.pegs.items():
        pose = actor_matrix(peg)
        closing = closing_axis(pose[:3, :3], up, tilt) if name == "cuboid" else tilt[:3, 1]
        T_grasp, approach, joints = upright_grasp(planner, pose[:3, 3] + up * (half_h - 0.012), closing, up)
        slot = u.slot_matrix(name)
        orient = nearest_quarter_turn(slot[:3, :3], up) if name == "cuboid" else None
        yield from pick_and_place(planner, peg, T_grasp, approach, lambda: slot[:3, 3] + up * (half_h + 0.002),
                                  clearance=0.03, orient=orient, approach_joints=joints)
    yield from hold(u.tcp_matrix(), OPEN, 5)
