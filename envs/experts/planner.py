"""The experts' motion planner: the twin's IK, its base matrix and joint target, joint-space paths through them.

Poses are world-frame tcp matrices (4, 4), joints (6,) arrays; ``via_joints`` yields 10-D actions (10,).
"""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from envs.experts.geometry import pose_action, same_rotation
from robots.piper import READY_QPOS

JOINT_SPEED = 0.05  # rad per 10 Hz step for the fastest joint near objects (0.5 rad/s; the firmware allows 3)
TRANSIT_SPEED = 0.1  # rad per step between objects, the hand empty
SETTLE = 2  # steps held still before the fingers close or open: the smoothed arm trails its targets
LINE_STEP = 0.01  # m between the solved poses of a straight move
LINE_TOLERANCE = 0.002  # m a straight move's poses may miss the line by

_SEEDS = np.random.default_rng(0).uniform([-1.5, 0.3, -2.5, -1.5, -1.2, -1.5], [1.5, 2.8, -0.3, 1.5, 1.2, 1.5], (8, 6))


class Planner:
    """Plans for one twin environment (``env``, wrapped or not): ``ik`` solves in the robot base frame, ``base``
    (4, 4) maps it to the world, ``up`` (3,) is the table's normal, ``joint_target`` (6,) the joints the arm is
    driven to now (the env's, read at each call: every step changes it)."""

    def __init__(self, env):
        self.env = env.unwrapped
        self.ik = self.env.ik
        self.base = self.env.base_pose.to_transformation_matrix()
        self.base_inv = np.linalg.inv(self.base)
        self.up = self.base[:3, 2]

    @property
    def joint_target(self) -> np.ndarray:
        return self.env.joint_target

    def tcp_matrix(self) -> np.ndarray:
        """The tcp's world-frame pose (4, 4) now."""
        return self.env.tcp_matrix()

    def forward(self, q: np.ndarray) -> np.ndarray:
        """World-frame tcp pose (4, 4) of joints q (6,)."""
        return self.base @ self.ik.forward(q)

    def seeds(self, T_base: np.ndarray, reconfigure: bool) -> np.ndarray:
        """IK starting points (n, 6) besides the current joints: the ready pose, a few fixed ones and, with
        ``reconfigure``, the IK atlas's nearest to the base-frame pose (joints far from the current ones)."""
        return np.vstack([READY_QPOS, _SEEDS] + ([self.ik.nearby_seeds(T_base)] if reconfigure else []))

    def solve_pose(self, T_world: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray, bool]:
        """Joints (6,) for a world-frame tcp pose, from q_seed, else from fixed seeds and the IK atlas's nearest,
        and whether they reach it (else they are the IK's best effort)."""
        T = self.base_inv @ T_world
        result = self.ik.solve(T[None], q_seed)
        if not result.ok:
            result = self.ik.solve(T[None], q_seed, extra_seeds=self.seeds(T, reconfigure=True))
        reached = result.pos_err[0] <= self.ik.pos_tolerance and result.rot_err[0] <= self.ik.rot_tolerance
        return result.q[0], bool(reached)

    def reachable(self, T_world: np.ndarray, reconfigure: bool = False) -> bool:
        """Whether the IK reaches a world-frame tcp pose (from the current joints or a few fixed seeds); with
        ``reconfigure``, also through joints far from the current ones (seeds from the IK's atlas; via_joints
        moves there in joint space)."""
        T = self.base_inv @ T_world
        result = self.ik.solve(T[None], self.joint_target, extra_seeds=self.seeds(T, reconfigure))
        return result.ok or (reconfigure and "jumps" in result.message)

    def solve_along(self, T_from: np.ndarray, T_to: np.ndarray, q_from: np.ndarray,
                    step: float = LINE_STEP) -> list[np.ndarray] | None:
        """Joints (6,) along the straight line from T_from (joints q_from) to T_to (same rotation), one per
        ``step`` metres, each solved from the last: they stay on q_from's branch and keep the tool on the line (a
        plain solve may land on another branch, and joint interpolation between branches swings the arm next to
        the object). None where the branch does not reach the whole line."""
        q, path = q_from, []
        n = max(1, math.ceil(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / step))
        for s in np.linspace(0, 1, n + 1)[1:]:
            T = T_to.copy()
            T[:3, 3] = (1 - s) * T_from[:3, 3] + s * T_to[:3, 3]
            result = self.ik.solve((self.base_inv @ T)[None], q)
            if result.pos_err[0] > LINE_TOLERANCE:
                return None
            q = result.q[0]
            path.append(q)
        return path

    def approach_path(self, T_grasp: np.ndarray, pre: np.ndarray, q_near: np.ndarray) -> list[np.ndarray] | None:
        """Joints (6,) along the straight approach from the pre-grasp pose to T_grasp, all on one IK branch (the
        two poses solved on their own may sit on different branches, and the arm would swing between them next
        to the object): the grasp solved near q_near and continued back to pre, else pre solved near q_near and
        continued to the grasp, else the same from half as far back (near a joint limit the branch that reaches
        the grasp may end short of pre). None if no branch holds the approach."""
        q_grasp, grasp_ok = self.solve_pose(T_grasp, q_near)
        for fraction in (1.0, 0.5):
            start = pre.copy()
            start[:3, 3] = T_grasp[:3, 3] + fraction * (pre[:3, 3] - T_grasp[:3, 3])
            back = self.solve_along(T_grasp, start, q_grasp) if grasp_ok else None
            if back is not None:
                return back[::-1] + [q_grasp]
            q_pre, ok = self.solve_pose(start, q_near)
            forward = self.solve_along(start, T_grasp, q_pre) if ok else None
            if forward is not None:
                return [q_pre] + forward
        return None

    def via_joints(self, waypoints) -> Iterator[np.ndarray]:
        """Go through tcp waypoints [(T_world, gripper, hold_steps[, q])] by interpolating in joint space.

        Each waypoint is solved once unless its joints are given (q (6,), or a straight path to it (n, 6)): a
        short move at a fixed rotation (lift, descent) by continuation along the straight line, at JOINT_SPEED;
        any other is a transit (from the previous solution, else from several seeds; via clear_path), at
        TRANSIT_SPEED with the fingers open. The 10-D actions are the forward kinematics of the interpolated
        joints, so every intermediate pose is reachable and consecutive poses never change IK branch.
        """
        q = self.joint_target
        T_prev = self.forward(q)
        for T_world, gripper, hold_steps, *given in waypoints:
            straight = None
            if given and np.ndim(given[0]) == 2:
                straight = list(given[0])
            elif not given and same_rotation(T_prev, T_world) and np.linalg.norm(T_world[:3, 3] - T_prev[:3, 3]) < 0.1:
                straight = self.solve_along(T_prev, T_world, q)
            if straight is not None:
                path, speed = [q] + straight, JOINT_SPEED
            else:
                path = [q] + self.clear_path(q, given[0] if given else self.solve_pose(T_world, q)[0])
                speed = TRANSIT_SPEED if gripper > 0 else JOINT_SPEED  # an object in the hand moves slowly
            q_next = path[-1]
            for a, b in zip(path[:-1], path[1:]):
                n = max(1, math.ceil(np.abs(b - a).max() / speed))
                for i in range(1, n + 1):
                    yield pose_action(self.forward(a + (b - a) * i / n), gripper)
            if speed == TRANSIT_SPEED:  # the arm trails a fast transit: let it arrive before a straight move starts
                hold_steps = max(hold_steps, SETTLE)
            for _ in range(hold_steps):
                yield pose_action(self.forward(q_next), gripper)
            q, T_prev = q_next, T_world

    def clear_path(self, q0: np.ndarray, q1: np.ndarray, depth: int = 0) -> list[np.ndarray]:
        """Joint via points (6,) from q0 to q1 (q1 included) whose straight joint-space segments keep the tcp
        above its endpoints, less 1 cm: a big change of arm configuration would otherwise swing the tool (and
        what it holds) through the scene. A dipping segment is split at its middle with the shoulder drawn back
        by 0.2 rad, which lifts the tcp about 6 cm."""
        s = np.linspace(0, 1, 12)[:, None]
        z = self.ik.forward(q0 + (q1 - q0) * s)[:, 2, 3]
        if z.min() >= min(z[0], z[-1]) - 0.01 or depth >= 3:
            return [q1]
        via = (q0 + q1) / 2
        via[1] = max(via[1] - 0.2, 0.0)
        return self.clear_path(q0, via, depth + 1) + self.clear_path(via, q1, depth + 1)
