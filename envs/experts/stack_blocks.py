"""StackBlocks-v1's expert: the red block from the slope to a free spot on the table, then the green one onto it."""

from __future__ import annotations

from functools import partial
from typing import Iterator

import numpy as np

from envs.experts.grasps import lying_grasp
from envs.experts.planner import Planner
from envs.experts.skills import OPEN, Skill, faces_down, hold, pick_and_place, retried


def pick_block(planner: Planner, block, place_at) -> Skill:
    """pick_and_place of one block (an actor) from where it lies now, set down on a face at ``place_at()``."""
    size = planner.env.BLOCK
    T_grasp, approach, joints = lying_grasp(planner, block, [size / 2] * 3)
    return pick_and_place(planner, block, T_grasp, approach, place_at, orient=faces_down(planner.up),
                          approach_joints=joints)


def stack_blocks_expert(env) -> Iterator[np.ndarray]:
    """10-D actions (10,) that stack the green block on the red one, each pick retried where the block fell."""
    planner = Planner(env)
    u, up, size = planner.env, planner.up, planner.env.BLOCK
    red, green = (planner.base_inv @ T for T in u.block_poses())
    side = 1.0 if red[1, 3] >= green[1, 3] else -1.0  # beside the red block's end: carrying it clears the green
    spot = (planner.base @ np.array([0.22, 0.17 * side, size / 2 + 0.002, 1.0]))[:3]
    targets = [lambda: spot, lambda: u.block_poses()[0][:3, 3] + up * (size + 0.003)]
    for block, place_at in zip(u.blocks, targets):
        yield from retried(partial(pick_block, planner, block, place_at))
    yield from hold(u.tcp_matrix(), OPEN, 5)
