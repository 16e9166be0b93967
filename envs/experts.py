"""Scripted experts with privileged object poses, acting through the policy's 10-D pose interface.

An expert is a generator of 10-D world-frame actions [position, rotation column 1, column 2, finger opening];
``run_expert`` steps the environment with them and reports success. Grasp poses follow the object: the
approach axis (tcp z) goes into the object from above its surface, the fingers close across it. A pick that
loses the object (``pick_and_place`` returns False) is tried again from where the object came to rest.
"""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from envs.tasks.common import actor_matrix, rot_z

OPEN, CLOSED = 0.035, -0.005


def pose_action(T: np.ndarray, gripper: float) -> np.ndarray:
    return np.concatenate([T[:3, 3], T[:3, 0], T[:3, 1], [gripper]]).astype(np.float32)


def frame(z_axis, y_hint, position) -> np.ndarray:
    """A tcp pose with approach axis z and closing axis as close to y_hint as possible."""
    z = np.asarray(z_axis, float) / np.linalg.norm(z_axis)
    y = np.asarray(y_hint, float) - np.dot(y_hint, z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, position
    return T


def hold(T: np.ndarray, gripper: float, steps: int) -> Iterator[np.ndarray]:
    for _ in range(steps):
        yield pose_action(T, gripper)


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` about the unit vector ``axis`` (Rodrigues)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def align_to(R: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that makes its axis nearest to ``up`` (either sign) equal to ``up``."""
    dots = R.T @ up
    k = int(np.argmax(np.abs(dots)))
    a = R[:, k] * np.sign(dots[k])
    axis = np.cross(a, up)
    if np.linalg.norm(axis) < 1e-9:
        return R
    return rotation(axis / np.linalg.norm(axis), math.acos(float(np.clip(a @ up, -1, 1)))) @ R


def turn_towards(R_from: np.ndarray, R_to: np.ndarray, share: float) -> np.ndarray:
    """The rotation ``share`` (0-1) of the way from R_from to R_to, about the one axis that turns one into the
    other."""
    D = R_to @ R_from.T
    axis = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    angle = math.atan2(np.linalg.norm(axis) / 2, (np.trace(D) - 1) / 2)
    if np.linalg.norm(axis) < 1e-12:
        return R_to if share == 1.0 else R_from  # the same rotation (or half a turn apart: no unique axis)
    return rotation(axis / np.linalg.norm(axis), share * angle) @ R_from


def _angle(cosine: float) -> float:
    return math.degrees(math.acos(float(np.clip(cosine, -1.0, 1.0))))


def align_axis(R: np.ndarray, k: int, direction: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that makes its axis k equal to the unit vector ``direction``."""
    axis = np.cross(R[:, k], direction)
    angle = math.atan2(np.linalg.norm(axis), float(R[:, k] @ direction))
    if np.linalg.norm(axis) < 1e-9:  # parallel, or antiparallel: any perpendicular axis turns it
        axis = np.cross(R[:, (k + 1) % 3], direction) if angle > 1 else direction
    return rotation(axis / np.linalg.norm(axis), angle) @ R


GRASP_LEAN_DEG = 35.0  # a tool leaning further than this from vertical is reached, near the table, at the edge
GRASP_TURN_STEP_DEG = 15.0  # the approach turns about the closing axis in these steps, from the surface normal
GRASP_BLENDS = [0.85, 0.7, 0.55]  # last resorts: approach = (1 - b) * table normal + b * surface normal
PRE_GRASP = 0.05  # m back along the approach before and after a grasp
JOINT_SPEED = 0.05  # rad per 10 Hz step for the fastest joint near objects (0.5 rad/s; the firmware allows 3)
TRANSIT_SPEED = 0.1  # rad per step between objects, the hand empty
RETREAT = 0.05  # m straight up after letting go: the fingertips clear the object before the arm moves on
SETTLE = 2  # steps held still before the fingers close or open: the smoothed arm trails its targets


def solve_pose(env, T_world: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray, bool]:
    """Joints for a world-frame tcp pose, from q_seed, else from fixed seeds and the IK atlas's nearest, and
    whether they reach it (else they are the IK's best effort)."""
    u = env.unwrapped
    T = np.linalg.inv(u.base_pose.to_transformation_matrix()) @ T_world
    result = u.ik.solve(T[None], q_seed)
    if not result.ok:
        result = u.ik.solve(T[None], q_seed, extra_seeds=_seeds(u, T, reconfigure=True))
    reached = result.pos_err[0] <= u.ik.pos_tolerance and result.rot_err[0] <= u.ik.rot_tolerance
    return result.q[0], bool(reached)


def solve_along(env, T_from: np.ndarray, T_to: np.ndarray, q_from: np.ndarray,
                step: float = 0.01) -> list[np.ndarray] | None:
    """Joints along the straight line from T_from (joints q_from) to T_to (same rotation), one per ``step``
    metres, each solved from the last: they stay on q_from's branch and keep the tool on the line (a plain solve
    may land on another branch, and joint interpolation between branches swings the arm next to the object).
    None where the branch does not reach the whole line."""
    u = env.unwrapped
    base_inv = np.linalg.inv(u.base_pose.to_transformation_matrix())
    q, path = q_from, []
    n = max(1, math.ceil(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / step))
    for s in np.linspace(0, 1, n + 1)[1:]:
        T = T_to.copy()
        T[:3, 3] = (1 - s) * T_from[:3, 3] + s * T_to[:3, 3]
        result = u.ik.solve((base_inv @ T)[None], q)
        if result.pos_err[0] > 0.002:
            return None
        q = result.q[0]
        path.append(q)
    return path


def via_joints(env, waypoints) -> Iterator[np.ndarray]:
    """Go through tcp waypoints [(T_world, gripper, hold_steps[, q])] by interpolating in joint space.

    Each waypoint is solved once unless its joints are given (q (6,), or a straight path to it (n, 6)): a short
    move at a fixed rotation (lift, descent) by continuation along the straight line, at JOINT_SPEED; any other
    is a transit (from the previous solution, else from several seeds; via _clear_path), at TRANSIT_SPEED with
    the fingers open. The 10-D actions are the forward kinematics of the interpolated joints, so every
    intermediate pose is reachable and consecutive poses never change IK branch.
    """
    u = env.unwrapped
    base = u.base_pose.to_transformation_matrix()
    q = u._joint_target.copy()
    T_prev = base @ u.ik.forward(q)
    for T_world, gripper, hold_steps, *given in waypoints:
        straight = None
        if given and np.ndim(given[0]) == 2:
            straight = list(given[0])
        elif not given and _same_rotation(T_prev, T_world) and np.linalg.norm(T_world[:3, 3] - T_prev[:3, 3]) < 0.1:
            straight = solve_along(env, T_prev, T_world, q)
        if straight is not None:
            path, speed = [q] + straight, JOINT_SPEED
        else:
            path = [q] + _clear_path(u, q, given[0] if given else solve_pose(env, T_world, q)[0])
            speed = TRANSIT_SPEED if gripper > 0 else JOINT_SPEED  # an object in the hand moves slowly
        q_next = path[-1]
        for a, b in zip(path[:-1], path[1:]):
            n = max(1, math.ceil(np.abs(b - a).max() / speed))
            for i in range(1, n + 1):
                yield pose_action(base @ u.ik.forward(a + (b - a) * i / n), gripper)
        if speed == TRANSIT_SPEED:  # the arm trails a fast transit: let it arrive before a straight move starts
            hold_steps = max(hold_steps, SETTLE)
        for _ in range(hold_steps):
            yield pose_action(base @ u.ik.forward(q_next), gripper)
        q, T_prev = q_next, T_world


def _same_rotation(A: np.ndarray, B: np.ndarray, tol_deg: float = 1.0) -> bool:
    return np.trace(A[:3, :3].T @ B[:3, :3]) > 1 + 2 * math.cos(math.radians(tol_deg))


def _clear_path(u, q0: np.ndarray, q1: np.ndarray, depth: int = 0) -> list[np.ndarray]:
    """Joint via points from q0 to q1 (q1 included) whose straight joint-space segments keep the tcp above its
    endpoints, less 1 cm: a big change of arm configuration would otherwise swing the tool (and what it holds)
    through the scene. A dipping segment is split at its middle with the shoulder drawn back by 0.2 rad, which
    lifts the tcp about 6 cm."""
    s = np.linspace(0, 1, 12)[:, None]
    z = u.ik.forward(q0 + (q1 - q0) * s)[:, 2, 3]
    if z.min() >= min(z[0], z[-1]) - 0.01 or depth >= 3:
        return [q1]
    via = (q0 + q1) / 2
    via[1] = max(via[1] - 0.2, 0.0)
    return _clear_path(u, q0, via, depth + 1) + _clear_path(u, via, q1, depth + 1)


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
        lean = [_angle(-(Rk @ tool_in_object)[:, 2] @ up) for Rk in options]
        turn = [_angle((np.trace(Rk @ R.T) - 1) / 2) for Rk in options]  # the tool turns as the object does
        return [options[i] for i in np.argsort(np.add(lean, np.multiply(turn, 0.5)), kind="stable")]

    return orient


def pick_and_place(env, block, T_grasp, approach, place_at, up, clearance=0.025, orient=None,
                   reconfigure=False, approach_joints=None):
    """Grasp ``block`` (an actor) at T_grasp, approaching back along ``approach`` (unit, out of the surface), lift,
    then set it down upright with its centre at ``place_at()`` (called after the lift) from ``clearance`` above,
    release and back off (``approach_joints``: the approach as first_reachable planned it from the current
    joints, else planned here). ``orient(R, in_hand)`` lists the rotations the block may be set down in, best first
    (R: the block turned upright, its axis nearest to up made up; the default is R alone); the first whose place
    and above-place tool poses the IK reaches is taken. With ``reconfigure`` the grasp may need joints far from
    the current ones: it is solved first and the approach (from above the pre-grasp pose) from its joints, so the
    arm changes configuration high above the object, not next to it.

    The place pose is computed from where the block actually sits in the hand, so the block, not the tcp,
    lands on the target. Heights stay low: with J5 limited to +-70 deg the PIPER points straight down only
    below about 8 cm. Returns (as a generator's return value) False where the hand lost the block on the way
    (it stops, opens and waits for the block to come to rest: the caller may try again from there), else True.
    """
    u = env.unwrapped
    pre = T_grasp.copy()
    pre[:3, 3] += (PRE_GRASP / 2 if reconfigure else PRE_GRASP) * np.asarray(approach)  # a far branch has less room
    lifts = [T_grasp.copy(), T_grasp.copy()]  # back along the approach and up, else straight up
    lifts[0][:3, 3] += 0.03 * np.asarray(approach) + 0.03 * up
    lifts[1][:3, 3] += 0.04 * up
    path = approach_joints if approach_joints is not None else approach_path(env, T_grasp, pre, u._joint_target)
    lift = (lifts[0], CLOSED, 0)  # planned by via_joints, unless a straight path of joints is found below
    if path is None:  # no single branch holds the approach: best effort, the episode fails visibly
        yield from via_joints(env, [(pre, OPEN, 0), (T_grasp, OPEN, SETTLE), (T_grasp, CLOSED, 5)])
    else:
        q_pre, q_grasp = path[0], path[-1]
        high = []
        if reconfigure:
            q_high = q_pre.copy()
            q_high[1] = max(q_high[1] - 0.2, 0.0)  # the shoulder back: the tcp about 6 cm above pre
            high = [(u.base_pose.to_transformation_matrix() @ u.ik.forward(q_high), OPEN, 0, q_high)]
        for T in lifts:
            lift_path = solve_along(env, T_grasp, T, q_grasp)
            if lift_path is not None:
                lift = (T, CLOSED, 0, np.array(lift_path))
                break
        yield from via_joints(env, high + [(pre, OPEN, 0, q_pre), (T_grasp, OPEN, SETTLE, np.array(path[1:])),
                                           (T_grasp, CLOSED, 5, q_grasp)])
    if not (yield from while_holding(u, block, via_joints(env, [lift]))):
        return False
    in_hand = np.linalg.inv(u.tcp_matrix()) @ actor_matrix(block)
    upright = align_to(actor_matrix(block)[:3, :3], up)
    T_block = place_pose(env, [upright] if orient is None else orient(upright, in_hand), place_at(), in_hand,
                         clearance * up)
    T_place = T_block @ np.linalg.inv(in_hand)
    above = T_place.copy()
    above[:3, 3] += clearance * up
    if not (yield from while_holding(u, block, via_joints(env, [(above, CLOSED, 3)]))):
        return False
    # settled above the target: re-plan from the in-hand pose as it is now (the block may have turned in the
    # fingers) and take out the arm's tracking error, so the block, not the tcp, lands where it should. The
    # descent is straight, on one branch, from ``clearance`` above (where a change of branch that the re-planned
    # rotation may need swings the wrist clear of the target); where the IK does not reach the re-planned
    # rotation, as much of its turn from the planned one as it reaches
    tcp = u.tcp_matrix()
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
        q_over, ok = solve_pose(env, over, u._joint_target)
        down = solve_along(env, over, T_down, q_over) if ok else None
        if down is not None:
            waypoints = [(over, CLOSED, 0, q_over), (T_down, CLOSED, SETTLE, np.array(down))]
            break
    if waypoints is None:  # best effort: the episode fails visibly
        waypoints = [(T_down, CLOSED, SETTLE)]
    retreat = T_down.copy()
    retreat[:3, 3] += RETREAT * up
    yield from via_joints(env, waypoints + [(T_down, OPEN, 4), (retreat, OPEN, 0)])
    return True


def while_holding(u, obj, actions, slip: float = 0.02):
    """Yield from ``actions`` while ``obj`` moves with the hand; returns False (after opening the hand and waiting
    for the object to come to rest) as soon as its centre has moved ``slip`` metres in the tcp frame from where
    it was at the start (dropped, or never held), else True. (The fingers' contact forces flicker as a grasp
    settles: the object's place in the hand is the steadier sign.)"""
    def in_hand() -> np.ndarray:
        return (np.linalg.inv(u.tcp_matrix()) @ np.r_[actor_matrix(obj)[:3, 3], 1.0])[:3]

    start = in_hand()
    for action in actions:
        if np.linalg.norm(in_hand() - start) > slip:
            T = u.tcp_matrix()
            for _ in range(10):
                yield pose_action(T, OPEN)
                if float(obj.linear_velocity[0].norm()) < 0.01 and float(obj.angular_velocity[0].norm()) < 0.1:
                    break
            return False
        yield action
    return True


PLACE_MARGIN_DEG = 10.0  # the IK must reach the place pose tilted this much about the closing axis, if it can


def place_pose(env, rotations, position, in_hand, lift) -> np.ndarray:
    """The object's pose at ``position`` in the first of ``rotations`` whose tool pose, that pose raised by
    ``lift`` and that pose tilted by PLACE_MARGIN_DEG either way about the closing axis the IK reaches (room for
    the correction made above the target when the object has turned in the fingers); else the first without
    that room; else the first, and the episode fails visibly."""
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
        if not (reachable(env, T_tool, True) and reachable(env, above, True)):
            continue
        if all(reachable(env, T_tool @ t, True) for t in tilts):
            return T
        without_room = T if without_room is None else without_room
    if without_room is not None:
        return without_room
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotations[0], position
    return T


_SEEDS = np.random.default_rng(0).uniform([-1.5, 0.3, -2.5, -1.5, -1.2, -1.5], [1.5, 2.8, -0.3, 1.5, 1.2, 1.5], (8, 6))


def _seeds(u, T_base: np.ndarray, reconfigure: bool) -> np.ndarray:
    """IK starting points besides the current joints: the ready pose, a few fixed ones and, with
    ``reconfigure``, the IK atlas's nearest to the base-frame pose (joints far from the current ones)."""
    from envs.piper import READY_QPOS

    return np.vstack([READY_QPOS, _SEEDS] + ([u.ik.nearby_seeds(T_base)] if reconfigure else []))


def reachable(env, T_world: np.ndarray, reconfigure: bool = False) -> bool:
    """Whether the IK reaches a world-frame tcp pose (from the current joints or a few fixed seeds); with
    ``reconfigure``, also through joints far from the current ones (seeds from the IK's atlas; via_joints
    moves there in joint space)."""
    u = env.unwrapped
    T = np.linalg.inv(u.base_pose.to_transformation_matrix()) @ T_world
    result = u.ik.solve(T[None], u._joint_target, extra_seeds=_seeds(u, T, reconfigure))
    return result.ok or (reconfigure and "jumps" in result.message)


def grasp_frame(env, position, out_of_surface, closing, up) -> tuple[np.ndarray, np.ndarray, list | None]:
    """A reachable grasp pose and its approach direction (unit, pointing out of the surface).

    The fingers close along ``closing`` (an axis of the object lying in the surface). The approach is the surface
    normal turned about the closing axis towards straight up (and past it by up to 15 deg) in steps of
    GRASP_TURN_STEP_DEG, so the fingers still close on the same two faces; the first the arm can follow is taken,
    trying those leaning at most GRASP_LEAN_DEG from vertical first (from the normal on), then the rest by lean.
    On a steep slope the normal leans the tool far outwards, which the PIPER reaches near the table only with J4
    near +-90 deg (J5 stops at +-70 deg), trailing its targets by 2-3 cm and pushing the object; turned about
    the closing axis the tool can point nearly straight down. Where the closing axis is far from level that turn
    cannot reach up; last, the approach blends towards up regardless and the closing axis tilts off the faces
    (GRASP_BLENDS).
    Returns (T_grasp, approach, approach joints or None).
    """
    n = np.asarray(out_of_surface, float) / np.linalg.norm(out_of_surface)
    c = np.asarray(closing, float) - (np.asarray(closing, float) @ n) * n
    c /= np.linalg.norm(c)
    along = np.cross(c, n)
    along = along if along @ up >= 0 else -along
    to_up = math.atan2(float(along @ up), float(n @ up))  # the turn that brings the approach nearest to up
    turns = np.radians(np.r_[0:90:GRASP_TURN_STEP_DEG])
    approaches = [math.cos(t) * n + math.sin(t) * along for t in turns[turns <= to_up + math.radians(15)]]
    approaches.sort(key=lambda a: max(_angle(a @ up), GRASP_LEAN_DEG))  # stable: leans within the limit keep turn order
    blends = [(1 - b) * np.asarray(up, float) + b * n for b in GRASP_BLENDS]
    approaches += [a / np.linalg.norm(a) for a in blends]
    # none reachable: let the episode fail visibly, the IK reports how far off it is
    return first_reachable(env, approaches, c, position) or (frame(-n, c, position), n, None)


def approach_path(env, T_grasp: np.ndarray, pre: np.ndarray, q_near: np.ndarray) -> list[np.ndarray] | None:
    """Joints along the straight approach from the pre-grasp pose to T_grasp, all on one IK branch (the two poses
    solved on their own may sit on different branches, and the arm would swing between them next to the
    object): the grasp solved near q_near and continued back to pre, else pre solved near q_near and continued
    to the grasp, else the same from half as far back (near a joint limit the branch that reaches the grasp may
    end short of pre). None if no branch holds the approach."""
    q_grasp, grasp_ok = solve_pose(env, T_grasp, q_near)
    for fraction in (1.0, 0.5):
        start = pre.copy()
        start[:3, 3] = T_grasp[:3, 3] + fraction * (pre[:3, 3] - T_grasp[:3, 3])
        back = solve_along(env, T_grasp, start, q_grasp) if grasp_ok else None
        if back is not None:
            return back[::-1] + [q_grasp]
        q_pre, ok = solve_pose(env, start, q_near)
        forward = solve_along(env, start, T_grasp, q_pre) if ok else None
        if forward is not None:
            return [q_pre] + forward
    return None


def first_reachable(env, approaches, closing, position):
    """(T_grasp, approach, joints of that approach) for the first unit approach direction whose straight approach
    from the pre-grasp pose the arm can follow on one IK branch, closing along ``closing`` or, the fingers being
    mirror images, its opposite (half a turn of the wrist, which J6's +-120 deg may not allow the other way), or
    None. The joints are planned from the current ones: pass them to pick_and_place before the arm moves."""
    for a in approaches:
        for c in (closing, -np.asarray(closing)):
            T = frame(-a, c, position)
            pre = T.copy()
            pre[:3, 3] += PRE_GRASP * a
            path = approach_path(env, T, pre, env.unwrapped._joint_target)
            if path is not None:
                return T, a, path
    return None


ATTEMPTS = 3  # picks of one object: a grasp that lost it is tried again from where it came to rest


def on_board(u, p_world: np.ndarray) -> bool:
    """Whether a point (an object's centre) is over the inclined board and within 5 cm of its surface."""
    SLOPE_HALF = u.SLOPE_HALF
    p = (np.linalg.inv(u.base_pose.to_transformation_matrix()) @ np.r_[p_world, 1.0])[:3]
    local = u.slope_R.T @ (p - u.slope_p)
    return bool(np.all(np.abs(local[:2]) <= np.add(SLOPE_HALF[:2], 0.01)) and 0 < local[2] - SLOPE_HALF[2] < 0.05)


FINGERTIP = 0.015  # m the fingertips reach past the tcp


def lying_grasp(env, obj, half_extents, closable=(0, 1, 2),
                middle=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, list | None]:
    """grasp_frame for a box-like object (``half_extents`` along its axes) where it lies now, on the board or on
    the table: the approach out of its face nearest to the surface's normal, the fingers across the most level of
    its ``closable`` axes in that face, the tcp high enough over the centre (at least 6 mm) that the fingertips
    stay 3 mm clear of the surface; ``middle``: the object-frame point the fingers close around."""
    u = env.unwrapped
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]
    pose = actor_matrix(obj)
    surface = tilt[:3, :3] @ u.slope_R[:, 2] if on_board(u, pose[:3, 3]) else up
    dots = pose[:3, :3].T @ surface
    k = int(np.argmax(np.abs(dots)))
    out = pose[:3, k] * np.sign(dots[k])
    closing = closing_axis(pose[:3, :3], out, tilt, [j for j in closable if j != k])
    above_centre = max(0.006, FINGERTIP + 0.003 - half_extents[k])
    return grasp_frame(env, (pose @ np.r_[middle, 1.0])[:3] + out * above_centre, out, closing, up)


def closing_axis(R: np.ndarray, normal: np.ndarray, tilt: np.ndarray, axes=(0, 1, 2)) -> np.ndarray:
    """The object's axis (of ``axes``) that lies in the surface and is nearest to the robot's y (the most level:
    the approach can turn furthest towards up about it), signed along it."""
    candidates = [R[:, k] for k in axes if abs(R[:, k] @ normal) < 0.7]
    y = max(candidates, key=lambda a: abs(a @ tilt[:3, 1]))
    return y if y @ tilt[:3, 1] >= 0 else -y


def stack_blocks_expert(env) -> Iterator[np.ndarray]:
    """StackBlocks-v1: the red block from the slope to a free spot on the table, then the green one onto it."""
    u = env.unwrapped
    BLOCK = u.BLOCK
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]  # the table's normal
    red, green = (np.linalg.inv(tilt) @ T for T in u.block_poses())
    side = 1.0 if red[1, 3] >= green[1, 3] else -1.0  # beside the red block's end: carrying it clears the green
    spot = (tilt @ np.array([0.22, 0.17 * side, BLOCK / 2 + 0.002, 1.0]))[:3]
    targets = [lambda: spot, lambda: u.block_poses()[0][:3, 3] + up * (BLOCK + 0.003)]
    for block, place_at in zip(u.blocks, targets):
        for _ in range(ATTEMPTS):
            T_grasp, approach, joints = lying_grasp(env, block, [BLOCK / 2] * 3)  # where the block lies now
            if (yield from pick_and_place(env, block, T_grasp, approach, place_at, up, orient=faces_down(up),
                                          approach_joints=joints)):
                break
    yield from hold(u.tcp_matrix(), OPEN, 5)


def toy_grasp(env) -> tuple[np.ndarray, np.ndarray, list | None]:
    """lying_grasp for the toy where it lies now: across its body, clear of the head; where that axis runs down a
    steep board (no turn about it brings the tool within GRASP_LEAN_DEG of vertical), along the body instead,
    from its back to the head's far side (57 mm), the fingers centred on that span."""
    u = env.unwrapped
    TOY_BODY, TOY_HEAD = u.TOY_BODY, u.TOY_HEAD
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]
    pose = actor_matrix(u.toy)
    flat_on_board = on_board(u, pose[:3, 3]) and abs(pose[:3, 2] @ (tilt[:3, :3] @ u.slope_R[:, 2])) > 0.7
    steep = flat_on_board and _angle(abs(pose[:3, 1] @ up)) < 90 - GRASP_LEAN_DEG
    closable = (0,) if steep and abs(pose[:3, 0] @ up) < abs(pose[:3, 1] @ up) else (1, 2)
    head_end = TOY_BODY[0] + 1.6 * TOY_HEAD  # the head's centre sits 0.6 of its radius past the body's front
    return lying_grasp(env, u.toy, TOY_BODY, closable=closable, middle=((head_end - TOY_BODY[0]) / 2, 0.0, 0.0))


def storing_toys_expert(env) -> Iterator[np.ndarray]:
    """StoringToys-v1: the toy from the slope into the bowl, let go just above the bowl's floor."""
    u = env.unwrapped
    BOWL_FLOOR, BOWL_H, TOY_BODY = u.BOWL_FLOOR, u.BOWL_H, u.TOY_BODY
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]
    target = (tilt @ np.r_[u.bowl_p, 1.0])[:3] + up * (BOWL_FLOOR + TOY_BODY[2] + 0.01)  # let go above the floor
    for _ in range(ATTEMPTS):
        T_grasp, approach, joints = toy_grasp(env)
        if (yield from pick_and_place(env, u.toy, T_grasp, approach, lambda: target, up, clearance=BOWL_H,
                                      orient=faces_down(up, axes=(2,)), approach_joints=joints)):
            break
    yield from hold(u.tcp_matrix(), OPEN, 5)


LEANS_DEG = (0.0, 20.0, 35.0)  # tool lean from vertical for side-pinching upright objects, tried in order


def upright_grasp(env, position, closing, up) -> tuple[np.ndarray, np.ndarray, list | None]:
    """Pinch an upright object across ``closing`` from above, the tool leaning outwards (away from the base)
    about the closing axis as far as needed for the IK to reach it. Returns (T_grasp, approach, approach joints
    or None)."""
    u = env.unwrapped
    base = u.base_pose.to_transformation_matrix()
    closing = closing - (closing @ up) * up
    closing /= np.linalg.norm(closing)
    radial = position - base[:3, 3]
    radial = radial - (radial @ up) * up - (radial @ closing) * closing
    radial /= np.linalg.norm(radial)
    approaches = [math.cos(lean) * up - math.sin(lean) * radial for lean in np.radians(LEANS_DEG)]
    return first_reachable(env, approaches, closing, position) or (frame(-up, closing, position), up, None)


def nearest_quarter_turn(R_slot: np.ndarray, up: np.ndarray):
    """orient() for pick_and_place: the quarter turns of the slot's axes, nearest to the block's own first."""
    def orient(R: np.ndarray, in_hand: np.ndarray) -> list[np.ndarray]:
        options = [R_slot @ rot_z(k * math.pi / 2) for k in range(4)]
        return sorted(options, key=lambda Rk: -np.trace(Rk.T @ R))

    return orient


def assembly_expert(env) -> Iterator[np.ndarray]:
    """Assembly-v1: each peg picked from above near its top and lowered into its slot, upright, squared to the
    square slot."""
    u = env.unwrapped
    PEG_HALF_H = u.PEG_HALF_H
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]
    for name, peg in u.pegs.items():
        pose = actor_matrix(peg)
        closing = closing_axis(pose[:3, :3], up, tilt) if name == "cuboid" else tilt[:3, 1]
        T_grasp, approach, joints = upright_grasp(env, pose[:3, 3] + up * (PEG_HALF_H - 0.012), closing, up)
        slot = u.slot_matrix(name)
        orient = nearest_quarter_turn(slot[:3, :3], up) if name == "cuboid" else None
        yield from pick_and_place(env, peg, T_grasp, approach, lambda: slot[:3, 3] + up * (PEG_HALF_H + 0.002), up,
                                  clearance=0.03, orient=orient, approach_joints=joints)
    yield from hold(u.tcp_matrix(), OPEN, 5)


def about_up(T: np.ndarray, up: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    """T turned by ``angle`` about the vertical line through ``pivot``."""
    R = rotation(up, angle)
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = pivot + R @ (T[:3, 3] - pivot)
    return out


def signed_angle(a: np.ndarray, b: np.ndarray, up: np.ndarray) -> float:
    """The angle about ``up`` from a to b (horizontal vectors)."""
    return math.atan2(float(np.cross(a, b) @ up), float(a @ b))


def horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    v = v - (v @ up) * up
    return v / np.linalg.norm(v)


BOTTLE_LEAN = math.radians(45)  # the tool leans this far from vertical towards the bottle's bottom, both at
# pick (axis lying) and, as a consequence, at place (axis up): the PIPER cannot hold its tool level this low


def leaning_pinch(u, B: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(approach, closing, position) of the pinch that stands the lying bottle (pose B) up: from above, the tool
    leaning BOTTLE_LEAN towards the bottom, over the centre of mass (9 mm from the body's centre towards the
    cap), so no torque turns the bottle in the fingers."""
    axis = B[:3, 2]
    approach = math.cos(BOTTLE_LEAN) * up - math.sin(BOTTLE_LEAN) * horizontal(-axis, up)  # out of it, up and back
    closing = horizontal(np.cross(up, axis), up)
    closing = closing if closing @ u.base_pose.to_transformation_matrix()[:3, 1] >= 0 else -closing
    return approach, closing, (B @ np.r_[u.bottle.cmass_local_pose.p[0].numpy(), 1.0])[:3] + up * 0.006


BOTTLE_SHIFTS = (0.0, 0.03, 0.06)  # m towards the robot the bottle may be moved for the leaning pinch to reach it


def bottle_place_expert(env) -> Iterator[np.ndarray]:
    """BottlePlace-v1. The only grasp that can stand the bottle up within the PIPER's reach pinches the body from
    above with the tool leaning towards the bottom (leaning_pinch), which must then point away from the robot,
    and which the arm reaches only up to about 30 cm out. So: if the bottom does not point outwards, or the
    pinch is out of reach where the bottle lies, first move the lying bottle (move_bottle); then the leaning
    pinch, and set it down upright on the mat."""
    u = env.unwrapped
    BODY_HALF, MAT_HALF = u.BODY_HALF, u.MAT_HALF
    tilt = u.base_pose.to_transformation_matrix()
    up = tilt[:3, 2]
    B = actor_matrix(u.bottle)
    outward = horizontal(B[:3, 3] - tilt[:3, 3], up)
    turn = signed_angle(horizontal(-B[:3, 2], up), outward, up)  # to bring the bottom to point outward
    if abs(turn) > math.radians(30) or not pinch_within_reach(env, B, up):
        yield from move_bottle(env, B, turn, outward, up)
        B = actor_matrix(u.bottle)
    approach, closing, centre = leaning_pinch(u, B, up)
    T_grasp = (first_reachable(env, [approach], closing, centre) or (frame(-approach, closing, centre),))[0]
    mat = (tilt @ np.r_[u.mat_p, 1.0])[:3]
    target = mat + up * (2 * MAT_HALF[2] + BODY_HALF + 0.003)

    def stand_up(R_aligned: np.ndarray, in_hand: np.ndarray) -> list[np.ndarray]:
        """Axis up, at every heading about it."""
        return [rotation(up, yaw) @ tilt[:3, :3] for yaw in np.radians(np.r_[0:360:15])]

    yield from pick_and_place(env, u.bottle, T_grasp, approach, lambda: target, up, clearance=0.03, orient=stand_up,
                              reconfigure=True)
    yield from hold(u.tcp_matrix(), OPEN, 5)


def pinch_within_reach(env, B: np.ndarray, up: np.ndarray) -> bool:
    approach, closing, position = leaning_pinch(env.unwrapped, B, up)
    return first_reachable(env, [approach], closing, position) is not None


def move_bottle(env, B: np.ndarray, turn: float, outward: np.ndarray, up: np.ndarray) -> Iterator[np.ndarray]:
    """Pinch the lying bottle (pose B) straight down at its body's centre, turn it by ``turn`` about the vertical
    and draw it towards the robot by the least of BOTTLE_SHIFTS after which the leaning pinch is within reach
    (none: not at all), and set it down again."""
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
        if not pinch_within_reach(env, moved, up):
            continue
        found = [p for p in (plan(shift, 1.0), plan(shift, -1.0))
                 if reachable(env, p[0], True) and reachable(env, p[2], True)]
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
    yield from via_joints(env, [(pre, OPEN, 0), (T_grasp, OPEN, SETTLE), (T_grasp, CLOSED, 5), (lifted, CLOSED, 0),
                                (turned, CLOSED, 0), (down, CLOSED, SETTLE), (down, OPEN, 3), (away, OPEN, 0)])


EXPERTS = {"StackBlocks-v1": stack_blocks_expert, "StoringToys-v1": storing_toys_expert, "BottlePlace-v1": bottle_place_expert,
           "Assembly-v1": assembly_expert}


def run_expert(env, seed: int, on_step=None) -> tuple[bool, list[np.ndarray]]:
    """Reset with ``seed``, follow the task's expert; returns (success, actions). ``on_step(obs, action)``."""
    obs, _ = env.reset(seed=seed)
    expert = EXPERTS[env.unwrapped.spec.id](env)
    actions, success = [], False
    for action in expert:
        if on_step is not None:
            on_step(obs, action)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        success = bool(info["success"][0])
        if success or bool(truncated):
            break
    return success, actions
