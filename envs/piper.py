"""The AgileX PIPER as a ManiSkill agent (uid ``piper``), built on robots/piper/piper.urdf.

Controllers: ``pd_joint_pos`` (absolute joint targets, the path the deploy layer drives, and the scripted experts'
mode) and ``pd_joint_delta_pos``; the gripper is one dimension, the per-finger opening in metres (0 closed to
0.035 open), the right finger mimicking the left. The wrist RealSense D435 (RGB) rides on ``camera_link``.
"""

from __future__ import annotations

from copy import deepcopy

import numpy as np
import sapien
import torch
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import PDJointPosControllerConfig, PDJointPosMimicControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common

from robots.piper import FINGER_OPEN, FINGER_SQUEEZE, PIPER_DIR, READY_QPOS, ZERO_QPOS

ARM_JOINTS = [f"joint{i}" for i in range(1, 7)]
GRIPPER_JOINTS = ["finger_left_joint", "finger_right_joint"]
#: wrist D435 colour stream, cropped square and resized to the policy's 84x84
WRIST_FOV = np.deg2rad(58.0)


@register_agent()
class Piper(BaseAgent):
    uid = "piper"
    urdf_path = str(PIPER_DIR / "piper.urdf")
    urdf_config = dict(
        _materials=dict(finger=dict(static_friction=2.0, dynamic_friction=2.0, restitution=0.0)),
        link=dict(finger_left=dict(material="finger", patch_radius=0.1, min_patch_radius=0.1),
                  finger_right=dict(material="finger", patch_radius=0.1, min_patch_radius=0.1)),
    )
    keyframes = dict(
        rest=Keyframe(qpos=np.concatenate([READY_QPOS, [FINGER_OPEN, FINGER_OPEN]]), pose=sapien.Pose()),
        zero=Keyframe(qpos=np.concatenate([ZERO_QPOS, [0.0, 0.0]]), pose=sapien.Pose()),
    )
    arm_joint_names = ARM_JOINTS
    gripper_joint_names = GRIPPER_JOINTS
    ee_link_name = "tcp"

    arm_stiffness = 1e3
    arm_damping = 1e2
    arm_force_limit = 100
    gripper_stiffness = 1e3
    gripper_damping = 1e2
    gripper_force_limit = 20

    @property
    def _controller_configs(self):
        arm = PDJointPosControllerConfig(self.arm_joint_names, lower=None, upper=None, stiffness=self.arm_stiffness,
                                         damping=self.arm_damping, force_limit=self.arm_force_limit,
                                         normalize_action=False)
        arm_delta = PDJointPosControllerConfig(self.arm_joint_names, lower=-0.1, upper=0.1,
                                               stiffness=self.arm_stiffness, damping=self.arm_damping,
                                               force_limit=self.arm_force_limit, use_delta=True)
        gripper = PDJointPosMimicControllerConfig(
            self.gripper_joint_names, lower=FINGER_SQUEEZE, upper=FINGER_OPEN,  # below 0 keeps force on thin objects
            stiffness=self.gripper_stiffness, damping=self.gripper_damping, force_limit=self.gripper_force_limit,
            normalize_action=False, mimic={"finger_right_joint": {"joint": "finger_left_joint"}},
        )
        return deepcopy(dict(pd_joint_pos=dict(arm=arm, gripper=gripper),
                             pd_joint_delta_pos=dict(arm=arm_delta, gripper=gripper)))

    @property
    def _sensor_configs(self):
        return [CameraConfig(uid="hand_camera", pose=sapien.Pose(), width=84, height=84, fov=WRIST_FOV,
                             near=0.01, far=2.0, mount=self.robot.links_map["camera_link"])]

    def _after_init(self):
        links = self.robot.links_map
        self.tcp = links[self.ee_link_name]
        self.finger_left, self.finger_right = links["finger_left"], links["finger_right"]

    @property
    def tcp_pose(self):
        return self.tcp.pose

    def is_grasping(self, obj, min_force: float = 0.5, max_angle: float = 85.0) -> torch.Tensor:
        """Both fingers push on ``obj`` (an Actor) with at least min_force, roughly along their closing axes."""
        flags = []
        for link, sign in ((self.finger_left, 1.0), (self.finger_right, -1.0)):
            force = self.scene.get_pairwise_contact_forces(link, obj)  # on the finger: along its opening axis
            opening = sign * link.pose.to_transformation_matrix()[..., :3, 1]
            angle = common.compute_angle_between(opening, force)
            flags.append((torch.linalg.norm(force, dim=-1) >= min_force) & (torch.rad2deg(angle) <= max_angle))
        return flags[0] & flags[1]

    def is_static(self, threshold: float = 0.2) -> torch.Tensor:
        return torch.max(torch.abs(self.robot.get_qvel()[..., :6]), dim=1)[0] <= threshold
