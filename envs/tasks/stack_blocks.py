"""StackBlocks-v1: two blocks of different colours lie on a blue inclined plane (15-60 deg); success when the
second (green) block rests on the first (red) one, anywhere on the table.
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from envs.twin import PiperTwinEnv

BLOCK = 0.035  # m, edge of each cube (the PIPER opens 70 mm)
SLOPE_HALF = (0.07, 0.09, 0.006)  # m, the blue board
LEDGE = (0.006, 0.02)  # m, half-thickness and height of the stop along the board's lower edge
GRIP = sapien.physx.PhysxMaterial(static_friction=2.0, dynamic_friction=1.5, restitution=0.0)  # holds at 60 deg


def quat_from_matrix(R: np.ndarray) -> list[float]:
    """(3, 3) -> wxyz (SAPIEN order)."""
    from envs.observation import matrix_to_quat_xyzw

    x, y, z, w = matrix_to_quat_xyzw(R)
    return [float(w), float(x), float(y), float(z)]


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@register_env("StackBlocks-v1", max_episode_steps=300)
class StackBlocksEnv(PiperTwinEnv):
    """Randomised per episode: slope angle 15-60 deg (rising away from the robot, so it faces the robot), slope
    position within 10 cm, slope yaw +-15 deg, the order of the blocks along the slope."""

    def _load_objects(self, options):
        b = self.scene.create_actor_builder()
        blue = sapien.render.RenderMaterial(base_color=[0.1, 0.25, 0.8, 1])
        b.add_box_collision(half_size=SLOPE_HALF, material=GRIP)
        b.add_box_visual(half_size=SLOPE_HALF, material=blue)
        # a stop along the lower edge keeps the blocks on the board at steep angles (as a real board's lip would)
        ledge_pose = sapien.Pose([-SLOPE_HALF[0] + LEDGE[0], 0, SLOPE_HALF[2] + LEDGE[1] / 2])
        ledge_half = [LEDGE[0], SLOPE_HALF[1], LEDGE[1] / 2]
        b.add_box_collision(ledge_pose, half_size=ledge_half, material=GRIP)
        b.add_box_visual(ledge_pose, half_size=ledge_half, material=blue)
        b.initial_pose = sapien.Pose([0.3, 0, 0.1])
        self.slope = b.build_kinematic(name="slope")
        self.blocks = []
        for name, colour in (("block_red", [0.85, 0.1, 0.1, 1]), ("block_green", [0.1, 0.7, 0.2, 1])):
            b = self.scene.create_actor_builder()
            b.add_box_collision(half_size=[BLOCK / 2] * 3, material=GRIP, density=600)
            b.add_box_visual(half_size=[BLOCK / 2] * 3, material=sapien.render.RenderMaterial(base_color=colour))
            b.initial_pose = sapien.Pose([0.3, 0.2 * len(self.blocks), 0.3])
            self.blocks.append(b.build(name=name))

    def _initialize_objects(self, options):
        rng = self._episode_rng
        self.slope_angle = math.radians(rng.uniform(15.0, 60.0))
        yaw = math.radians(rng.uniform(-15.0, 15.0))
        centre = np.array([0.33, 0.0]) + rng.uniform(-0.05, 0.05, 2)
        # board frame: z = surface normal, tilted towards the robot (-x); lower edge resting on the table
        R = rot_z(yaw) @ rot_y(-self.slope_angle)
        h = SLOPE_HALF
        lift = h[0] * math.sin(self.slope_angle) + h[2] * math.cos(self.slope_angle)
        self.slope_R, self.slope_p = R, np.array([centre[0], centre[1], lift])
        self.slope.set_pose(Pose.create(self.on_table(self.slope_p.tolist(), quat_from_matrix(R))))
        order = [0, 1] if rng.uniform() < 0.5 else [1, 0]
        for block, side in zip(self.blocks, order):
            along = (side - 0.5) * 0.09  # 9 cm apart across the slope
            spin_deg = rng.uniform(-20, 20)
            # against the stop: the block's half-extent along the slope grows with its spin about the normal
            reach = BLOCK / 2 * (abs(math.cos(math.radians(spin_deg))) + abs(math.sin(math.radians(spin_deg))))
            local = np.array([-h[0] + 2 * LEDGE[0] + reach + 2e-3, along, h[2] + BLOCK / 2 + 1e-3])
            p = self.slope_p + R @ local
            spin = rot_z(yaw) @ rot_y(-self.slope_angle) @ rot_z(math.radians(spin_deg))
            block.set_pose(Pose.create(self.on_table(p.tolist(), quat_from_matrix(spin))))
            block.set_linear_velocity(torch.zeros(1, 3))
            block.set_angular_velocity(torch.zeros(1, 3))

    def block_poses(self) -> list[np.ndarray]:
        """World-frame 4x4 poses of the red (first) and green (second) block."""
        return [b.pose.to_transformation_matrix()[0].cpu().numpy() for b in self.blocks]

    def evaluate(self):
        base_inv = np.linalg.inv(self.base_pose.to_transformation_matrix())
        red, green = (base_inv @ T for T in self.block_poses())  # table frame
        on_table = abs(red[2, 3] - BLOCK / 2) < 0.01
        stacked = np.linalg.norm(green[:2, 3] - red[:2, 3]) < BLOCK * 0.6 and abs(green[2, 3] - red[2, 3] - BLOCK) < 0.012
        released = not bool(self.agent.is_grasping(self.blocks[1])[0])
        still = float(self.blocks[1].linear_velocity[0].norm()) < 0.05
        success = bool(on_table and stacked and released and still)
        return {"success": torch.tensor([success]), "stacked": torch.tensor([bool(stacked)])}
