"""Camera calibration of the PIPER rig -> the camera file ``rig.json`` that deploy/cameras.py loads.

    python deploy/calibrate.py --camera head --sim --out rig.json                  # the twin (renders a board)
    python deploy/calibrate.py --camera head --can can0 --head-serial S1 --hand-serial S2 --teach 12 --out rig.json
    python deploy/calibrate.py --camera hand --can can0 --poses poses.json --out rig.json --update
    python deploy/calibrate.py --print-board board.png                             # the board to print (300 dpi)

``--camera head`` (eye-to-hand): a ChArUco board rigidly held by the gripper, seen by the fixed head camera from
N arm poses; solves ``cam_to_base`` (head OpenCV camera frame -> robot base frame) and, as a by-product, where the
board sits on the gripper. ``--camera hand`` (eye-in-hand): the board lying flat on the table, seen by the wrist
camera from N arm poses; solves ``cam_to_flange`` (wrist OpenCV camera frame -> the J6 flange, URDF ``link6``) and
where the board lies in the base frame, which gives the table plane (``table_to_base``). Run ``head`` first: it
creates the file; ``hand`` adds to it (``--update``).

Each view pairs the arm's *measured* joints (the follower's feedback, through the URDF's FK: robots/piper) with one
board detection (``cv2.aruco.CharucoDetector``, then PnP). OpenCV's closed-form solvers
(``cv2.calibrateRobotWorldHandEye`` for the head, ``cv2.calibrateHandEye`` for the wrist) start a least-squares
refinement of both unknown transforms over every detected corner's reprojection. The residuals printed, per view
and in all (RMS):

- ``px``: detected corners vs the corners projected through the calibration chain (FK, both solved transforms);
- ``mm``: the board's corners as that chain places them vs as the view's own PnP places them (camera frame);
- ``deg``: the board's orientation by the chain vs by the view's PnP.

A result above ``--max-px`` / ``--max-mm`` / ``--max-deg`` is refused: exit code 1, one line naming the worst
residual and view, nothing written. An existing camera file is never overwritten silently: ``--update`` (keep
what this run does not calibrate) or ``--overwrite`` (replace it) are needed, and the file is written atomically.

Frames: every ``T_a_b`` (4, 4) maps coordinates in frame b to frame a ("b -> a"). base = the robot base frame
(piper_sdk's, z up, the table top at z = 0 on the untilted rig); flange = URDF ``link6``; tcp = URDF ``tcp``;
camera frames are OpenCV's (x right, y down, z forward); board = the ChArUco board's frame (origin at its first
chessboard corner, x along its squares_x, y along squares_y, z into the board: the printed face looks along -z).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402  (after the path)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from deploy.cameras import load_camera_file  # noqa: E402
from e3flow.errors import UserError, add_debug_argument, run_main  # noqa: E402
from e3flow.files import atomic_write  # noqa: E402
from robots.piper import READY_QPOS  # noqa: E402
from robots.piper.kinematics import PiperFK  # noqa: E402

#: SAPIEN camera frame (x forward, y left, z up: the URDF's camera_link) -> OpenCV camera frame, as a rotation whose
#: columns are OpenCV's axes written in SAPIEN's: x_cv = -y, y_cv = -z, z_cv = x
SAPIEN_FROM_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: defaults of the refusal thresholds (RMS over every corner of every view)
MAX_PX, MAX_MM, MAX_DEG = 2.0, 5.0, 1.0
MIN_CORNERS = 8  # a view with fewer detected ChArUco corners is dropped (PnP on a few corners is too loose)
MIN_VIEWS = 6


# ---- the board --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares_x x squares_y chessboard squares of ``square`` m with ArUco markers of ``marker``
    m from ``dictionary`` (an OpenCV predefined name). The default fits an A4 sheet (200 x 280 mm)."""

    squares_x: int = 5
    squares_y: int = 7
    square: float = 0.04
    marker: float = 0.03
    dictionary: str = "DICT_4X4_50"

    @classmethod
    def parse(cls, text: str) -> "BoardSpec":
        """'5x7:0.04:0.03:DICT_4X4_50' (squares, square m, marker m, dictionary) -> BoardSpec."""
        try:
            squares, square, marker, dictionary = text.split(":")
            sx, sy = (int(s) for s in squares.lower().split("x"))
            spec = cls(sx, sy, float(square), float(marker), dictionary)
        except ValueError:
            raise ValueError(f"--board {text!r}: expected SXxSY:SQUARE_M:MARKER_M:DICT, e.g. 5x7:0.04:0.03:DICT_4X4_50")
        if not hasattr(cv2.aruco, spec.dictionary):
            raise ValueError(f"--board {text!r}: {spec.dictionary!r} is no OpenCV ArUco dictionary")
        if not 0 < spec.marker < spec.square or min(sx, sy) < 3:
            raise ValueError(f"--board {text!r}: needs at least 3x3 squares and 0 < marker < square")
        return spec

    def __str__(self) -> str:
        return f"{self.squares_x}x{self.squares_y}:{self.square}:{self.marker}:{self.dictionary}"

    @property
    def size(self) -> tuple[float, float]:
        """(width along board x, height along board y) in m."""
        return self.squares_x * self.square, self.squares_y * self.square

    def cv(self):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)

    def corners(self) -> np.ndarray:
        """(n, 3) the inner chessboard corners in the board frame, indexed by ChArUco corner id."""
        return np.asarray(self.cv().getChessboardCorners(), float).reshape(-1, 3)

    def image(self, px_per_m: float, margin: float = 0.0) -> np.ndarray:
        """(H, W) uint8 image of the board with a white ``margin`` (m) all round, ``px_per_m`` pixels per metre."""
        w, h = self.size
        size = (round((w + 2 * margin) * px_per_m), round((h + 2 * margin) * px_per_m))
        return self.cv().generateImage(size, marginSize=round(margin * px_per_m), borderBits=1)


