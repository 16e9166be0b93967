"""Grasp selection: a reachable tcp pose (4, 4) and approach (3,) for an object lying or standing in the scene.

Every grasp function returns (T_grasp, approach, joints): the approach is a unit vector out of the surface (the
tcp's z is its opposite), joints the approach's IK path [(6,), ...] from the current joints, or None.
"""

from __future__ import annotations

import math

import numpy as np

from envs.experts.geometry import angle_deg, frame
from envs.experts.planner import Planner
from envs.tasks.common import actor_matrix

GRASP_LEAN_DEG = 35.0  # a tool leaning further than this from vertical is reached, near the table, at the edge
GRASP_TURN_STEP_DEG = 15.0  # the approach turns about the closing axis in these steps, from the surface normal
GRASP_BLENDS = [0.85, 0.7, 0.55]  # last resorts: approach = (1 - b) * table normal + b * surface normal
PRE_GRASP = 0.05  # m back along the approach before and after a grasp
FINGERTIP = 0.015  # m the fingertips reach past the tcp
LEANS_DEG = (0.0, 20.0, 35.0)  # tool lean from vertical for side-pinching upright objects, tried in order


def on_board(planner: Planner, p_world: np.ndarray) -> bool:
    """Whether a point (an object's centre, (3,)) is over the inclined board and within 5 cm of its surface."""
    u = planner.env
    p = (planner.base_inv @ np.r_[p_world, 1.0])[:3]
    local = u.slope_R.T @ (p - u.slope_p)
    return bool(np.all(np.abs(local[:2]) <= np.add(u.SLOPE_HALF[:2], 0.01)) and 0 < local[2] - u.SLOPE_HALF[2] < 0.05)


def first_reachable(planner: Planner, approaches, closing, position):
    """(T_grasp, approach, joints of that approach) for the first unit approach direction whose straight approach
    from the pre-grasp pose the arm can follow on one IK branch, closing along ``closing`` or, the fingers being
    mirror images, its opposite (half a turn of the wrist, which J6's +-120 deg may not allow the other way), or
    None. The joints are planned from the current ones: pass them to pick_and_place before the arm moves."""
    for a in approaches:
        for c in (closing, -np.asarray(closing)):
            T = frame(-a, c, position)
            pre = T.copy()
            pre[:3, 3] += PRE_GRASP * a
            path = planner.approach_path(T, pre, planner.joint_target)
            if path is not None:
                return T, a, path
    return None


def grasp_frame(planner: Planner, position, out_of_surface, closing, up) -> tuple[np.ndarray, np.ndarray, list | None]:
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
    """
    n = np.asarray(out_of_surface, float) / np.linalg.norm(out_of_surface)
    c = np.asarray(closing, float) - (np.asarray(closing, float) @ n) * n
    c /= np.linalg.norm(c)
    along = np.cross(c, n)
    along = along if along @ up >= 0 else -along
    to_up = math.atan2(float(along @ up), float(n @ up))  # the turn that brings the approach nearest to up
    turns = np.radians(np.r_[0:90:GRASP_TURN_STEP_DEG])
    approaches = [math.cos(t) * n + math.sin(t) * along for t in turns[turns <= to_up + math.radians(15)]]
    # stable: the leans within the limit keep their turn order
    approaches.sort(key=lambda a: max(angle_deg(a @ up), GRASP_LEAN_DEG))
    blends = [(1 - b) * np.asarray(up, float) + b * n for b in GRASP_BLENDS]
    approaches += [a / np.linalg.norm(a) for a in blends]
    # none reachable: let the episode fail visibly, the IK reports how far off it is
    return first_reachable(planner, approaches, c, position) or (frame(-n, c, position), n, None)


def closing_axis(R: np.ndarray, normal: np.ndarray, tilt: np.ndarray, axes=(0, 1, 2)) -> np.ndarray:
    """The object's axis (of ``axes``) that lies in the surface and is nearest to the robot's y (the most level:
    the approach can turn furthest towards up about it), signed along it."""
    candidates = [R[:, k] for k in axes if abs(R[:, k] @ normal) < 0.7]
    y = max(candidates, key=lambda a: abs(a @ tilt[:3, 1]))
    return y if y @ tilt[:3, 1] >= 0 else -y


def lying_grasp(planner: Planner, obj, half_extents, closable=(0, 1, 2),
                middle=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, list | None]:
    """grasp_frame for a box-like object (``half_extents`` (3,) along its axes) where it lies now, on the board or
    on the table: the approach out of its face nearest to the surface's normal, the fingers across the most level
    of its ``closable`` axes in that face, the tcp high enough over the centre (at least 6 mm) that the fingertips
    stay 3 mm clear of the surface; ``middle``: the object-frame point the fingers close around."""
    tilt, up = planner.base, planner.up
    pose = actor_matrix(obj)
    surface = tilt[:3, :3] @ planner.env.slope_R[:, 2] if on_board(planner, pose[:3, 3]) else up
    dots = pose[:3, :3].T @ surface
    k = int(np.argmax(np.abs(dots)))
    out = pose[:3, k] * np.sign(dots[k])
    closing = closing_axis(pose[:3, :3], out, tilt, [j for j in closable if j != k])
    above_centre = max(0.006, FINGERTIP + 0.003 - half_extents[k])
    return grasp_frame(planner, (pose @ np.r_[middle, 1.0])[:3] + out * above_centre, out, closing, up)


def upright_grasp(planner: Planner, position, closing, up) -> tuple[np.ndarray, np.ndarray, list | None]:
    """Pinch an upright object across ``closing`` from above, the tool leaning outwards (away from the base)
    about the closing axis as far as needed for the IK to reach it (LEANS_DEG)."""
    closing = closing - (closing @ up) * up
    closing /= np.linalg.norm(closing)
    radial = position - planner.base[:3, 3]
    radial = radial - (radial @ up) * up - (radial @ closing) * closing
    radial /= np.linalg.norm(radial)
    approaches = [math.cos(lean) * up - math.sin(lean) * radial for lean in np.radians(LEANS_DEG)]
    return first_reachable(planner, approaches, closing, position) or (frame(-up, closing, position), up, None)
