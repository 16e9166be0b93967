"""The one observation function, shared by the twin and the real rig: cameras + robot state -> policy observation.

    obs = policy_observation(head_rgb, head_depth_mm, K, cam_to_world, hand_rgb, tcp_pose, gripper_qpos,
                             drop=robot_mask, table_pose=table_to_world)

Keys: ``point_cloud`` (1024, 6) float32 xyz metres (world frame) + rgb in [0, 1]: the scene above the table (the
workspace box, in the table's frame) farthest-point sampled to 1024 - ``N_TABLE`` points, and ``N_TABLE`` points of
the table's own plane (within ``TABLE_BAND`` of it), so that an SO(3)-equivariant network sees which way is up and
that "up" turns with the table; ``robot0_eye_in_hand_image`` (84, 84, 3) uint8; ``robot0_eef_pos`` (3,);
``robot0_eef_quat`` (4,) xyzw; ``robot0_gripper_qpos`` (2,) finger openings in metres. Camera frames follow
OpenCV (x right, y down, z forward), as both SAPIEN's ``extrinsic_cv`` and RealSense report them.

``drop`` (H, W) bool marks head pixels to leave out before cropping and sampling: the robot. The twin passes its
head camera's segmentation of the robot's links; the real rig will pass the robot's own mesh rendered at the
measured joints into the calibrated head camera (not yet). ``table_pose`` (4, 4) maps the table frame (top at
z = 0, x-y = the workspace's) to the world: the twin knows it (the tilt), the real rig takes its calibration's
table plane; identity is the untilted rig.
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
#: points of the table's plane kept in the cloud (of N_POINTS), and how far from the plane (m) a point counts as on it
N_TABLE, TABLE_BAND = 32, 0.004
#: the table points are taken within this margin (m) of the scene's x-y extent (in the table frame)
TABLE_MARGIN = 0.05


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
                      workspace=WORKSPACE, n: int = N_POINTS, drop: np.ndarray | None = None, table_pose=None,
                      n_table: int = N_TABLE) -> np.ndarray:
    """Head RGB-D -> (n, 6) float32 cloud in the world frame: ``drop`` pixels left out, the scene cropped to
    ``workspace`` (in the table frame) and FPS-sampled, with ``n_table`` FPS samples of the table plane."""
    return fuse_point_cloud([(rgb, depth_mm, K, cam_to_world, drop)], workspace, n, table_pose, n_table)


def fuse_point_cloud(views, workspace=WORKSPACE, n: int = N_POINTS, table_pose=None, n_table: int = 0) -> np.ndarray:
    """RGB-D views [(rgb (H, W, 3) uint8, depth (H, W) mm, K, cam_to_world (4, 4) of the OpenCV camera frame[,
    drop (H, W) bool: pixels to leave out])] -> (n, 6) float32 cloud in the world frame: the views' points together,
    cropped to ``workspace`` and FPS-sampled.

    ``workspace`` (lo, hi) is a box in the frame ``table_pose`` (4, 4, table -> world; None = the world frame).
    With ``n_table`` > 0, up to that many of the points are FPS samples of those within ``TABLE_BAND`` of the
    plane z = 0 of that frame, below the box's floor and within ``TABLE_MARGIN`` of the scene's x-y extent (inside
    the box's); the scene's come first (repeated when it
    has fewer than the rest: the table's share stays fixed).
    """
    lo, hi = (np.asarray(b, float) for b in workspace)
    world_from_table = np.eye(4) if table_pose is None else np.asarray(table_pose, float)
    # camera -> table frame in one transform; the kept points go back to the world frame
    table_from_cam = [np.linalg.inv(world_from_table) @ np.asarray(v[3], float) for v in views]
    scene_pts, scene_rgb, table_pts, table_rgb = [], [], [], []
    for view, T in zip(views, table_from_cam):
        rgb, depth_mm, K = view[:3]
        drop = view[4] if len(view) > 4 else None
        pts = depth_to_points(depth_mm, K) @ T[:3, :3].T + T[:3, 3]  # NaN compares False below: invalid is dropped
        colour = rgb.reshape(-1, 3)
        if drop is not None:
            drop = np.asarray(drop, bool)
            if drop.shape != depth_mm.shape:
                raise ValueError(f"drop mask has shape {drop.shape}, the depth image {depth_mm.shape}")
            pts, colour = pts[~drop.reshape(-1)], colour[~drop.reshape(-1)]
        in_xy = np.all((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2]), axis=1)
        scene = in_xy & (pts[:, 2] >= lo[2]) & (pts[:, 2] <= hi[2])
        scene_pts.append(pts[scene])
        scene_rgb.append(colour[scene])
        if n_table:
            table = in_xy & (np.abs(pts[:, 2]) <= TABLE_BAND) & (pts[:, 2] < lo[2])
            table_pts.append(pts[table])
            table_rgb.append(colour[table])
    pts, colour = np.concatenate(scene_pts), np.concatenate(scene_rgb)
    t_pts = np.concatenate(table_pts) if n_table else np.zeros((0, 3), np.float32)
    t_colour = np.concatenate(table_rgb) if n_table else np.zeros((0, 3), np.uint8)
    if len(pts) + len(t_pts) == 0:
        raise ValueError("point cloud is empty after cropping to the workspace: check the camera pose and depth")
    if len(pts) and len(t_pts):  # the table around the scene only: spread over the whole box, FPS would make the
        near = np.all((t_pts[:, :2] >= pts[:, :2].min(0) - TABLE_MARGIN) &  # coarse levels of the encoder table
                      (t_pts[:, :2] <= pts[:, :2].max(0) + TABLE_MARGIN), axis=1)
        t_pts, t_colour = t_pts[near], t_colour[near]
    k = n if len(pts) == 0 else min(len(t_pts), n_table)  # the table's share; a small scene is padded by repeats
    sel, t_sel = farthest_point_sampling(pts, n - k) if n > k else [], farthest_point_sampling(t_pts, k) if k else []
    out = np.concatenate([pts[sel], t_pts[t_sel]])
    out = out @ world_from_table[:3, :3].T + world_from_table[:3, 3]
    rgb_out = np.concatenate([colour[sel], t_colour[t_sel]]).astype(np.float32) / 255.0
    return np.concatenate([out, rgb_out], 1).astype(np.float32)


def hand_image(rgb: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Wrist RGB (H, W, 3) uint8 -> centre square crop resized to (size, size, 3) uint8."""
    H, W = rgb.shape[:2]
    s = min(H, W)
    crop = rgb[(H - s) // 2:(H - s) // 2 + s, (W - s) // 2:(W - s) // 2 + s]
    if s == size:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def policy_observation(head_rgb, head_depth_mm, K, cam_to_world, hand_rgb, tcp_pose, gripper_qpos,
                       workspace=WORKSPACE, drop=None, table_pose=None) -> dict:
    """Everything the policy sees at one step. tcp_pose (4, 4) in the world frame; gripper_qpos (2,) metres;
    ``drop`` (H, W) bool head pixels to leave out (the robot); ``table_pose`` (4, 4) table -> world (None: the
    world frame)."""
    tcp_pose = np.asarray(tcp_pose, dtype=np.float64)
    return {
        "point_cloud": build_point_cloud(head_rgb, head_depth_mm, K, cam_to_world, workspace, drop=drop,
                                         table_pose=table_pose),
        "robot0_eye_in_hand_image": hand_image(hand_rgb),
        "head_image": hand_image(head_rgb),  # DP's head camera: the same centre square, resized to 84
        "robot0_eef_pos": tcp_pose[:3, 3].astype(np.float32),
        "robot0_eef_quat": matrix_to_quat_xyzw(tcp_pose[:3, :3]).astype(np.float32),
        "robot0_gripper_qpos": np.asarray(gripper_qpos, dtype=np.float32),
    }
