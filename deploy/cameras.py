"""The real rig's cameras through pyrealsense2: the head D435 (RGB-D, depth aligned to colour) and the wrist
D435 (RGB). ``deploy/run_piper.py`` turns their frames into the policy observation with the function the twin
uses (envs/observation.py).

Camera file (JSON):

    {"head": {"serial": "123456789012", "cam_to_base": [[...4 rows of 4...]]},   # calibrated extrinsic, m
     "hand": {"serial": "234567890123"},
     "width": 640, "height": 480, "fps": 30}

``cam_to_base`` maps the head camera's OpenCV frame (x right, y down, z forward), as RealSense reports it, to the
robot base frame.

Optional, written by ``deploy/calibrate.py`` (files without them load as before): ``hand.cam_to_flange`` (4, 4) the
wrist camera's OpenCV frame -> the J6 flange (URDF ``link6``); ``table_to_base`` (4, 4) the table frame (z up, top at
z = 0) -> the base frame, the table plane the wrist calibration measured; ``calibration`` (dict) what each
calibration run reported (date, views, board, residuals, thresholds). Missing ``table_to_base`` means identity:
the table top is the base's plane z = 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def load_camera_file(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera file {path} does not exist")
    cfg = json.loads(path.read_text())
    for key in ("head", "hand"):
        if key not in cfg or "serial" not in cfg[key]:
            raise ValueError(f"camera file {path}: missing {key!r} with a 'serial'")
    cfg["head"]["cam_to_base"] = rigid(cfg["head"].get("cam_to_base", []), f"camera file {path}: head.cam_to_base")
    if "cam_to_flange" in cfg["hand"]:
        cfg["hand"]["cam_to_flange"] = rigid(cfg["hand"]["cam_to_flange"], f"camera file {path}: hand.cam_to_flange")
    cfg["table_to_base"] = rigid(cfg.get("table_to_base", np.eye(4)), f"camera file {path}: table_to_base")
    return cfg


def rigid(value, name: str) -> np.ndarray:
    """A 4x4 rigid transform from JSON, else ValueError naming it."""
    try:
        T = np.asarray(value, float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a rigid 4x4 transform, got {value!r}") from None
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
        raise ValueError(f"{name} must be a rigid 4x4 transform, got {T.tolist()}")
    return T


def intrinsics(profile, rs) -> tuple[np.ndarray, np.ndarray]:
    """A started pipeline's colour stream -> (K (3, 3), distortion (5,): the device's Brown-Conrady coefficients)."""
    intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
    return np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1]]), np.asarray(intr.coeffs, float)


class RealSenseRig:
    """Both D435s: ``K`` / ``dist`` the head colour stream's intrinsics, ``K_hand`` / ``dist_hand`` the wrist's."""

    def __init__(self, cfg: dict):
        import pyrealsense2 as rs  # the optional hardware extra: imported only where a rig is opened

        self.rs, self.cfg = rs, cfg
        w, h, fps = cfg.get("width", 640), cfg.get("height", 480), cfg.get("fps", 30)
        found = {d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()}
        for key in ("head", "hand"):
            if cfg[key]["serial"] not in found:
                raise RuntimeError(f"RealSense {key} camera {cfg[key]['serial']} is not connected "
                                   f"(connected: {sorted(found) or 'none'})")
        self.head, self.hand = rs.pipeline(), rs.pipeline()
        c = rs.config()
        c.enable_device(cfg["head"]["serial"])
        c.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        c.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        profile = self.head.start(c)
        self.depth_scale_mm = profile.get_device().first_depth_sensor().get_depth_scale() * 1000.0
        self.K, self.dist = intrinsics(profile, rs)
        self.align = rs.align(rs.stream.color)
        c = rs.config()
        c.enable_device(cfg["hand"]["serial"])
        c.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        self.K_hand, self.dist_hand = intrinsics(self.hand.start(c), rs)

    @classmethod
    def from_file(cls, path) -> "RealSenseRig":
        return cls(load_camera_file(path))

    def frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(head RGB (H, W, 3) uint8, head depth (H, W) uint16 mm aligned to colour, hand RGB)."""
        fs = self.align.process(self.head.wait_for_frames(timeout_ms=1000))
        rgb = np.asanyarray(fs.get_color_frame().get_data()).copy()
        depth = (np.asanyarray(fs.get_depth_frame().get_data()) * self.depth_scale_mm).astype(np.uint16)
        hand = np.asanyarray(self.hand.wait_for_frames(timeout_ms=1000).get_color_frame().get_data()).copy()
        return rgb, depth, hand
