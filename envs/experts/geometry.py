"""Rotations and tcp frames for the experts (numpy): R (3, 3) rotations, T (4, 4) poses, vectors (3,)."""

from __future__ import annotations

import math

import numpy as np

from contract.actions import matrix_to_action


def pose_action(T: np.ndarray, gripper: float) -> np.ndarray:
    """A tcp pose T and finger opening (m) -> the 10-D action (10,) float32."""
    return matrix_to_action(T, gripper).astype(np.float32)


def frame(z_axis, y_hint, position) -> np.ndarray:
    """A tcp pose (4, 4) with approach axis z and closing axis as close to y_hint as possible."""
    z = np.asarray(z_axis, float) / np.linalg.norm(z_axis)
    y = np.asarray(y_hint, float) - np.dot(y_hint, z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, position
    return T


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` about the unit vector ``axis`` (Rodrigues)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def angle_deg(cosine: float) -> float:
    """The angle (deg) whose cosine is given (clipped to [-1, 1])."""
    return math.degrees(math.acos(float(np.clip(cosine, -1.0, 1.0))))


def same_rotation(A: np.ndarray, B: np.ndarray, tol_deg: float = 1.0) -> bool:
    """Whether the rotations of poses A and B (4, 4) are within ``tol_deg`` of each other."""
    return np.trace(A[:3, :3].T @ B[:3, :3]) > 1 + 2 * math.cos(math.radians(tol_deg))


def align_to(R: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that makes its axis nearest to ``up`` (either sign) equal to ``up``."""
    dots = R.T @ up
    k = int(np.argmax(np.abs(dots)))
    a = R[:, k] * np.sign(dots[k])
    axis = np.cross(a, up)
    if np.linalg.norm(axis) < 1e-9:
        return R
    return rotation(axis / np.linalg.norm(axis), math.acos(float(np.clip(a @ up, -1, 1)))) @ R


def align_axis(R: np.ndarray, k: int, direction: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that makes its axis k equal to the unit vector ``direction``."""
    axis = np.cross(R[:, k], direction)
    angle = math.atan2(np.linalg.norm(axis), float(R[:, k] @ direction))
    if np.linalg.norm(axis) < 1e-9:  # parallel, or antiparallel: any perpendicular axis turns it
        axis = np.cross(R[:, (k + 1) % 3], direction) if angle > 1 else direction
    return rotation(axis / np.linalg.norm(axis), angle) @ R


def turn_towards(R_from: np.ndarray, R_to: np.ndarray, share: float) -> np.ndarray:
    """The rotation ``share`` (0-1) of the way from R_from to R_to, about the one axis that turns one into the
    other."""
    D = R_to @ R_from.T
    axis = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    angle = math.atan2(np.linalg.norm(axis) / 2, (np.trace(D) - 1) / 2)
    if np.linalg.norm(axis) < 1e-12:
        return R_to if share == 1.0 else R_from  # the same rotation (or half a turn apart: no unique axis)
    return rotation(axis / np.linalg.norm(axis), share * angle) @ R_from


def horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    """v less its component along ``up``, normalised."""
    v = v - (v @ up) * up
    return v / np.linalg.norm(v)


def signed_angle(a: np.ndarray, b: np.ndarray, up: np.ndarray) -> float:
    """The angle about ``up`` from a to b (horizontal vectors)."""
    return math.atan2(float(np.cross(a, b) @ up), float(a @ b))


def about_up(T: np.ndarray, up: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    """T turned by ``angle`` about the vertical line through ``pivot``."""
    R = rotation(up, angle)
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = pivot + R @ (T[:3, 3] - pivot)
    return out