# ---- geometry helpers -------------------------------------------------------------------------------------------
def transform(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3)
    return T


def from_vector(x) -> np.ndarray:
    """(6,) rotation vector + translation -> (4, 4)."""
    return transform(cv2.Rodrigues(np.asarray(x[:3], float))[0], x[3:])


def to_vector(T) -> np.ndarray:
    return np.concatenate([cv2.Rodrigues(np.asarray(T[:3, :3], float))[0].ravel(), T[:3, 3]])


def rotation_deg(R) -> float:
    """Angle (deg) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_error(T_est, T_true) -> tuple[float, float]:
    """(position mm, rotation deg) between two poses of the same frame."""
    return (float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000),
            rotation_deg(T_est[:3, :3].T @ T_true[:3, :3]))


def urdf_wrist_camera(fk: PiperFK) -> np.ndarray:
    """T_flange_cam of the URDF's wrist camera (camera_link turned to OpenCV's axes): the fixed mount value the
    twin renders with."""
    T = np.linalg.inv(fk.pose("link6", READY_QPOS)) @ fk.pose("camera_link", READY_QPOS)
    T[:3, :3] = T[:3, :3] @ SAPIEN_FROM_CV
    return T


# ---- detection --------------------------------------------------------------------------------------------------
@dataclass
class Detection:
    ids: np.ndarray  # (n,) ChArUco corner ids
    pixels: np.ndarray  # (n, 2) detected corners, px
    T_cam_board: np.ndarray  # (4, 4) board -> camera, this view's own PnP
    pnp_px: float  # RMS reprojection of that PnP


def detect_board(board: BoardSpec, rgb: np.ndarray, K: np.ndarray, dist=None,
                 min_corners: int = MIN_CORNERS) -> Detection | None:
    """One image (H, W, 3) uint8 RGB -> the board's corners and pose in the camera, or None when fewer than
    ``min_corners`` corners are found (or they are too close to a line for a pose)."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    cv_board = board.cv()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cv_board).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    obj, img = cv_board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(0), tol=board.square * 0.5) < 2:
        return None  # collinear corners: the pose about that line is undetermined
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    return Detection(ids.reshape(-1).astype(int), img, transform(cv2.Rodrigues(rvec)[0], tvec),
                     float(np.sqrt(np.mean(np.sum((proj - img) ** 2, 1)))))


# ---- solving ----------------------------------------------------------------------------------------------------
@dataclass
class Residuals:
    px: float  # RMS over every corner of every view
    mm: float
    deg: float  # RMS over views
    per_view: list  # [(px, mm, deg)] per view


@dataclass
class Solution:
    """camera mode "head": X = T_base_cam (cam_to_base), Y = T_gripper_board (board on the tcp).
    camera mode "hand": X = T_flange_cam (cam_to_flange), Y = T_base_board (the board on the table)."""

    camera: str
    X: np.ndarray
    Y: np.ndarray
    residuals: Residuals
    views: int


def chain(camera: str, X: np.ndarray, Y: np.ndarray, T_base_link: np.ndarray) -> np.ndarray:
    """T_cam_board of one view predicted by the calibration: head: inv(X) T_base_tcp Y; hand: inv(T_base_flange X) Y."""
    if camera == "head":
        return np.linalg.inv(X) @ T_base_link @ Y
    return np.linalg.inv(T_base_link @ X) @ Y


