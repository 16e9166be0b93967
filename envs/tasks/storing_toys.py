"""StoringToys-v1.

**Task Description:**
A toy (a low, wide body with a round head at its front) lies on an inclined plane (15-60 deg); put it in the
bowl.

**Randomizations:**
- the slope's angle is drawn from 15-60 deg (or given as the reset option ``slope_deg``), its yaw within
  +-15 deg; the side of the centre line it stands on (the bowl stands on the other), its centre within 5 cm (x
  and y) of (0.33, +-0.07) m
- the toy's spin about the slope's normal (a full turn) and its place across the slope (within +-4 cm); it lies
  48 mm up the slope from the stop
- the bowl's centre within 3 cm (x and y) of (0.25, -+0.15) m

**Success Conditions:**
- the toy's centre is within 1 cm less than the bowl's inner radius of the bowl's axis and lower than the bowl's
  rim
- the toy is released and moves slower than 0.05 m/s
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from contract.rotations import rot_z
from envs.tasks.common import (GRIP, PICK_STAGES, SLOPE_HALF, actor_matrix, against_stop, build_slope, material,
                               pick_stage, place_slope, ring, set_actor, slope_angle, table_height)
from envs.twin import PiperTwinEnv


@register_env("StoringToys-v1", max_episode_steps=250)
class StoringToysEnv(PiperTwinEnv):
    """The scene and success check of StoringToys-v1 (the module's docstring); sizes in m."""

    # half-extents of the toy's body (the fingers close across its y): low and wide, so that on a 60 deg board it
    # tips over no edge (it would tumble off a 49 deg board with a body as high as it is half wide)
    TOY_BODY = (0.022, 0.017, 0.008)
    TOY_HEAD = 0.008  # radius of the head at the body's front (+x) end, its underside 2 mm above the body's
    TOY_CLEAR_OF_STOP = 0.048  # from the board's stop to the toy's centre
    BOWL_R, BOWL_WALL, BOWL_H, BOWL_FLOOR = 0.055, 0.006, 0.035, 0.004  # inner radius, wall, height, floor
    SLOPE_HALF = SLOPE_HALF  # the inclined board's half-extents
    #: evaluation diagnostics: the TCP near the toy, grasping it, 2 cm above its start, inside the bowl, success
    STAGES = PICK_STAGES + ("in_bowl", "placed")

    def _load_objects(self, options):
        self.slope = build_slope(self.scene, [0.75, 0.6, 0.3, 1])
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=self.TOY_BODY, material=GRIP, density=400)
        b.add_box_visual(half_size=self.TOY_BODY, material=material([0.95, 0.75, 0.1, 1]))
        head = sapien.Pose([self.TOY_BODY[0] + self.TOY_HEAD * 0.6, 0, 0.002])
        b.add_sphere_collision(head, radius=self.TOY_HEAD, material=GRIP, density=400)
        b.add_sphere_visual(head, radius=self.TOY_HEAD, material=material([0.9, 0.35, 0.1, 1]))
        b.initial_pose = sapien.Pose([0.3, 0, 0.3])
        self.toy = b.build(name="toy")
        b = self.scene.create_actor_builder()
        outer, floor_half = self.BOWL_R + self.BOWL_WALL, self.BOWL_FLOOR / 2
        floor = sapien.Pose([0, 0, floor_half], [math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0])
        b.add_cylinder_collision(floor, radius=outer, half_length=floor_half, material=GRIP)
        b.add_cylinder_visual(floor, radius=outer, half_length=floor_half, material=material([0.85, 0.85, 0.9, 1]))
        ring(b, self.BOWL_R, self.BOWL_WALL, self.BOWL_H, 0.0, [0.85, 0.85, 0.9, 1])
        b.initial_pose = sapien.Pose([0.25, 0.15, 0])
        self.bowl = b.build_kinematic(name="bowl")

    def _initialize_objects(self, options):
        rng = self._episode_rng
        self.slope_angle = slope_angle(rng, options)
        yaw = math.radians(rng.uniform(-15.0, 15.0))
        side = 1.0 if rng.uniform() < 0.5 else -1.0  # slope on this side of the centre line, bowl on the other
        centre = np.array([0.33, 0.07 * side]) + rng.uniform(-0.05, 0.05, 2)
        self.slope_R, self.slope_p = place_slope(self, self.slope, self.slope_angle, yaw, centre)
        spin = rng.uniform(-math.pi, math.pi)
        # up the board from its stop, so that a finger fits between the two whatever the toy's spin
        across = rng.uniform(-0.04, 0.04)
        p = against_stop(self.slope_R, self.slope_p, self.TOY_CLEAR_OF_STOP, self.TOY_BODY[2], across)
        set_actor(self, self.toy, p, self.slope_R @ rot_z(spin))
        self.bowl_p = np.array([0.25, -0.15 * side, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
        self.bowl.set_pose(self.on_table(self.bowl_p.tolist()))

    def evaluate(self):
        to_bowl = np.linalg.inv(actor_matrix(self.bowl)) @ actor_matrix(self.toy)
        inside = np.linalg.norm(to_bowl[:2, 3]) < self.BOWL_R - 0.01 and to_bowl[2, 3] < self.BOWL_H
        released = not bool(self.agent.is_grasping(self.toy)[0])
        still = float(self.toy.linear_velocity[0].norm()) < 0.05
        return {"success": torch.tensor([bool(inside and released and still)]), "in_bowl": torch.tensor([bool(inside)])}

    def stage_start(self) -> list[float]:
        """What :meth:`stage` compares with, taken right after reset: the toy's height."""
        return [table_height(self, self.toy)]

    def stage(self, start) -> int:
        """Index in STAGES of the furthest stage that holds now (privileged state)."""
        info = self.evaluate()
        if bool(info["success"][0]):
            return len(self.STAGES) - 1
        if bool(info["in_bowl"][0]):
            return self.STAGES.index("in_bowl")
        return pick_stage(self, [self.toy], start)
