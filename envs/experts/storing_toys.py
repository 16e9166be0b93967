"""StoringToys-v1's expert: the toy from the slope into the bowl, let go just above the bowl's floor."""

from __future__ import annotations

from typing import Iterator

import numpy as np

from envs.experts.geometry import angle_deg
from envs.experts.grasps import GRASP_LEAN_DEG, lying_grasp, on_board
from envs.experts.planner import Planner
from envs.experts.skills import OPEN, faces_down, hold, pick_and_place, retried
from envs.tasks.common import actor_matrix


def toy_grasp(planner: Planner) -> tuple[np.ndarray, np.ndarray, list | None]:
    """lying_grasp for the toy where it lies now: across its body, clear of the head; where that axis runs down a
    steep board (no turn about it brings the tool within GRASP_LEAN_DEG of vertical), along the body instead,
    from its back to the head's far side (57 mm), the fingers centred on that span."""
    u, tilt, up = planner.env, planner.base, planner.up
    body, head = u.TOY_BODY, u.TOY_HEAD
    pose = actor_matrix(u.toy)
    flat_on_board = on_board(planner, pose[:3, 3]) and abs(pose[:3, 2] @ (tilt[:3, :3] @ u.slope_R[:, 2])) > 0.7
    steep = flat_on_board and angle_deg(abs(pose[:3, 1] @ up)) < 90 - GRASP_LEAN_DEG
    closable = (0,) if steep and abs(pose[:3, 0] @ up) < abs(pose[:3, 1] @ up) else (1, 2)
    head_end = body[0] + 1.6 * head  # the head's centre sits 0.6 of its radius past the body's front
    return lying_grasp(planner, u.toy, body, closable=closable, middle=((head_end - body[0]) / 2, 0.0, 0.0))


def storing_toys_expert(env) -> Iterator[np.ndarray]:
    """10-D actions (10,) that put the toy in the bowl, the pick retried where the toy fell."""
    planner = Planner(env)
    u, up = planner.env, planner.up
    target = (planner.base @ np.r_[u.bowl_p, 1.0])[:3] + up * (u.BOWL_FLOOR + u.TOY_BODY[2] + 0.01)

    def attempt():
        T_grasp, approach, joints = toy_grasp(planner)
        return pick_and_place(planner, u.toy, T_grasp, approach, lambda: target, clearance=u.BOWL_H,
                              orient=faces_down(up, axes=(2,)), approach_joints=joints)

    yield from retried(attempt)
    yield from hold(u.tcp_matrix(), OPEN, 5)