def initial_guess(camera: str, links: list, dets: list) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's closed-form hand-eye solutions (X, Y) of :class:`Solution`."""
    if camera == "head":
        # Eye-to-hand as OpenCV's robot-world problem ``cTw = cTg gTb bTw``, with the board in the role of its
        # camera (rigid on the gripper) and the head camera in the role of its world (rigid on the base):
        # its world2cam is our T_board_cam, its base2gripper our T_tcp_base.
        w2c = [np.linalg.inv(d.T_cam_board) for d in dets]
        b2g = [np.linalg.inv(T) for T in links]
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in w2c], [T[:3, 3] for T in w2c], [T[:3, :3] for T in b2g], [T[:3, 3] for T in b2g])
        T_cam_base = transform(R_b2w, t_b2w)  # its base2world: base -> head camera
        T_board_tcp = transform(R_g2c, t_g2c)  # its gripper2cam: tcp -> board
        return np.linalg.inv(T_cam_base), np.linalg.inv(T_board_tcp)
    R, t = cv2.calibrateHandEye([T[:3, :3] for T in links], [T[:3, 3] for T in links],
                                [d.T_cam_board[:3, :3] for d in dets], [d.T_cam_board[:3, 3] for d in dets],
                                method=cv2.CALIB_HAND_EYE_PARK)
    X = transform(R, t)  # cam2gripper: wrist camera -> flange
    Y = np.mean([links[i] @ X @ d.T_cam_board for i, d in enumerate(dets)], axis=0)  # board -> base, averaged
    U, _, Vt = np.linalg.svd(Y[:3, :3])
    Y[:3, :3] = U @ Vt
    return X, Y


def residuals(camera, X, Y, links, dets, board: BoardSpec, K, dist) -> Residuals:
    P = board.corners()
    per_view, sq_px, sq_mm, n = [], 0.0, 0.0, 0
    for T_link, d in zip(links, dets):
        T = chain(camera, X, Y, T_link)
        p = P[d.ids]
        proj = cv2.projectPoints(p, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)[0].reshape(-1, 2)
        e_px = np.sum((proj - d.pixels) ** 2, 1)
        pred = p @ T[:3, :3].T + T[:3, 3]
        meas = p @ d.T_cam_board[:3, :3].T + d.T_cam_board[:3, 3]
        e_mm = np.sum(((pred - meas) * 1000) ** 2, 1)
        per_view.append((float(np.sqrt(e_px.mean())), float(np.sqrt(e_mm.mean())),
                         rotation_deg(T[:3, :3].T @ d.T_cam_board[:3, :3])))
        sq_px, sq_mm, n = sq_px + e_px.sum(), sq_mm + e_mm.sum(), n + len(p)
    return Residuals(float(np.sqrt(sq_px / n)), float(np.sqrt(sq_mm / n)),
                     float(np.sqrt(np.mean([v[2] ** 2 for v in per_view]))), per_view)


def solve(camera: str, links: list, dets: list, board: BoardSpec, K, dist=None) -> Solution:
    """Views (T_base_link (4, 4): the tcp for "head", the flange for "hand"; their detections) -> Solution.

    The closed-form start, then both transforms refined together over every corner's reprojection error
    (Levenberg-Marquardt): the closed-form solvers weigh each view's PnP pose alike, however far or oblique
    the board, where the corners carry the real measurement."""
    if len(dets) < MIN_VIEWS:
        raise UserError(f"only {len(dets)} views with the board detected; calibration needs at least {MIN_VIEWS}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    X0, Y0 = initial_guess(camera, links, dets)
    P = board.corners()

    def f(x):
        X, Y = from_vector(x[:6]), from_vector(x[6:])
        out = []
        for T_link, d in zip(links, dets):
            T = chain(camera, X, Y, T_link)
            proj = cv2.projectPoints(P[d.ids], cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)[0].reshape(-1, 2)
            out.append((proj - d.pixels).ravel())
        return np.concatenate(out)

    x = least_squares(f, np.concatenate([to_vector(X0), to_vector(Y0)]), method="lm").x
    X, Y = from_vector(x[:6]), from_vector(x[6:])
    return Solution(camera, X, Y, residuals(camera, X, Y, links, dets, board, K, dist), len(dets))


def table_from_board(T_base_board: np.ndarray, thickness: float = 0.0) -> np.ndarray:
    """The table frame (4, 4, table -> base: z up out of the table, top at z = 0, x-y turned as little as possible
    from the base's) from the pose of a board lying on it, printed face up, ``thickness`` m thick."""
    n = -T_base_board[:3, 2]  # the printed face looks along the board's -z: up
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, n), float(z @ n)
    if c <= 0:
        raise UserError(f"the board's face points {n.round(3).tolist()} in the base frame: it does not lie face up")
    V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + V + V @ V / (1 + c)  # the shortest rotation taking base z to the table's normal
    top = T_base_board[:3, 3] - thickness * n
    return transform(R, (top @ n) * n)  # origin: the base origin's foot on the table plane


