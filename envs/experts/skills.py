"""The experts' shared skills: pick and place, the holding check, retries, holding still.

Skills are generators of 10-D actions (10,); those that can lose the object return (as the generator's return
value) whether it stayed in the hand. Poses are world-frame (4, 4), rotations (3, 3).
"""

from __future__ import annotations

import math
from typing import Callable, Generator, Iterator

import numpy as np

from envs.experts.geometry import align_axis, align_to, angle_deg, pose_action, rotation, turn_towards
from envs.experts.grasps import PRE_GRASP
from envs.experts.planner import SETTLE, Planner
from envs.tasks.common import actor_matrix

OPEN, CLOSED = 0.035, -0.005  # m, finger openings commanded
RETREAT = 0.05  # m straight up after letting go: the fingertips clear the object before the arm moves on
ATTEMPTS = 3  # picks of one object: a grasp that lost it is tried again from where it came to rest
PLACE_MARGIN_DEG = 10.0  # the IK must reach the place pose tilted this much about the closing axis, if it can

Skill = Generator[np.ndarray, None, bool]


def hold(T: np.ndarray, gripper: float, steps: int) -> Iterator[np.ndarray]:
    """The tcp pose T, ``steps`` times."""
    for _ in range(steps):
        yield pose_action(T, gripper)


def retried(attempt: Callable[[], Skill]) -> Skill:
    """Yield from ``attempt()`` (a pick planned from where the object lies when it is called) until one returns
    True, at most ATTEMPTS times; returns whether one did."""
    for _ in range(ATTEMPTS):
        if (yield from attempt()):
            return True
    return False


def faces_down(up: np.ndarray, axes=(0, 1, 2), yaw_step_deg: float = 15.0):
    """orient() for pick_and_place: every rotation that sets the object on one of its faces (``axes`` of its frame,
    either sign, up) at every heading about up, ranked by the tool's lean from vertical plus half its turn from
    where it is (degrees, smallest first; a turn that stands the tool up is worth making). A block held from a
    steep slope with a tool leaning as far as the arm allowed is placed on the face that turns the tool back
    towards vertical (the face nearest to up would lean it further, out of reach), at the heading that spares
    the wrist a long turn."""
    def orient(R: np.ndarray, in_hand: np.ndarray) -> list[np.ndarray]:
        options = []
        for k in axes:
            for sign in (1.0, -1.0):
                upright = align_axis(R, k, sign * up)
                options += [rotation(up, yaw) @ upright for yaw in np.radians(np.r_[0:360:yaw_step_deg])]
        tool_in_object = np.linalg.inv(in_hand)[:3, :3]
        lean = [angle_deg(-(Rk @ tool_in_object)[:, 2] @ up) for Rk in options]
        turn = [angle_deg((np.trace(Rk @ R.T) - 1) / 2) for Rk in options]  # the tool turns as the object does
        return [options[i] for i in np.argsort(np.add(lean, np.multiply(turn, 0.5)), kind="stable")]

    return orient


def while_holding(planner: Planner, obj, actions, slip: float = 0.02) -> Skill:
    """Yield from ``actions`` while ``obj`` moves with the hand; returns False (after opening the hand and waiting
    for the object to come to rest) as soon as its centre has moved ``slip`` metres in the tcp frame from where
    it was at the start (dropped, or never held), else True. (The fingers' contact forces flicker as a grasp
    settles: the object's place in the hand is the steadier sign.)"""
    def in_hand() -> np.ndarray:
        return (np.linalg.inv(planner.tcp_matrix()) @ np.r_[actor_matrix(obj)[:3, 3], 1.0])[:3]

    start = in_hand()
    for action in actions:
        if np.linalg.norm(in_hand() - start) > slip:
            T = planner.tcp_matrix()
            for _ in range(10):
                yield pose_action(T, OPEN)
                if float(obj.linear_velocity[0].norm()) < 0.01 and float(obj.angular_velocity[0].norm()) < 0.1:
                    break
            return False
        yield action
    return True


def place_pose(planner: Planner, rotations, position, in_hand, lift) -> np.ndarray:
    """The object's pose (4, 4) at ``position`` in the first of ``rotations`` whose tool pose, that pose raised by
    ``lift`` (3,) and that pose tilted by PLACE_MARGIN_DEG either way about the closing axis the IK reaches (room
    for the correction made above the target when the object has turned in the fingers); else the first without
    that room; else the first, and the episode fails visibly. ``in_hand``: the object's pose in the tcp frame."""
    tilts = [np.eye(4), np.eye(4)]
    for T, sign in zip(tilts, (1.0, -1.0)):
        T[:3, :3] = rotation(np.array([0.0, 1.0, 0.0]), sign * math.radians(PLACE_MARGIN_DEG))
    without_room = None
    for R in rotations:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, position
        T_tool = T @ np.linalg.inv(in_hand)
        above = T_tool.copy()
        above[:3, 3] += lift
        if not (planner.reachable(T_tool, True) and planner.reachable(above, True)):
            continue
        if all(planner.reachable(T_tool @ t, True) for t in tilts):
            return T
        without_room = T if without_room is None else without_room
    if without_room is not None:
        return without_room
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotations[0], position
    return T


