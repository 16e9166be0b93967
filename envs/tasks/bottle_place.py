"""BottlePlace-v1.

**Task Description:**
An irregular bottle (a flat flask: it lies on a wide face instead of rolling away) lies on the table in a random
orientation; stand it upright (bottom down) on the mat.

**Randomizations:**
- the side of the centre line the bottle lies on (the mat lies on the other); its centre within 4 cm (x and y)
  of (0.3, +-0.09) m, its heading (a full turn) and the wide face it lies on (the label up or down)
- the mat's centre within 3 cm (x and y) of (0.27, -+0.12) m, its yaw within +-0.3 rad

**Success Conditions:**
- the bottle's axis is within 10 deg of the mat's normal, bottom down (standing on its cap fails)
- the bottom's centre is on the mat, 5 mm inside its edges, and within 6 mm of its top
- the bottle is released and moves slower than 0.05 m/s
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from contract.rotations import rot_y, rot_z
from envs.tasks.common import (GRIP, PICK_STAGES, actor_matrix, material, pick_stage, quat_from_matrix, set_actor,
                               table_height)
from envs.twin import PiperTwinEnv

COLOURS = [[0.2, 0.6, 0.85, 1], [0.85, 0.9, 0.95, 1], [0.9, 0.2, 0.2, 1]]  # of the bottle's round parts


@register_env("BottlePlace-v1", max_episode_steps=400)  # two picks: turn, then stand up
class BottlePlaceEnv(PiperTwinEnv):
    """The scene and success check of BottlePlace-v1 (the module's docstring); sizes in m."""

    # the bottle's frame: z its axis (bottom to cap), origin at the body's centre, bottom at z = -BODY_HALF.
    # A flat body (half-extents along x, y, z), then round parts: (radius, centre z, half-length)
    BODY = (0.022, 0.014, 0.04)
    BODY_HALF = BODY[2]
    PARTS = [(0.013, 0.047, 0.007), (0.009, 0.066, 0.012), (0.0105, 0.081, 0.005)]
    MAT_HALF = (0.06, 0.06, 0.002)
    #: evaluation diagnostics: the TCP within 5 cm of the bottle's centre (it is 14 cm long), grasping it, 2 cm
    #: above its start, its axis upright (bottom down), success
    STAGES = PICK_STAGES + ("upright", "placed")

    def _load_objects(self, options):
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=self.BODY, material=GRIP, density=300)
        b.add_box_visual(half_size=self.BODY, material=material([0.2, 0.6, 0.85, 1]))
        along_z = quat_from_matrix(rot_y(-math.pi / 2))  # SAPIEN cylinders lie along x
        for (r, zc, half), rgba in zip(self.PARTS, COLOURS):
            pose = sapien.Pose([0, 0, zc], along_z)
            b.add_cylinder_collision(pose, radius=r, half_length=half, material=GRIP, density=300)
            b.add_cylinder_visual(pose, radius=r, half_length=half, material=material(rgba))
        # a label on one wide face, so which face is up shows in the cloud and the wrist image
        label = sapien.Pose([0, self.BODY[1], 0])
        b.add_box_visual(label, half_size=[0.016, 0.0008, 0.022], material=material([0.95, 0.85, 0.2, 1]))
        b.initial_pose = sapien.Pose([0.3, 0.1, 0.3])
        self.bottle = b.build(name="bottle")
        b = self.scene.create_actor_builder()
        on_top = sapien.Pose([0, 0, self.MAT_HALF[2]])
        b.add_box_collision(on_top, half_size=self.MAT_HALF, material=GRIP)
        b.add_box_visual(on_top, half_size=self.MAT_HALF, material=material([0.15, 0.55, 0.3, 1]))
        b.initial_pose = sapien.Pose([0.3, -0.12, 0])
        self.mat = b.build_kinematic(name="mat")

    def _initialize_objects(self, options):
        rng = self._episode_rng
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        p = np.array([0.3, 0.09 * side, self.BODY[1] + 1e-3]) + np.r_[rng.uniform(-0.04, 0.04, 2), 0]
        heading = rng.uniform(-math.pi, math.pi)
        face = math.pi / 2 if rng.uniform() < 0.5 else -math.pi / 2  # label up or down
        # lying: its axis horizontal along the heading, a wide face (normal y) down
        set_actor(self, self.bottle, p, rot_z(heading) @ rot_y(math.pi / 2) @ rot_z(face))
        self.mat_p = np.array([0.27, -0.12 * side, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
        self.mat.set_pose(self.on_table(self.mat_p.tolist(), quat_from_matrix(rot_z(rng.uniform(-0.3, 0.3)))))

    def bottom_on_mat(self) -> np.ndarray:
        """The bottle's bottom centre and axis (bottom -> cap) in the mat's frame."""
        rel = np.linalg.inv(actor_matrix(self.mat)) @ actor_matrix(self.bottle)
        return rel[:3, 3] - self.BODY_HALF * rel[:3, 2], rel[:3, 2]

    def evaluate(self):
        bottom, axis = self.bottom_on_mat()
        upright = axis[2] > math.cos(math.radians(10))  # upside down has axis[2] near -1
        half = self.MAT_HALF
        on_mat = bool(np.all(np.abs(bottom[:2]) < np.array(half[:2]) - 0.005) and abs(bottom[2] - 2 * half[2]) < 0.006)
        released = not bool(self.agent.is_grasping(self.bottle)[0])
        still = float(self.bottle.linear_velocity[0].norm()) < 0.05
        return {"success": torch.tensor([bool(upright and on_mat and released and still)]),
                "upright": torch.tensor([bool(upright)])}

    def stage_start(self) -> list[float]:
        """What :meth:`stage` compares with, taken right after reset: the bottle's height."""
        return [table_height(self, self.bottle)]

    def stage(self, start) -> int:
        """Index in STAGES of the furthest stage that holds now (privileged state)."""
        info = self.evaluate()
        if bool(info["success"][0]):
            return len(self.STAGES) - 1
        if bool(info["upright"][0]):
            return self.STAGES.index("upright")
        return pick_stage(self, [self.bottle], start, reach=0.05)