# ---- the refusal --------------------------------------------------------------------------------------------------
def check(sol: Solution, max_px: float, max_mm: float, max_deg: float) -> str | None:
    """None when every RMS residual is within its threshold, else the one-line reason."""
    r = sol.residuals
    for i, (name, unit, value, limit) in enumerate((("reprojection", "px", r.px, max_px),
                                                    ("corner position", "mm", r.mm, max_mm),
                                                    ("board rotation", "deg", r.deg, max_deg))):
        if value > limit:
            k = int(np.argmax([v[i] for v in r.per_view]))
            px, mm, deg = r.per_view[k]
            return (f"refused: {sol.camera} camera {name} residual {value:.2f} {unit} RMS is above {limit} {unit} "
                    f"(worst view {k}: {px:.2f} px, {mm:.2f} mm, {deg:.2f} deg); nothing written")
    return None


def report(sol: Solution, truth: np.ndarray | None = None, urdf: np.ndarray | None = None) -> list[str]:
    r = sol.residuals
    name = "cam_to_base" if sol.camera == "head" else "cam_to_flange"
    lines = [f"{sol.camera} camera: {sol.views} views; residuals RMS {r.px:.3f} px, {r.mm:.2f} mm, {r.deg:.3f} deg"]
    lines += [f"  view {k:2d}: {px:.3f} px  {mm:.2f} mm  {deg:.3f} deg" for k, (px, mm, deg) in enumerate(r.per_view)]
    lines.append(f"  {name} position {np.round(sol.X[:3, 3] * 1000, 2).tolist()} mm")
    if truth is not None:
        mm, deg = pose_error(sol.X, truth)
        lines.append(f"  vs the twin's true camera: {mm:.2f} mm, {deg:.3f} deg")
    if urdf is not None:
        mm, deg = pose_error(sol.X, urdf)
        lines.append(f"  vs the URDF's wrist camera mount: {mm:.2f} mm, {deg:.3f} deg")
    return lines


# ---- where the views come from ------------------------------------------------------------------------------------
@dataclass
class View:
    q: np.ndarray  # (6,) measured joints, rad
    rgb: np.ndarray  # (H, W, 3) uint8 of the camera being calibrated


#: arm poses (rad) the twin's views perturb: the tool pointing at the head camera (board facing it), and the tool
#: above the table (the wrist camera looking down at the board); both found with PiperIK from the ready pose
HEAD_SHOW_QPOS = np.array([0.0, 0.9733, -0.241, 0.0, -0.7939, 0.0])
HAND_LOOK_QPOS = np.array([0.0, 0.7238, -0.9227, 0.0, 1.1588, 0.0])


