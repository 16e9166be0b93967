"""Rig check: what the policy would see, as PNGs, and warnings where the calibration or the scene look wrong.

    python deploy/check_rig.py --cameras rig.json --can can0 --out rig_check     # the real rig (reads, never moves)
    python deploy/check_rig.py --sim --out rig_check                            # the twin's cameras
    python deploy/check_rig.py --sim --cameras rig.json --out rig_check         # a calibration against the twin

Writes into ``--out``: ``cloud.png`` (the policy's cropped head cloud, envs/observation.py's output, from two
viewpoints, with the base frame and the tcp frame drawn in), ``head.png`` (the head camera's image with the base and
tcp frames projected through the calibration: they must sit on the robot), ``wrist.png`` (the wrist image at full
size and as the policy's 84x84), ``check.json`` (the figures below and the warnings). ``--show`` also opens them
where a display exists.

Warnings (stderr, exit code 1; the PNGs are written all the same):

- fewer than ``--min-points`` head points inside the workspace box, from the table top up (the camera does not see
  the workspace, or the extrinsic puts the cloud elsewhere);
- the table plane fitted to the head cloud's low points (RANSAC, then least squares) is more than ``--max-table-deg``
  or ``--max-table-mm`` (at the workspace's centre) from the table plane of the camera file (``table_to_base``;
  identity: the base's z = 0).

With ``--sim --cameras FILE`` the twin renders from its own true cameras while the cloud is built with the file's
extrinsic and table plane: a wrong calibration shows as it would on the rig.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402  (after the path)
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

from deploy.cameras import load_camera_file  # noqa: E402
from e3flow.errors import UserError, add_debug_argument, run_main  # noqa: E402
from e3flow.files import atomic_write  # noqa: E402
from robots.piper.kinematics import PiperIK  # noqa: E402

MIN_POINTS = 1024  # envs/observation.N_POINTS: the points of the cloud the policy gets
TABLE_BAND = 0.01  # m below the table plane that still counts as inside the workspace (depth noise)
MAX_TABLE_DEG, MAX_TABLE_MM = 2.0, 10.0
LOW_BAND = 0.06  # m: points this close to the calibrated table plane are the "low points" the table is fitted to


@dataclass
class Frames:
    """One moment of the rig. Frames: cam_to_base (4, 4) head OpenCV camera -> base; table_to_base (4, 4) table
    (z up, top at z = 0) -> base; q (6,) measured joints, rad; finger (m, per finger)."""

    head_rgb: np.ndarray  # (H, W, 3) uint8
    head_depth_mm: np.ndarray  # (H, W) uint16, aligned to the colour image
    K: np.ndarray  # (3, 3) head colour intrinsics
    cam_to_base: np.ndarray
    table_to_base: np.ndarray
    hand_rgb: np.ndarray  # (h, w, 3) uint8
    q: np.ndarray
    finger: float
    drop: np.ndarray | None = None  # (H, W) bool: the robot's pixels where known (the twin's segmentation)


# ---- what the policy sees -----------------------------------------------------------------------------------------
def observe(f: Frames, tcp: np.ndarray) -> dict:
    """The one observation function (envs/observation.py) on these frames; tcp (4, 4) in the base frame."""
    from envs.observation import policy_observation  # noqa: the one observation function, shared with the twin

    return policy_observation(head_rgb=f.head_rgb, head_depth_mm=f.head_depth_mm, K=f.K, cam_to_world=f.cam_to_base,
                              hand_rgb=f.hand_rgb, tcp_pose=tcp, gripper_qpos=np.array([f.finger, f.finger]),
                              drop=f.drop, table_pose=f.table_to_base)


def table_frame_points(f: Frames) -> np.ndarray:
    """The head camera's valid points (n, 3) in the table frame of the camera file, the robot's pixels left out."""
    from envs.observation import depth_to_points

    pts = depth_to_points(f.head_depth_mm, f.K)
    keep = np.isfinite(pts[:, 0])
    if f.drop is not None:
        keep &= ~np.asarray(f.drop, bool).reshape(-1)
    T = np.linalg.inv(f.table_to_base) @ f.cam_to_base
    return pts[keep] @ T[:3, :3].T + T[:3, 3]


def fit_plane(pts: np.ndarray, tol: float = 0.005, iterations: int = 200, seed: int = 0):
    """RANSAC plane through pts (n, 3), refined by least squares on its inliers -> (unit normal, up; point), or None
    with fewer than 3 points."""
    if len(pts) < 3:
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs((pts - a) @ n) < tol).sum())
        if count > best_count:
            best, best_count = (n, a), count
    if best is None:
        return None
    n, a = best
    inliers = pts[np.abs((pts - a) @ n) < tol]
    centre = inliers.mean(0)
    n = np.linalg.svd(inliers - centre)[2][2]
    return (n if n[2] >= 0 else -n), centre


def check(f: Frames, workspace, min_points: int, max_deg: float, max_mm: float) -> tuple[dict, list[str]]:
    """Figures of the rig and the warnings they raise (see the module's docstring)."""
    lo, hi = (np.asarray(b, float) for b in workspace)
    pts = table_frame_points(f)
    in_xy = np.all((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2]), axis=1)
    # the workspace box down to the table top: an empty table in view is a good view, a wall or the floor is not
    n_box = int((in_xy & (pts[:, 2] >= -TABLE_BAND) & (pts[:, 2] <= hi[2])).sum())
    n_scene = int((in_xy & (pts[:, 2] >= lo[2]) & (pts[:, 2] <= hi[2])).sum())
    figures, warnings = {"workspace_points": n_box, "scene_points": n_scene}, []
    if n_box < min_points:
        warnings.append(f"only {n_box} head points inside the workspace (fewer than {min_points}): the camera does "
                        f"not see the workspace, or its extrinsic puts the cloud elsewhere")
    low = pts[in_xy & (np.abs(pts[:, 2]) <= LOW_BAND)]
    sub = low[np.random.default_rng(0).permutation(len(low))[:5000]]  # enough for a plane; keeps the check fast
    plane = fit_plane(sub)
    if plane is None or len(sub) < 50:
        figures["table_points"] = int(len(low))
        warnings.append(f"no table found within {LOW_BAND * 100:.0f} cm of the calibrated table plane "
                        f"({len(low)} points there): the table is not where the camera file says")
        return figures, warnings
    n, p = plane
    centre = (lo[:2] + hi[:2]) / 2
    height = float(p[2] - ((centre - p[:2]) @ n[:2]) / n[2])  # the fitted plane's z above the workspace's centre
    tilt = float(np.degrees(np.arccos(np.clip(n[2], -1.0, 1.0))))
    figures.update(table_points=int(len(low)), table_tilt_deg=tilt, table_offset_mm=height * 1000)
    if tilt > max_deg or abs(height) * 1000 > max_mm:
        warnings.append(f"the table plane seen by the head camera is {tilt:.1f} deg and {height * 1000:.1f} mm from "
                        f"where the camera file says (limits {max_deg} deg, {max_mm} mm): recalibrate")
    return figures, warnings


