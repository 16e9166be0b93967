"""Shared base of the PIPER twin tasks: table, head and wrist RealSense cameras, tilt, 10-D pose actions.

Frames: the *world* frame is the robot base frame of the untilted rig (x forward, z up, table top at z = 0).
``tilt_deg`` turns the table, the robot and every object about the world y axis through the robot base (the
paper's zero-shot SE(3) test); cameras stay where they are, so the scene appears rotated. Observations and
actions are in the world frame.

Actions (``action_mode``): ``"pose"`` (default) is the policy's 10-D absolute TCP pose [position, rotation
column 1, column 2, per-finger opening in m], executed like on the real arm: the deploy layer's IK
(robots/piper/kinematics.py, seeded from the current joint target) and its ruckig smoother (robots/piper/smoothing.py, 200 Hz,
the same limits), whose trajectory sets the joint drive targets of every physics step. ``"joint"`` is the
agent's ``pd_joint_pos`` (6 joints + gripper); a caller that smooths itself (the deploy loop's TwinBackend) hands
the 200 Hz trajectory of the coming step to :meth:`PiperTwinEnv.follow_ticks`. The environment steps at 10 Hz
(the policy's rate); physics runs at 100 Hz.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from contract.actions import action_to_matrix
from envs.observation import policy_observation
from robots.piper import FINGER_OPEN, READY_QPOS
from robots.piper.kinematics import PiperIK
from robots.piper.smoothing import TICK, Smoother

#: RealSense D435 colour stream at 640x480 (fx = fy = 606, principal point at the centre), rendered at 1/4 scale
HEAD_SIZE = (160, 120)
HEAD_K = np.array([[151.5, 0.0, 80.0], [0.0, 151.5, 60.0], [0.0, 0.0, 1.0]])
HEAD_EYE, HEAD_TARGET = [0.95, 0.0, 0.6], [0.3, 0.0, 0.0]
CONTROL_FREQ, SIM_FREQ = 10, 100
TICKS_PER_SIM_STEP = round(1 / (SIM_FREQ * TICK))  # the deploy layer's 200 Hz ticks per physics step
LIMIT_TOL = 1e-3  # rad: a joint this close to a limit counts as at it (the IK clamps to the limits exactly)


def tilt_pose(tilt_deg: float) -> sapien.Pose:
    """Rotation about the world y axis through the robot base."""
    half = math.radians(tilt_deg) / 2
    return sapien.Pose(q=[math.cos(half), 0.0, math.sin(half), 0.0])


class PiperTwinEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["piper"]
    SUPPORTED_REWARD_MODES = ["sparse", "none"]
    TABLE_HALF = (0.45, 0.5, 0.02)  # m; the table's top is the plane z = 0 of the table frame
    TABLE_CENTRE = (0.3, 0.0)

    def __init__(self, *args, tilt_deg: float = 0.0, action_mode: str = "pose", **kwargs):
        if action_mode not in ("pose", "joint"):
            raise ValueError(f"action_mode must be 'pose' or 'joint', got {action_mode!r}")
        if kwargs.get("num_envs", 1) != 1:
            raise ValueError("the PIPER twin runs one environment per process (num_envs = 1)")
        self.tilt_deg, self.action_mode = float(tilt_deg), action_mode
        self.base_pose = tilt_pose(self.tilt_deg)
        kwargs.setdefault("obs_mode", "rgb+depth+segmentation")  # segmentation: the robot's pixels leave the cloud
        kwargs.setdefault("sim_backend", "cpu")
        kwargs.setdefault("render_backend", "cpu" if not torch.cuda.is_available() else "gpu")
        kwargs["control_mode"] = "pd_joint_pos"
        self.ik = PiperIK()
        self._joint_target = None
        super().__init__(*args, robot_uids="piper", **kwargs)
        if action_mode == "pose":
            self.single_action_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float32)
            self.action_space = gym.spaces.Box(-np.inf, np.inf, (1, 10), np.float32)

    # ---- configuration -------------------------------------------------------------------------------------
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=SIM_FREQ, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(HEAD_EYE, HEAD_TARGET)
        return [CameraConfig("head_camera", pose, HEAD_SIZE[0], HEAD_SIZE[1], intrinsic=HEAD_K, near=0.05, far=3.0)]

    @property
    def _default_human_render_camera_configs(self):
        return CameraConfig("render_camera", sapien_utils.look_at(HEAD_EYE, HEAD_TARGET), 320, 240, 1.0, 0.05, 3.0)

    def _load_agent(self, options: dict):
        super()._load_agent(options, self.base_pose)

    def _load_scene(self, options: dict):
        b = self.scene.create_actor_builder()
        half = self.TABLE_HALF
        b.add_box_collision(half_size=half)
        b.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(base_color=[0.55, 0.45, 0.35, 1]))
        b.initial_pose = self.on_table([*self.TABLE_CENTRE, -half[2]])
        self.table = b.build_kinematic(name="table")
        self._load_objects(options)

    def _load_objects(self, options: dict):
        """Build the task's objects (subclasses)."""

    def on_table(self, p, q=(1.0, 0.0, 0.0, 0.0)) -> sapien.Pose:
        """A pose given in the (possibly tilted) table frame -> world frame."""
        return self.base_pose * sapien.Pose(p, q)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        qpos = np.concatenate([READY_QPOS, [FINGER_OPEN, FINGER_OPEN]])
        self.agent.robot.set_qpos(torch.tensor(qpos, dtype=torch.float32)[None])
        self.agent.robot.set_qvel(torch.zeros(1, 8))
        self.agent.robot.set_pose(Pose.create(self.base_pose))
        self._joint_target = READY_QPOS.copy()
        self.smoother = Smoother(READY_QPOS)
        self._substep_targets: list[np.ndarray] = []  # arm drive targets of the coming physics steps
        self.ik_failures: list[tuple[int, str]] = []  # (step, message) of every pose the arm could not reach exactly
        self.ik_projected: list[int] = []  # steps whose pose was projected onto the nearest reachable one
        self.ik_projection_errors: list[tuple[float, float]] = []  # their (position m, rotation rad) misses
        self.ik_held: list[int] = []  # steps whose pose was too far off: the arm held its target
        self.ik_at_limit: list[tuple[int, tuple[int, ...]]] = []  # (step, joints) of such poses that end at a limit
        self._initialize_objects(options)

    def _initialize_objects(self, options: dict):
        """Place the task's objects with ``self._episode_rng`` (subclasses)."""

    # ---- actions -------------------------------------------------------------------------------------------
    def pose_to_joint_action(self, action) -> np.ndarray:
        """10-D world-frame TCP pose -> 7-D joint action: the exact IK solution, else the nearest reachable pose's
        within PiperIK.solve_nearest's bound (``ik_projected``), else the last target held (``ik_held``)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (10,):
            raise ValueError(f"pose action must have 10 values, got shape {np.asarray(action).shape}")
        try:
            T_world = action_to_matrix(a).numpy()
        except ValueError as e:  # a non-finite or degenerate pose never reaches the IK and the smoother
            raise ValueError(f"step {int(self._elapsed_steps[0])}: {e}") from None
        T = np.linalg.inv(self.base_pose.to_transformation_matrix()) @ T_world
        # the deploy loop's rule (PiperIK.solve_nearest): exact, else projected onto the nearest pose the solver
        # reaches within 3 cm / 20 deg and the step limit, else hold
        result = self.ik.solve_nearest(T[None], self._joint_target)
        self.last_ik = result
        step, status = int(self._elapsed_steps[0]), result.status[0]
        self._joint_target = result.q[0]  # a held pose's is the previous target
        if status != "exact":
            self.ik_failures.append((step, result.message))
            # a miss with a joint at its limit: the pose needs the joint further (e.g. J6's +-120 deg wrist turn)
            lo, hi = self.ik.limits.numpy().T
            at_limit = np.flatnonzero((self._joint_target <= lo + LIMIT_TOL) | (self._joint_target >= hi - LIMIT_TOL))
            if len(at_limit):
                self.ik_at_limit.append((step, tuple(int(j) for j in at_limit)))
        if status == "projected":
            self.ik_projected.append(step)
            self.ik_projection_errors.append((float(result.pos_err[0]), float(result.rot_err[0])))
        elif status == "held":
            self.ik_held.append(step)
        return np.concatenate([self._joint_target, [a[9]]]).astype(np.float32)

    @property
    def joint_target(self) -> np.ndarray | None:
        """The arm's joint target now (6,), a copy: what the next pose action is solved from (None before reset)."""
        return None if self._joint_target is None else self._joint_target.copy()

    @property
    def ticks_per_step(self) -> int:
        """The deploy layer's 200 Hz ticks in one 10 Hz env step (20)."""
        return self._sim_steps_per_control * TICKS_PER_SIM_STEP

    def follow_ticks(self, q_ticks) -> None:
        """Drive the arm along 200 Hz joint positions (n, 6) during the next step: tick 2i+1 is the target of
        physics step i (the real arm's controller gets every tick; the 100 Hz physics every second one)."""
        q_ticks = np.asarray(q_ticks, dtype=np.float64)
        n = self.ticks_per_step
        if q_ticks.shape != (n, 6):
            raise ValueError(f"follow_ticks needs ({n}, 6) joint positions for one step, got {q_ticks.shape}")
        self._substep_targets = list(q_ticks[TICKS_PER_SIM_STEP - 1 :: TICKS_PER_SIM_STEP])

    def _step_action(self, action):
        if action is not None and self.action_mode == "pose":
            action = self.pose_to_joint_action(common_numpy(action))
            # One pose at a time, the next unknown: aim to come to rest at each target, as the deploy loop does at
            # the end of a chunk (arriving with the targets' pace instead overshoots wherever the poses stop).
            self.follow_ticks([self.smoother.tick(self._joint_target) for _ in range(self.ticks_per_step)])
        elif action is not None:
            self._joint_target = common_numpy(action).reshape(-1)[:6].astype(np.float64)
        return super()._step_action(action)

    def _before_simulation_step(self):
        if self._substep_targets:
            q = torch.as_tensor(self._substep_targets.pop(0), dtype=torch.float32)[None]
            self.agent.controller.controllers["arm"].set_drive_targets(q)

    # ---- observations --------------------------------------------------------------------------------------
    def tcp_matrix(self) -> np.ndarray:
        return self.agent.tcp_pose.to_transformation_matrix()[0].cpu().numpy()

    def get_obs(self, info=None, unflattened: bool = False):
        if self._obs_mode in ("none", "state", "state_dict"):
            return super().get_obs(info, unflattened)
        sensors = self._get_obs_sensor_data()
        params = self.get_sensor_params()["head_camera"]
        head = sensors["head_camera"]
        world_to_cam = np.eye(4)
        world_to_cam[:3] = params["extrinsic_cv"][0].cpu().numpy()
        obs = policy_observation(
            head_rgb=head["rgb"][0].cpu().numpy(), head_depth_mm=head["depth"][0, ..., 0].cpu().numpy(),
            K=params["intrinsic_cv"][0].cpu().numpy(), cam_to_world=np.linalg.inv(world_to_cam),
            hand_rgb=sensors["hand_camera"]["rgb"][0].cpu().numpy(), tcp_pose=self.tcp_matrix(),
            gripper_qpos=self.agent.robot.get_qpos()[0, 6:8].cpu().numpy(),
            drop=self.robot_pixels(head), table_pose=self.base_pose.to_transformation_matrix(),
        )
        return {k: torch.from_numpy(v)[None] for k, v in obs.items()}

    def robot_seg_ids(self) -> np.ndarray:
        """The camera segmentation ids (SAPIEN per-scene ids) of the robot's links."""
        return np.array([link._objs[0].entity.per_scene_id for link in self.agent.robot.links])

    def robot_pixels(self, camera_obs: dict) -> np.ndarray | None:
        """(H, W) bool: a camera's pixels that see the robot, from its segmentation (None without one: an
        ``obs_mode`` without segmentation keeps the robot in the cloud)."""
        if "segmentation" not in camera_obs:
            return None
        return np.isin(camera_obs["segmentation"][0, ..., 0].cpu().numpy(), self.robot_seg_ids())

    def compute_sparse_reward(self, obs, action, info):
        return info["success"].float()


def common_numpy(action) -> np.ndarray:
    return action.detach().cpu().numpy() if torch.is_tensor(action) else np.asarray(action)