class TwinViews:
    """The twin's cameras seeing a rendered board: the head camera at 640x480 (the D435's colour stream, the twin's
    intrinsics scaled 4x), the wrist camera at 480x480 on its URDF mount; the board a textured quad, on the tcp at
    ``board_on_tcp`` (head) or on the table at ``board_on_table`` (hand). The task's objects are moved away."""

    def __init__(self, board: BoardSpec, camera: str, task: str = "StackBlocks-v1"):
        import gymnasium as gym  # the twin: imported only in --sim (it loads the simulator)
        import sapien

        import envs  # noqa: F401  (CPU Vulkan driver, fast first frame, registrations)
        from envs.twin import HEAD_K
        from mani_skill.utils.structs.pose import Pose

        self.sapien, self.board, self.camera = sapien, board, camera
        K = HEAD_K.copy()
        K[:2] *= 4
        self.env = gym.make(task, sensor_configs={"head_camera": {"width": 640, "height": 480, "intrinsic": K},
                                                  "hand_camera": {"width": 480, "height": 480}})
        self.env.reset(seed=0)
        u = self.u = self.env.unwrapped
        for name, actor in u.scene.actors.items():
            if name != "table":
                actor.set_pose(Pose.create(sapien.Pose([0.0, 0.0, -10.0])))
        self.sensor = u._sensors["head_camera" if camera == "head" else "hand_camera"]
        params = self.sensor.get_params()
        self.K = params["intrinsic_cv"][0].numpy().astype(float)
        self.fk = PiperFK()
        w, h = board.size
        R = np.diag([1.0, -1.0, -1.0])  # board x, y, z = tcp x, -y, -z: the printed face looks along the tool
        self.board_on_tcp = transform(R, [0.0, 0.0, 0.02] - R @ [w / 2, h / 2, 0.0])
        R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # face up, long side along base x
        self.board_on_table = transform(R, [0.33, 0.0, 0.0005] - R @ [w / 2, h / 2, 0.0])
        self.entity = self._board_entity()
        u.scene.sub_scenes[0].add_entity(self.entity)

    def _board_entity(self):
        """A two-sided quad with the board image as its texture, in the board frame (z = 0), with a white margin."""
        sapien, (w, h), m = self.sapien, self.board.size, self.board.square / 2
        img = self.board.image(2000.0, margin=m)
        tex = sapien.render.RenderTexture2D(np.dstack([img, img, img, np.full_like(img, 255)]), "R8G8B8A8Unorm")
        mat = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.9)
        mat.base_color_texture = tex
        v = np.array([[-m, -m, 0], [w + m, -m, 0], [w + m, h + m, 0], [-m, h + m, 0]], np.float32)
        uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # texture row 0 (the image's top) at v = 0
        tri = np.array([[0, 2, 1], [0, 3, 2]], np.uint32)
        body = sapien.render.RenderBodyComponent()
        for t, nz in ((tri, -1.0), (tri[:, ::-1].copy(), 1.0)):
            normals = np.tile([[0.0, 0.0, nz]], (4, 1)).astype(np.float32)
            body.attach(sapien.render.RenderShapeTriangleMesh(v, t, normals, uv, mat))
        entity = sapien.Entity()
        entity.add_component(body)
        return entity

    def truth(self) -> np.ndarray:
        """The camera's true pose: head T_base_cam (the untilted twin's world is the base frame), hand
        T_flange_cam (the twin's mounted camera read at the ready pose)."""
        q = np.concatenate([READY_QPOS, [0.035, 0.035]])
        self.u.agent.robot.set_qpos(torch.tensor(q, dtype=torch.float32)[None])
        self.u.scene.update_render()
        E = np.eye(4)
        E[:3] = self.sensor.get_params()["extrinsic_cv"][0].numpy()
        T_base_cam = np.linalg.inv(E)
        return T_base_cam if self.camera == "head" else np.linalg.inv(self.fk.pose("link6", READY_QPOS)) @ T_base_cam

    def render(self, q) -> np.ndarray:
        """Set the arm to joints q (6,), the board with it (head) or on the table (hand); the camera's RGB."""

        self.u.agent.robot.set_qpos(torch.tensor(np.concatenate([q, [0.0, 0.0]]), dtype=torch.float32)[None])
        T = self.fk.pose("tcp", q) @ self.board_on_tcp if self.camera == "head" else self.board_on_table
        self.entity.set_pose(self.sapien.Pose(T.astype(np.float32)))
        self.u.scene.update_render()
        self.sensor.capture()
        return self.sensor.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"][0].numpy()

    def poses(self, n: int, seed: int = 0) -> list[np.ndarray]:
        """n joint vectors around the camera's base pose whose board corners all project into the image (head) or
        whose wrist camera sees most of the board (hand), with varied rotations for the hand-eye problem."""
        rng = np.random.default_rng(seed)
        base = HEAD_SHOW_QPOS if self.camera == "head" else HAND_LOOK_QPOS
        spread = np.array([0.35, 0.2, 0.2, 0.5, 0.3, 0.6]) if self.camera == "head" else \
            np.array([0.25, 0.12, 0.12, 0.4, 0.25, 0.6])
        H, W = (480, 640) if self.camera == "head" else (480, 480)
        out, P = [], self.board.corners()
        T_true = self.truth()
        for _ in range(2000):
            q = np.clip(base + rng.uniform(-1, 1, 6) * spread, *self.fk.chains["tcp"].get_joint_limits())
            if self.camera == "head":
                T_cam_board = np.linalg.inv(T_true) @ self.fk.pose("tcp", q) @ self.board_on_tcp
            else:
                T_cam_board = np.linalg.inv(self.fk.pose("link6", q) @ T_true) @ self.board_on_table
            p = P @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
            if np.any(p[:, 2] < 0.1):
                continue
            uv = p[:, :2] / p[:, 2:] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
            # the wrist camera's lower third shows the gripper (the twin's mount): count corners above it
            inside = np.all((uv > 20) & (uv < [W - 20, H - 20 if self.camera == "head" else 0.6 * H]), axis=1).mean()
            facing = -T_cam_board[:3, 2] @ -(T_cam_board[:3, 3] / np.linalg.norm(T_cam_board[:3, 3]))
            if inside >= (1.0 if self.camera == "head" else 0.5) and facing > np.cos(np.radians(60)):
                out.append(q)
                if len(out) == n:
                    return out
        raise RuntimeError(f"found only {len(out)} of {n} poses that show the board to the {self.camera} camera")

    def views(self, n: int, seed: int = 0) -> list[View]:
        """n views from :meth:`poses` in which the board is detected (up to 3n rendered)."""
        out = []
        for q in self.poses(3 * n, seed):
            rgb = self.render(q)
            if detect_board(self.board, rgb, self.K) is not None:
                out.append(View(q, rgb))
                if len(out) == n:
                    break
        return out

    def close(self) -> None:
        self.env.close()


