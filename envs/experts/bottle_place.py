"""BottlePlace-v1's expert: turn and draw the lying bottle within reach if needed, then stand it up on the mat.

The only grasp that can stand the bottle up within the PIPER's reach pinches the body from above with the tool
leaning towards the bottom (leaning_pinch), which must then point away from the robot, and which the arm
reaches only up to about 30 cm out.
"""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from envs.experts.geometry import about_up, frame, horizontal, rotation, signed_angle
from envs.experts.grasps import PRE_GRASP, first_reachable
from envs.experts.planner import SETTLE, Planner
from envs.experts.skills import CLOSED, OPEN, hold, pick_and_place
from envs.tasks.common import actor_matrix

BOTTLE_LEAN = math.radians(45)  # the tool leans this far from vertical towards the bottle's bottom, both at
# pick (axis lying) and, as a consequence, at place (axis up): the PIPER cannot hold its tool level this low
BOTTLE_SHIFTS = (0.0, 0.03, 0.06)  # m towards the robot the bottle may be moved for the leaning pinch to reach it


def leaning_pinch(planner: Planner, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(approach, closing, position), each (3,), of the pinch that stands the lying bottle (pose B (4, 4)) up:
    from above, the tool leaning BOTTLE_LEAN towards the bottom, over the centre of mass (9 mm from the body's
    centre towards the cap), so no torque turns the bottle in the fingers."""
    up, axis = planner.up, B[:3, 2]
    approach = math.cos(BOTTLE_LEAN) * up - math.sin(BOTTLE_LEAN) * horizontal(-axis, up)  # out of it, up and back
    closing = horizontal(np.cross(up, axis), up)
    closing = closing if closing @ planner.base[:3, 1] >= 0 else -closing
    return approach, closing, (B @ np.r_[planner.env.bottle.cmass_local_pose.p[0].numpy(), 1.0])[:3] + up * 0.006


def pinch_within_reach(planner: Planner, B: np.ndarray) -> bool:
    """Whether the arm can follow the leaning pinch's approach to the bottle at pose B."""
    approach, closing, position = leaning_pinch(planner, B)
    return first_reachable(planner, [approach], closing, position) is not None


def move_bottle(planner: Planner, B: np.ndarray, turn: float, outward: np.ndarray) -> Iterator[np.ndarray]:
    """Pinch the lying bottle (pose B) straight down at its body's centre, turn it by ``turn`` about the vertical
    and draw it towards the robot (against ``outward``, (3,)) by the least of BOTTLE_SHIFTS after which the
    leaning pinch is within reach (none: not at all), and set it down again."""
    up = planner.up
    centre = B[:3, 3]
    closing = horizontal(np.cross(up, B[:3, 2]), up)

    def plan(shift: float, sign: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T_grasp = frame(-up, sign * closing, centre + up * 0.007)  # fingertips clear of the table
        lifted = T_grasp.copy()
        lifted[:3, 3] += 0.03 * up
        turned = about_up(lifted, up, turn, centre)
        turned[:3, 3] -= shift * outward
        return T_grasp, lifted, turned

    chosen = plan(0.0, 1.0)  # none brings the pinch within reach: the turn alone, the episode fails visibly
    for shift in BOTTLE_SHIFTS:
        moved = B.copy()
        moved[:3, :3] = rotation(up, turn) @ B[:3, :3]
        moved[:3, 3] = centre - shift * outward
        if not pinch_within_reach(planner, moved):
            continue
        found = [p for p in (plan(shift, 1.0), plan(shift, -1.0))
                 if planner.reachable(p[0], True) and planner.reachable(p[2], True)]
        if found:
            chosen = found[0]
            break
    T_grasp, lifted, turned = chosen
    down = turned.copy()
    down[:3, 3] -= 0.028 * up
    pre = T_grasp.copy()
    pre[:3, 3] += PRE_GRASP * up
    away = down.copy()
    away[:3, 3] += 0.06 * up  # straight up, clear of the bottle, before the arm turns into the next grasp
    yield from planner.via_joints([(pre, OPEN, 0), (T_grasp, OPEN, SETTLE), (T_grasp, CLOSED, 5), (lifted, CLOSED, 0),
                                   (turned, CLOSED, 0), (down, CLOSED, SETTLE), (down, OPEN, 3), (away, OPEN, 0)])


def bottle_place_expert(env) -> Iterator[np.ndarray]:
    """10-D actions (10,): if the bottom does not point outwards, or the leaning pinch is out of reach where the
    bottle lies, first move the lying bottle (move_bottle); then the leaning pinch, and set it down upright on
    the mat."""
    planner = Planner(env)
    u, tilt, up = planner.env, planner.base, planner.up
    B = actor_matrix(u.bottle)
    outward = horizontal(B[:3, 3] - tilt[:3, 3], up)
    turn = signed_angle(horizontal(-B[:3, 2], up), outward, up)  # to bring the bottom to point outward
    if abs(turn) > math.radians(30) or not pinch_within_reach(planner, B):
        yield from move_bottle(planner, B, turn, outward)
        B = actor_matrix(u.bottle)
    approach, closing, centre = leaning_pinch(planner, B)
    T_grasp = (first_reachable(planner, [approach], closing, centre) or (frame(-approach, closing, centre),))[0]
    mat = (tilt @ np.r_[u.mat_p, 1.0])[:3]
    target = mat + up * (2 * u.MAT_HALF[2] + u.BODY_HALF + 0.003)

    def stand_up(R_aligned: np.ndarray, in_hand: np.ndarray) -> list[np.ndarray]:
        """Axis up, at every heading about it."""
        return [rotation(up, yaw) @ tilt[:3, :3] for yaw in np.radians(np.r_[0:360:15])]

    yield from pick_and_place(planner, u.bottle, T_grasp, approach, lambda: target, clearance=0.03, orient=stand_up,
                              reconfigure=True)
    yield from hold(u.tcp_matrix(), OPEN, 5)
