"""StackBlocks-v1.

**Task Description:**
Two blocks of different colours lie on a blue inclined plane (15-60 deg); stack the second (green) block on the
first (red) one, anywhere on the table.

**Randomizations:**
- the slope's angle is drawn from 15-60 deg (or given as the reset option ``slope_deg``); it rises away from the
  robot, so it faces the robot
- the slope's centre is placed within 5 cm (x and y) of (0.33, 0) m, its yaw within +-15 deg
- the order of the blocks along the slope (which of the two sits on the robot's left); both rest against the
  slope's stop, 9 cm apart, each spun within +-20 deg about the slope's normal

**Success Conditions:**
- the red block rests on the table (its centre within 1 cm of half a block above the table)
- the green block's centre is within 0.6 block edges (21 mm) of the red one's horizontally and one block edge
  (within 12 mm) above it
- the green block is released and moves slower than 0.05 m/s
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from contract.rotations import rot_z
from envs.tasks.common import (GRIP, PICK_STAGES, SLOPE_HALF, actor_matrix, against_stop, build_slope, material,
                               pick_stage, place_slope, set_actor, slope_angle, table_height)
from envs.twin import PiperTwinEnv


@register_env("StackBlocks-v1", max_episode_steps=300)
class StackBlocksEnv(PiperTwinEnv):
    """The scene and success check of StackBlocks-v1 (the module's docstring); sizes in m."""

    BLOCK = 0.035  # edge of each cube (the PIPER opens 70 mm)
    #: evaluation diagnostics: the TCP near the green block, grasping it, 2 cm above its start, success
    STAGES = PICK_STAGES + ("placed",)
    SLOPE_HALF = SLOPE_HALF  # the inclined board's half-extents

    def _load_objects(self, options):
        self.slope = build_slope(self.scene, [0.1, 0.25, 0.8, 1])
        self.blocks = []
        for name, colour in (("block_red", [0.85, 0.1, 0.1, 1]), ("block_green", [0.1, 0.7, 0.2, 1])):
            b = self.scene.create_actor_builder()
            b.add_box_collision(half_size=[self.BLOCK / 2] * 3, material=GRIP, density=600)
            b.add_box_visual(half_size=[self.BLOCK / 2] * 3, material=material(colour))
            b.initial_pose = sapien.Pose([0.3, 0.2 * len(self.blocks), 0.3])
            self.blocks.append(b.build(name=name))

    def _initialize_objects(self, options):
        rng = self._episode_rng
        self.slope_angle = slope_angle(rng, options)
        yaw = math.radians(rng.uniform(-15.0, 15.0))
        centre = np.array([0.33, 0.0]) + rng.uniform(-0.05, 0.05, 2)
        self.slope_R, self.slope_p = place_slope(self, self.slope, self.slope_angle, yaw, centre)
        order = [0, 1] if rng.uniform() < 0.5 else [1, 0]
        for block, side in zip(self.blocks, order):
            spin = math.radians(rng.uniform(-20, 20))
            # against the stop: the block's half-extent along the slope grows with its spin about the normal
            reach = self.BLOCK / 2 * (abs(math.cos(spin)) + abs(math.sin(spin)))
            p = against_stop(self.slope_R, self.slope_p, reach, self.BLOCK / 2, (side - 0.5) * 0.09)  # 9 cm apart
            set_actor(self, block, p, self.slope_R @ rot_z(spin))

    def block_poses(self) -> list[np.ndarray]:
        """World-frame 4x4 poses of the red (first) and green (second) block."""
        return [actor_matrix(b) for b in self.blocks]

    def evaluate(self):
        base_inv = np.linalg.inv(self.base_pose.to_transformation_matrix())
        red, green = (base_inv @ T for T in self.block_poses())  # table frame
        edge = self.BLOCK
        on_table = abs(red[2, 3] - edge / 2) < 0.01
        stacked = np.linalg.norm(green[:2, 3] - red[:2, 3]) < edge * 0.6 and abs(green[2, 3] - red[2, 3] - edge) < 0.012
        released = not bool(self.agent.is_grasping(self.blocks[1])[0])
        still = float(self.blocks[1].linear_velocity[0].norm()) < 0.05
        success = bool(on_table and stacked and released and still)
        # the measurements behind the check, so that a failed episode's end says which part missed and by how much
        return {"success": torch.tensor([success]), "stacked": torch.tensor([bool(stacked)]),
                "red_on_table": torch.tensor([bool(on_table)]), "released": torch.tensor([released]),
                "green_offset_mm": torch.tensor([1000 * float(np.linalg.norm(green[:2, 3] - red[:2, 3]))]),
                # its direction: x away from the robot, y to its left (the table frame)
                "green_dx_mm": torch.tensor([1000 * float(green[0, 3] - red[0, 3])]),
                "green_dy_mm": torch.tensor([1000 * float(green[1, 3] - red[1, 3])]),
                "green_above_mm": torch.tensor([1000 * float(green[2, 3] - red[2, 3] - edge)])}

    def stage_start(self) -> list[float]:
        """What :meth:`stage` compares with, taken right after reset: the green block's height."""
        return [table_height(self, self.blocks[1])]

    def stage(self, start) -> int:
        """Index in STAGES of the furthest stage that holds now (privileged state)."""
        if bool(self.evaluate()["success"][0]):
            return len(self.STAGES) - 1
        return pick_stage(self, [self.blocks[1]], start)