def save_views(folder: Path, camera: str, views: list[View], K: np.ndarray, dist: np.ndarray) -> None:
    """Each view as ``view_NNN.npz`` (camera, q, rgb, K, dist): a capture can be solved again offline (--views)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        atomic_write(folder / f"view_{k:03d}.npz", lambda f, v=v: np.savez(f, camera=camera, q=v.q, rgb=v.rgb, K=K,
                                                                            dist=dist), suffix=".tmp.npz")


def load_views(folder: Path, camera: str) -> tuple[list[View], np.ndarray, np.ndarray]:
    """The views :func:`save_views` wrote -> (views, K (3, 3), dist (5,)); ValueError naming a bad file or key."""
    files = sorted(Path(folder).glob("view_*.npz"))
    if not files:
        raise FileNotFoundError(f"--views {folder}: no view_*.npz files there")
    views, K, dist = [], None, None
    for f in files:
        with np.load(f) as z:
            missing = {"camera", "q", "rgb", "K", "dist"} - set(z.files)
            if missing:
                raise ValueError(f"{f}: missing key(s) {sorted(missing)}")
            if str(z["camera"]) != camera:
                raise ValueError(f"{f}: a view of the {z['camera']} camera, not the {camera} camera")
            q, rgb = np.asarray(z["q"], float), np.asarray(z["rgb"])
            if q.shape != (6,) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise ValueError(f"{f}: q must be (6,) and rgb (H, W, 3) uint8, got {q.shape} and {rgb.shape} {rgb.dtype}")
            views.append(View(q, rgb))
            K, dist = np.asarray(z["K"], float), np.asarray(z["dist"], float)
    return views, K, dist


# ---- the real rig -------------------------------------------------------------------------------------------------
def move_to(backend, q_target, timeout: float = 20.0) -> None:
    """Drive the arm to joints q_target (6,) through the deploy layer's smoother and safety layer (200 Hz ticks),
    then let it settle; SafetyError / TimeoutError stop it where it is."""
    from deploy.safety import SafetyLayer  # only the real arm moves through it here
    from robots.piper.smoothing import TICK, Smoother

    s = backend.state()
    safety, smoother, t_next = SafetyLayer.for_piper(), Smoother(s.q), time.time()
    deadline = t_next + timeout
    while True:
        s = backend.state()
        safety.observed(s.t, s.q)
        q = safety.check(smoother.tick(q_target), time.time(), watchdog=False)
        backend.command(q, s.finger)
        if smoother.at_rest(q_target, 1e-4) and np.abs(s.q - q_target).max() < 0.01:
            break
        if time.time() > deadline:
            backend.emergency_stop()
            raise TimeoutError(f"the arm did not reach pose {np.round(q_target, 3).tolist()} within {timeout} s")
        t_next += TICK
        time.sleep(max(0.0, t_next - time.time()))
    time.sleep(0.5)  # let the arm and the board stop swinging before the frame


def rig_views(args, camera: str) -> tuple[list[View], np.ndarray, np.ndarray]:
    """Views from the RealSense cameras and the arm's joint feedback: in teach mode (the user moves the arm by hand,
    Enter takes a view) or through the joint poses of ``--poses``."""
    from deploy.backends import PiperSDKBackend
    from deploy.cameras import RealSenseRig

    if args.poses is None and args.teach is None:
        raise UserError("the real rig needs --teach N (move the arm by hand) or --poses FILE (joint poses to visit)")
    poses = None
    if args.poses is not None:
        poses = np.asarray(json.loads(Path(args.poses).read_text()), float)
        if poses.ndim != 2 or poses.shape[1] != 6:
            raise ValueError(f"--poses {args.poses}: expected a JSON list of 6-joint lists (rad), got shape {poses.shape}")
    if args.out.exists() and not (args.head_serial and args.hand_serial):  # --update: the file's serials
        known = json.loads(args.out.read_text())
        args.head_serial = args.head_serial or known.get("head", {}).get("serial")
        args.hand_serial = args.hand_serial or known.get("hand", {}).get("serial")
    if not (args.head_serial and args.hand_serial):
        raise UserError("the real rig needs --head-serial and --hand-serial (RealSense serial numbers: rs-enumerate-devices)")
    rig = RealSenseRig({"head": {"serial": args.head_serial}, "hand": {"serial": args.hand_serial}})
    K, dist = (rig.K, rig.dist) if camera == "head" else (rig.K_hand, rig.dist_hand)
    backend = PiperSDKBackend(args.can)
    backend.connect()
    views = []
    try:
        if poses is not None:
            confirm(args)
            backend.enable()
        for k in range(len(poses) if poses is not None else args.teach):
            if poses is not None:
                move_to(backend, poses[k])
            elif input(f"view {k + 1}/{args.teach}: move the arm, let go, Enter (or 'q' to stop): ").strip() == "q":
                break
            before = backend.state().q
            head, _, hand = rig.frames()
            after = backend.state().q
            if np.abs(after - before).max() > 2e-3:
                print(f"view {k + 1}: the arm moved during the frame, skipped", file=sys.stderr)
                continue
            views.append(View((before + after) / 2, head if camera == "head" else hand))
    finally:
        backend.close()  # teach mode: the arm keeps its own power; a pose run ends where it is, motors on
    return views, K, dist


def confirm(args) -> None:
    if args.yes:
        return
    if not sys.stdin.isatty():
        raise UserError("refusing to move the real arm without confirmation: run in a terminal or pass --yes")
    if input(f"This moves the real PIPER on {args.can} through {args.poses}. Keep clear, a hand on the e-stop. "
             "Type 'yes': ").strip().lower() != "yes":
        raise UserError("not confirmed: the arm was not moved")


# ---- the camera file ----------------------------------------------------------------------------------------------
def write_rig(path: Path, sol: Solution, args, meta: dict) -> dict:
    """Put the solution into the camera file at ``path`` (atomically, checked by deploy/cameras.py's loader first);
    an existing file needs --update (keep the rest) or --overwrite (start afresh)."""
    cfg = {}
    if path.exists():
        if not (args.update or args.overwrite):
            raise UserError(f"{path} exists: pass --update (replace only the {sol.camera} camera's calibration) or "
                            "--overwrite (a new file)")
        if args.update:
            cfg = json.loads(path.read_text())
    if sol.camera == "hand" and "head" not in cfg:
        raise UserError(f"{path} has no head camera: calibrate it first (--camera head), then the hand with --update")
    for key, serial in (("head", args.head_serial), ("hand", args.hand_serial)):
        cfg.setdefault(key, {})
        if serial or "serial" not in cfg[key]:
            cfg[key]["serial"] = serial or f"twin-{key}"
    if sol.camera == "head":
        cfg["head"]["cam_to_base"] = np.round(sol.X, 7).tolist()
    else:
        cfg["hand"]["cam_to_flange"] = np.round(sol.X, 7).tolist()
        cfg["table_to_base"] = np.round(table_from_board(sol.Y, args.board_thickness), 7).tolist()
    for key, value in (("width", 640), ("height", 480), ("fps", 30)):
        cfg.setdefault(key, value)
    cfg.setdefault("calibration", {})[sol.camera] = meta

    def write(tmp):
        Path(tmp).write_text(json.dumps(cfg, indent=1) + "\n")
        load_camera_file(tmp)  # the file deploy/run_piper.py will read must load

    atomic_write(path, write, suffix=".tmp.json")
    return cfg


# ---- the command --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera", choices=("head", "hand"), help="head: board on the gripper; hand: board on the table")
    p.add_argument("--out", type=Path, default=Path("rig.json"), help="camera file to write (default: %(default)s)")
    p.add_argument("--update", action="store_true", help="keep what this run does not calibrate of an existing --out")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="the twin's cameras and a rendered board")
    src.add_argument("--views", type=Path, help="solve views saved earlier with --save-views (no hardware)")
    src.add_argument("--can", help="SocketCAN interface of the arm: the real rig")
    p.add_argument("--teach", type=int, metavar="N", help="real rig: N views, the arm moved by hand in teach mode")
    p.add_argument("--poses", type=Path, help="real rig: JSON list of joint poses (rad) the arm is driven through")
    p.add_argument("--yes", action="store_true", help="drive the real arm through --poses without asking")
    p.add_argument("--n-views", type=int, default=12, help="--sim: views to render (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="--sim: seed of the arm poses (default: %(default)s)")
    p.add_argument("--save-views", type=Path, help="also save every view (joints, image, intrinsics) in this folder")
    p.add_argument("--head-serial", help="RealSense serial of the head camera")
    p.add_argument("--hand-serial", help="RealSense serial of the wrist camera")
    p.add_argument("--board", type=BoardSpec.parse, default=BoardSpec(),
                   help="ChArUco board SXxSY:SQUARE_M:MARKER_M:DICT (default: %(default)s, A4)")
    p.add_argument("--board-thickness", type=float, default=0.0, help="hand: m between the board's face and the table")
    p.add_argument("--max-px", type=float, default=MAX_PX, help="refuse above this RMS reprojection (default: %(default)s)")
    p.add_argument("--max-mm", type=float, default=MAX_MM, help="refuse above this RMS corner position (default: %(default)s)")
    p.add_argument("--max-deg", type=float, default=MAX_DEG, help="refuse above this RMS board rotation (default: %(default)s)")
    p.add_argument("--print-board", type=Path, metavar="PNG", help="write the board image to print, and exit")
    p.add_argument("--dpi", type=float, default=300.0, help="--print-board resolution (default: %(default)s)")
    add_debug_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.print_board:
        img = args.board.image(args.dpi / 0.0254, margin=0.005)

        def write(tmp):
            if not cv2.imwrite(tmp, img):
                raise OSError(f"cannot write {args.print_board}")

        atomic_write(args.print_board, write, suffix=".tmp.png")
        w, h = args.board.size
        print(f"wrote {args.print_board}: print it at {args.dpi:.0f} dpi, no scaling; the squares must measure "
              f"{args.board.square * 1000:.1f} mm (the board {w * 1000:.0f} x {h * 1000:.0f} mm)")
        return 0
    if args.camera is None:
        raise UserError("--camera head or --camera hand is needed (or --print-board)")
    if not (args.sim or args.views or args.can):
        raise UserError("say where the views come from: --sim, --views DIR or --can CAN (the real rig)")
    if args.out.exists() and not (args.update or args.overwrite):  # before any capture: nothing to lose
        raise UserError(f"{args.out} exists: pass --update (replace only the {args.camera} camera's calibration) or "
                        "--overwrite (a new file)")
    truth = None
    if args.sim:
        twin = TwinViews(args.board, args.camera)
        views, K, dist, truth = twin.views(args.n_views, args.seed), twin.K, np.zeros(5), twin.truth()
        twin.close()
    elif args.views:
        views, K, dist = load_views(args.views, args.camera)
    else:
        views, K, dist = rig_views(args, args.camera)
    if args.save_views:
        save_views(args.save_views, args.camera, views, K, dist)
    fk, link = PiperFK(), "tcp" if args.camera == "head" else "link6"
    links, dets, dropped = [], [], []
    for k, v in enumerate(views):
        d = detect_board(args.board, v.rgb, K, dist)
        if d is None:
            dropped.append(k)
        else:
            links.append(fk.pose(link, v.q))
            dets.append(d)
    if dropped:
        print(f"views without the board ({MIN_CORNERS}+ corners): {dropped}", file=sys.stderr)
    sol = solve(args.camera, links, dets, args.board, K, dist)
    print("\n".join(report(sol, truth, urdf_wrist_camera(fk) if args.camera == "hand" else None)))
    refusal = check(sol, args.max_px, args.max_mm, args.max_deg)
    if refusal:
        print(refusal, file=sys.stderr)
        return 1
    r = sol.residuals
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "source": "twin" if args.sim else
            "views" if args.views else "rig", "views": sol.views, "board": str(args.board),
            "residuals": {"px": r.px, "mm": r.mm, "deg": r.deg},
            "thresholds": {"px": args.max_px, "mm": args.max_mm, "deg": args.max_deg}}
    if args.camera == "head":
        meta["board_on_tcp"] = np.round(sol.Y, 7).tolist()
    if truth is not None:
        meta["error_vs_twin"] = dict(zip(("mm", "deg"), pose_error(sol.X, truth)))
    write_rig(args.out, sol, args, meta)
    print(f"wrote {args.out} ({args.camera} camera)")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