def pick_and_place(planner: Planner, block, T_grasp, approach, place_at, clearance=0.025, orient=None,
                   reconfigure=False, approach_joints=None) -> Skill:
    """Grasp ``block`` (an actor) at T_grasp, approaching back along ``approach`` (unit, out of the surface), lift,
    then set it down upright (on the table's normal ``planner.up``) with its centre at ``place_at()`` (called
    after the lift) from ``clearance`` above, release and back off (``approach_joints``: the approach as
    first_reachable planned it from the current joints, else planned here). ``orient(R, in_hand)`` lists the
    rotations the block may be set down in, best first (R: the block turned upright, its axis nearest to up made
    up; the default is R alone); the first whose place and above-place tool poses the IK reaches is taken. With
    ``reconfigure`` the grasp may need joints far from the current ones: it is solved first and the approach
    (from above the pre-grasp pose) from its joints, so the arm changes configuration high above the object,
    not next to it.

    The place pose is computed from where the block actually sits in the hand, so the block, not the tcp,
    lands on the target. Heights stay low: with J5 limited to +-70 deg the PIPER points straight down only
    below about 8 cm. Returns False where the hand lost the block on the way (it stops, opens and waits for the
    block to come to rest: the caller may try again from there), else True.
    """
    up = planner.up
    pre = T_grasp.copy()
    pre[:3, 3] += (PRE_GRASP / 2 if reconfigure else PRE_GRASP) * np.asarray(approach)  # a far branch has less room
    lifts = [T_grasp.copy(), T_grasp.copy()]  # back along the approach and up, else straight up
    lifts[0][:3, 3] += 0.03 * np.asarray(approach) + 0.03 * up
    lifts[1][:3, 3] += 0.04 * up
    path = approach_joints if approach_joints is not None else planner.approach_path(T_grasp, pre,
                                                                                     planner.joint_target)
    lift = (lifts[0], CLOSED, 0)  # planned by via_joints, unless a straight path of joints is found below
    if path is None:  # no single branch holds the approach: best effort, the episode fails visibly
        yield from planner.via_joints([(pre, OPEN, 0), (T_grasp, OPEN, SETTLE), (T_grasp, CLOSED, 5)])
    else:
        q_pre, q_grasp = path[0], path[-1]
        high = []
        if reconfigure:
            q_high = q_pre.copy()
            q_high[1] = max(q_high[1] - 0.2, 0.0)  # the shoulder back: the tcp about 6 cm above pre
            high = [(planner.forward(q_high), OPEN, 0, q_high)]
        for T in lifts:
            lift_path = planner.solve_along(T_grasp, T, q_grasp)
            if lift_path is not None:
                lift = (T, CLOSED, 0, np.array(lift_path))
                break
        yield from planner.via_joints(high + [(pre, OPEN, 0, q_pre), (T_grasp, OPEN, SETTLE, np.array(path[1:])),
                                              (T_grasp, CLOSED, 5, q_grasp)])
    if not (yield from while_holding(planner, block, planner.via_joints([lift]))):
        return False
    in_hand = np.linalg.inv(planner.tcp_matrix()) @ actor_matrix(block)
    upright = align_to(actor_matrix(block)[:3, :3], up)
    T_block = place_pose(planner, [upright] if orient is None else orient(upright, in_hand), place_at(), in_hand,
                         clearance * up)
    T_place = T_block @ np.linalg.inv(in_hand)
    above = T_place.copy()
    above[:3, 3] += clearance * up
    if not (yield from while_holding(planner, block, planner.via_joints([(above, CLOSED, 3)]))):
        return False
    # settled above the target: re-plan from the in-hand pose as it is now (the block may have turned in the
    # fingers) and take out the arm's tracking error, so the block, not the tcp, lands where it should. The
    # descent is straight, on one branch, from ``clearance`` above (where a change of branch that the re-planned
    # rotation may need swings the wrist clear of the target); where the IK does not reach the re-planned
    # rotation, as much of its turn from the planned one as it reaches
    tcp = planner.tcp_matrix()
    lag = above[:3, 3] - tcp[:3, 3]
    lag -= (lag @ up) * up
    replanned = T_block @ np.linalg.inv(np.linalg.inv(tcp) @ actor_matrix(block))
    waypoints = None
    for share in (1.0, 2 / 3, 1 / 3, 0.0):  # of the re-planned rotation's turn from the planned one
        T_down = replanned.copy()
        T_down[:3, :3] = turn_towards(T_place[:3, :3], replanned[:3, :3], share)
        T_down[:3, 3] += lag
        over = T_down.copy()
        over[:3, 3] += clearance * up
        q_over, ok = planner.solve_pose(over, planner.joint_target)
        down = planner.solve_along(over, T_down, q_over) if ok else None
        if down is not None:
            waypoints = [(over, CLOSED, 0, q_over), (T_down, CLOSED, SETTLE, np.array(down))]
            break
    if waypoints is None:  # best effort: the episode fails visibly
        waypoints = [(T_down, CLOSED, SETTLE)]
    retreat = T_down.copy()
    retreat[:3, 3] += RETREAT * up
    yield from planner.via_joints(waypoints + [(T_down, OPEN, 4), (retreat, OPEN, 0)])
    return True