# ---- pictures -----------------------------------------------------------------------------------------------------
def draw_axes(ax, T: np.ndarray, length: float, label: str) -> None:
    for i, colour in enumerate("rgb"):
        end = T[:3, 3] + length * T[:3, i]
        ax.plot(*zip(T[:3, 3], end), color=colour, linewidth=2)
    ax.text(*T[:3, 3], label, fontsize=8)


def cloud_png(path: Path, cloud: np.ndarray, tcp: np.ndarray) -> None:
    """The policy's cloud (N, 6: base-frame xyz + rgb 0-1) from the head camera's side and from above, with the base
    and tcp frames (x red, y green, z blue)."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(10, 5))
    for k, (elev, azim, title) in enumerate(((25, 30, "from the head camera's side"), (85, -90, "from above"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], c=np.clip(cloud[:, 3:6], 0, 1), s=3, depthshade=False)
        draw_axes(ax, np.eye(4), 0.1, "base")
        draw_axes(ax, tcp, 0.05, "tcp")
        ax.set(xlim=(-0.1, 0.7), ylim=(-0.4, 0.4), zlim=(-0.05, 0.5), xlabel="x", ylabel="y", zlabel="z", title=title)
        ax.set_box_aspect((0.8, 0.8, 0.55))
        ax.view_init(elev=elev, azim=azim)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"), suffix=".tmp.png")
    plt.close(fig)


def head_png(path: Path, f: Frames, tcp: np.ndarray) -> None:
    """The head image with the base and tcp frames projected through the calibrated extrinsic."""
    scale = max(1, 640 // f.head_rgb.shape[1])  # the twin's 160x120 enlarged to be seen
    img = cv2.resize(np.ascontiguousarray(f.head_rgb[..., ::-1]), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_NEAREST)
    cam_from_base = np.linalg.inv(f.cam_to_base)
    for T, length in ((np.eye(4), 0.1), (tcp, 0.05)):
        pts = np.vstack([T[:3, 3], T[:3, 3] + length * T[:3, :3].T]) @ cam_from_base[:3, :3].T + cam_from_base[:3, 3]
        if np.any(pts[:, 2] <= 0.01):
            continue  # behind the camera: the extrinsic is far off (the warnings say so)
        uv = ((pts[:, :2] / pts[:, 2:]) @ f.K[:2, :2].T + f.K[:2, 2] + 0.5) * scale - 0.5
        for i, colour in enumerate(((0, 0, 255), (0, 255, 0), (255, 0, 0))):  # x red, y green, z blue (BGR)
            cv2.line(img, tuple(np.round(uv[0]).astype(int)), tuple(np.round(uv[i + 1]).astype(int)), colour, 2)
    write_png(path, img)


def wrist_png(path: Path, hand_rgb: np.ndarray, policy_image: np.ndarray) -> None:
    h = hand_rgb.shape[0]
    small = cv2.resize(policy_image, (h, h), interpolation=cv2.INTER_NEAREST)  # the 84x84 the policy gets, enlarged
    write_png(path, np.hstack([hand_rgb, small])[..., ::-1])


def write_png(path: Path, bgr: np.ndarray) -> None:
    def write(tmp):
        if not cv2.imwrite(tmp, np.ascontiguousarray(bgr)):
            raise OSError(f"cannot write {path}")

    atomic_write(path, write, suffix=".tmp.png")


# ---- where the frames come from -----------------------------------------------------------------------------------
def twin_frames(task: str, seed: int, rig: dict | None) -> Frames:
    """The twin's head (RGB-D, robot segmentation) and wrist images after a seeded reset; with ``rig`` (a loaded
    camera file) its extrinsic and table plane instead of the twin's true ones."""
    import gymnasium as gym  # the twin: imported only for --sim

    import envs  # noqa: F401  (CPU Vulkan driver, fast first frame, registrations)

    env = gym.make(task)
    env.reset(seed=seed)
    u = env.unwrapped
    sensors, params = u._get_obs_sensor_data(), u.get_sensor_params()["head_camera"]
    head = sensors["head_camera"]
    world_to_cam = np.eye(4)
    world_to_cam[:3] = params["extrinsic_cv"][0].cpu().numpy()
    qpos = u.agent.robot.get_qpos()[0].cpu().numpy().astype(float)
    f = Frames(head["rgb"][0].cpu().numpy(), head["depth"][0, ..., 0].cpu().numpy(),
               params["intrinsic_cv"][0].cpu().numpy().astype(float),
               np.linalg.inv(world_to_cam) if rig is None else rig["head"]["cam_to_base"],
               u.base_pose.to_transformation_matrix() if rig is None else rig["table_to_base"],
               sensors["hand_camera"]["rgb"][0].cpu().numpy(), qpos[:6], float(qpos[6]), u.robot_pixels(head))
    env.close()
    return f


