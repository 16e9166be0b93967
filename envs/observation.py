"""The one observation function, shared by the twin and the real rig: cameras + robot state -> policy observation.

    obs = policy_observation(head_rgb, head_depth_mm, K, cam_to_world, hand_rgb, tcp_pose, gripper_qpos)

Keys: ``point_cloud`` (1024, 6) float32 xyz metres (world frame) + rgb in [0, 1], cropped to the workspace and
farthest-point sampled; ``robot0_eye_in_hand_image`` (84, 84, 3) uint8; ``robot0_eef_pos`` (3,);
``robot0_eef_quat`` (4,) xyzw; ``robot0_gripper_qpos`` (2,) finger openings in metres. Camera frames follow
OpenCV (x right, y down, z forward), as both SAPIEN's ``extrinsic_cv`` and RealSense report them.
"""

from __future__ import annotations

import cv2
import fpsample
import numpy as np

from contract.rotations import matrix_to_quat_xyzw

N_POINTS = 1024
IMAGE_SIZE = 84
#: workspace box in the world frame (m): in front of the robot, above the table top (z = 0), below the camera
WORKSPACE = (np.array([0.0, -0.4, 0.004]), np.array([0.7, 0.4, 0.5]))


def depth_to_points(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (H, W) in millimetres (0 = no return) -> camera-frame points (H*W, 3) metres; NaN where invalid."""
    H, W = depth_mm.shape
    z = depth_mm.astype(np.float32) / 1000.0
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], -1).reshape(-1, 3)
    pts[z.reshape(-1) <= 0] = np.nan
    return pts


def farthest_point_sampling(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of n farthest-point samples of points (N, 3), starting at the point farthest from the centroid.

    Deterministic (fpsample's exact bucket FPS, about 5 ms for 8k points where a numpy loop takes 50 ms).
    Fewer than n points are padded by repeating samples.
    """
    N = len(points)
    if N <= n:
        return np.concatenate([np.arange(N), np.arange(n - N) % max(N, 1)])
    start = int(np.argmax(((points - points.mean(0)) ** 2).sum(1)))
    return np.asarray(fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(points, np.float32), n, h=7,
                                                          start_idx=start), dtype=np.int64)


def build_point_cloud(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                      workspace=WORKSPACE, n: int = N_POINTS) -> np.ndarray:
    """Head RGB-D -> (n, 6) float32 cloud in the world frame, cropped to ``workspace`` and FPS-sampled."""
    return fuse_point_cloud([(rgb, depth_mm, K, cam_to_world)], workspace, n)


def fuse_point_cloud(views, workspace=WORKSPACE, n: int = N_POINTS) -> np.ndarray:
    """RGB-D views [(rgb (H, W, 3) uint8, depth (H, W) mm, K, cam_to_world (4, 4) of the OpenCV camera frame)]
    -> (n, 6) float32 cloud in the world frame: the views' points together, cropped, FPS-sampled."""
    lo, hi = workspace
    all_pts, all_colour = [], []
    for rgb, depth_mm, K, cam_to_world in views:
        pts = depth_to_points(depth_mm, K) @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
        keep = np.all((pts >= lo) & (pts <= hi), axis=1)  # NaN compares False: invalid depth is dropped
        all_pts.append(pts[keep])
        all_colour.append(rgb.reshape(-1, 3)[keep].astype(np.float32) / 255.0)
    pts, colour = np.concatenate(all_pts), np.concatenate(all_colour)
    if len(pts) == 0:
        raise ValueError("point cloud is empty after cropping to the workspace: check the camera pose and depth")
    sel = farthest_point_sampling(pts, n)
    return np.concatenate([pts[sel], colour[sel]], 1).astype(np.float32)


def hand_image(rgb: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Wrist RGB (H, W, 3) uint8 -> centre square crop resized to (size, size, 3) uint8."""
    H, W = rgb.shape[:2]
    s = min(H, W)
    crop = rgb[(H - s) // 2:(H - s) // 2 + s, (W - s) // 2:(W - s) // 2 + s]
    if s == size:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def policy_observation(head_rgb, head_depth_mm, K, cam_to_world, hand_rgb, tcp_pose, gripper_qpos,
                       workspace=WORKSPACE) -> dict:
    """Everything the policy sees at one step. tcp_pose (4, 4) in the world frame; gripper_qpos (2,) metres."""
    tcp_pose = np.asarray(tcp_pose, dtype=np.float64)
    return {
        "point_cloud": build_point_cloud(head_rgb, head_depth_mm, K, cam_to_world, workspace),
        "robot0_eye_in_hand_image": hand_image(hand_rgb),
        "robot0_eef_pos": tcp_pose[:3, 3].astype(np.float32),
        "robot0_eef_quat": matrix_to_quat_xyzw(tcp_pose[:3, :3]).astype(np.float32),
        "robot0_gripper_qpos": np.asarray(gripper_qpos, dtype=np.float32),
    }