def rig_frames(rig: dict, path: Path, can: str) -> Frames:
    """The real rig's cameras and the arm's joint feedback (read only: the motors are not enabled)."""
    from deploy.backends import PiperSDKBackend
    from deploy.cameras import RealSenseRig

    cams = RealSenseRig.from_file(path)
    backend = PiperSDKBackend(can)
    backend.connect()
    try:
        s = backend.state()
        head, depth, hand = cams.frames()
    finally:
        backend.close()
    return Frames(head, depth, cams.K, rig["head"]["cam_to_base"], rig["table_to_base"], hand, s.q, s.finger)


# ---- the command --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cameras", type=Path, help="camera file (deploy/cameras.py); needed on the real rig")
    p.add_argument("--sim", action="store_true", help="the twin's cameras instead of the RealSense ones")
    p.add_argument("--task", default="StackBlocks-v1", help="--sim: the twin's scene (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="--sim: the scene's seed (default: %(default)s)")
    p.add_argument("--can", default="can0", help="real rig: the arm's SocketCAN interface (default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("rig_check"), help="folder for the PNGs (default: %(default)s)")
    p.add_argument("--min-points", type=int, default=MIN_POINTS, help="warn below this (default: %(default)s)")
    p.add_argument("--max-table-deg", type=float, default=MAX_TABLE_DEG, help="warn above (default: %(default)s)")
    p.add_argument("--max-table-mm", type=float, default=MAX_TABLE_MM, help="warn above (default: %(default)s)")
    p.add_argument("--show", action="store_true", help="also show the PNGs (where a display exists)")
    add_debug_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.show or not os.environ.get("DISPLAY"):
        matplotlib.use("Agg")  # headless: files only
    if not args.sim and args.cameras is None:
        raise UserError("the real rig needs --cameras FILE (or --sim for the twin)")
    rig = load_camera_file(args.cameras) if args.cameras else None
    from envs.observation import WORKSPACE

    f = twin_frames(args.task, args.seed, rig) if args.sim else rig_frames(rig, args.cameras, args.can)
    tcp = PiperIK().forward(f.q)  # base frame (the untilted twin's world is its base frame)
    obs = observe(f, tcp)
    figures, warnings = check(f, WORKSPACE, args.min_points, args.max_table_deg, args.max_table_mm)
    args.out.mkdir(parents=True, exist_ok=True)
    cloud_png(args.out / "cloud.png", obs["point_cloud"], tcp)
    head_png(args.out / "head.png", f, tcp)
    wrist_png(args.out / "wrist.png", f.hand_rgb, obs["robot0_eye_in_hand_image"])
    summary = {"source": "twin" if args.sim else "rig", "cameras": str(args.cameras) if args.cameras else None,
               **figures, "warnings": warnings}
    atomic_write(args.out / "check.json", lambda tmp: Path(tmp).write_text(json.dumps(summary, indent=1) + "\n"))
    print(json.dumps(figures))
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {args.out}/cloud.png, head.png, wrist.png, check.json")
    if args.show and os.environ.get("DISPLAY"):
        import matplotlib.pyplot as plt

        for name in ("cloud", "head", "wrist"):
            plt.figure(name)
            plt.imshow(plt.imread(args.out / f"{name}.png"))
            plt.axis("off")
        plt.show()
    return 1 if warnings else 0


if __name__ == "__main__":
    sys.exit(run_main(main))
