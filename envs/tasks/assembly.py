"""Assembly-v1.

**Task Description:**
A cylinder and a cuboid peg stand left and right of a board with a round and a square slot (blind, 20 mm deep,
4 mm clearance); insert each peg in its own slot.

**Randomizations:**
- the board's centre within 3 cm (x and y) of (0.3, 0) m, its yaw within +-15 deg
- each peg's centre within 3 cm (x and y) of (0.26, +-0.16) m (the cylinder on the robot's left), its yaw
  within +-45 deg

**Success Conditions:**
- each peg's axis is within 7 mm (the clearance and 3 mm) of its own slot's centre and its bottom within 1 cm
  of the slot's floor (the cuboid does not fit the round slot)
- neither peg is grasped
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from contract.rotations import rot_y, rot_z
from envs.tasks.common import (GRIP, PICK_STAGES, actor_matrix, material, pick_stage, quat_from_matrix, ring,
                               set_actor, table_height)
from envs.twin import PiperTwinEnv

WOOD, RIM = [0.7, 0.55, 0.35, 1], [0.45, 0.3, 0.2, 1]


def _box(b, lo, hi, rgba) -> None:
    """An axis-aligned box from corner lo to corner hi (board frame)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pose, half = sapien.Pose(((lo + hi) / 2).tolist()), ((hi - lo) / 2).tolist()
    b.add_box_collision(pose, half_size=half, material=GRIP)
    b.add_box_visual(pose, half_size=half, material=material(rgba))


@register_env("Assembly-v1", max_episode_steps=300)
class AssemblyEnv(PiperTwinEnv):
    """The scene and success check of Assembly-v1 (the module's docstring); sizes in m."""

    PEG_R, PEG_HALF_H = 0.012, 0.025  # the cylinder's radius (= the cuboid's half-width), half the pegs' height
    CLEARANCE = 0.004  # between a peg and its slot's walls
    BOARD_HALF = (0.04, 0.09, 0.0125)  # the slots are blind, 20 mm deep above a 5 mm floor
    FLOOR = 0.005
    SLOT_Y = 0.045  # the round slot at +y (the robot's left), the square one at -y
    SLOTS = {"cylinder": SLOT_Y, "cuboid": -SLOT_Y}
    #: evaluation diagnostics: the TCP near a peg, grasping one, one 2 cm above its start, one peg inserted,
    #: success (both, released)
    STAGES = PICK_STAGES + ("inserted_one", "placed")

    def _build_board(self):
        """Board frame: origin on the table under the board's centre, z up. Each slot sits in a square cell of
        half-width ``cell``; the square slot is the cell's hole, the round one a ring inside it."""
        b = self.scene.create_actor_builder()
        hx, hy, hz = self.BOARD_HALF
        floor, slot_y, peg_r, clearance = self.FLOOR, self.SLOT_Y, self.PEG_R, self.CLEARANCE
        top = 2 * hz
        _box(b, [-hx, -hy, 0], [hx, hy, floor], WOOD)  # floor
        cell = peg_r + clearance + 0.006  # room for the round slot's ring
        for y0, y1 in ((-hy, -slot_y - cell), (-slot_y + cell, slot_y - cell), (slot_y + cell, hy)):
            _box(b, [-hx, y0, floor], [hx, y1, top], WOOD)  # bars across the board between and beside the cells
        for yc in (slot_y, -slot_y):
            _box(b, [-hx, yc - cell, floor], [-cell, yc + cell, top], WOOD)  # in front of and behind the cell
            _box(b, [cell, yc - cell, floor], [hx, yc + cell, top], WOOD)
        square = peg_r + clearance
        yc = -slot_y
        _box(b, [-cell, yc - cell, floor], [cell, yc - square, top], RIM)  # the square slot's walls
        _box(b, [-cell, yc + square, floor], [cell, yc + cell, top], RIM)
        _box(b, [-cell, yc - square, floor], [-square, yc + square, top], RIM)
        _box(b, [square, yc - square, floor], [cell, yc + square, top], RIM)
        for corner in ((1, 1), (1, -1), (-1, 1), (-1, -1)):  # fill the cell's corners around the ring
            cx, cy = corner[0] * (cell - 0.003), slot_y + corner[1] * (cell - 0.003)
            _box(b, [cx - 0.003, cy - 0.003, floor], [cx + 0.003, cy + 0.003, top], RIM)
        ring(b, peg_r + clearance, cell - peg_r - clearance, top - floor, floor, RIM, centre=(0.0, slot_y))
        b.initial_pose = sapien.Pose([0.3, 0, 0])
        return b.build_kinematic(name="board")

    def _load_objects(self, options):
        self.board = self._build_board()
        self.pegs = {}
        b = self.scene.create_actor_builder()
        upright = sapien.Pose(q=quat_from_matrix(rot_y(-math.pi / 2)))  # SAPIEN cylinders lie along x
        r, half_h = self.PEG_R, self.PEG_HALF_H
        b.add_cylinder_collision(upright, radius=r, half_length=half_h, material=GRIP, density=500)
        b.add_cylinder_visual(upright, radius=r, half_length=half_h, material=material([0.9, 0.2, 0.2, 1]))
        b.initial_pose = sapien.Pose([0.2, 0.15, 0.3])
        self.pegs["cylinder"] = b.build(name="cylinder")
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=[r, r, half_h], material=GRIP, density=500)
        b.add_box_visual(half_size=[r, r, half_h], material=material([0.2, 0.4, 0.9, 1]))
        b.initial_pose = sapien.Pose([0.2, -0.15, 0.3])
        self.pegs["cuboid"] = b.build(name="cuboid")

    def _initialize_objects(self, options):
        rng = self._episode_rng
        self.board_yaw = math.radians(rng.uniform(-15, 15))
        self.board_p = np.array([0.3, 0.0, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
        self.board.set_pose(self.on_table(self.board_p.tolist(), quat_from_matrix(rot_z(self.board_yaw))))
        for name, side in (("cylinder", 1.0), ("cuboid", -1.0)):
            p = np.array([0.26, 0.16 * side, self.PEG_HALF_H + 1e-3]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
            set_actor(self, self.pegs[name], p, rot_z(rng.uniform(-math.pi / 4, math.pi / 4)))

    def slot_matrix(self, name: str) -> np.ndarray:
        """World-frame pose of a slot's centre on its floor, axes as the board's."""
        T = np.eye(4)
        T[:3, 3] = [0, self.SLOTS[name], self.FLOOR]
        return actor_matrix(self.board) @ T

    def inserted(self, name: str) -> bool:
        rel = np.linalg.inv(self.slot_matrix(name)) @ actor_matrix(self.pegs[name])
        return bool(np.linalg.norm(rel[:2, 3]) < self.CLEARANCE + 0.003 and rel[2, 3] - self.PEG_HALF_H < 0.01)

    def evaluate(self):
        both = all(self.inserted(n) for n in self.pegs)
        released = not any(bool(self.agent.is_grasping(p)[0]) for p in self.pegs.values())
        return {"success": torch.tensor([bool(both and released)]),
                "inserted": torch.tensor([sum(self.inserted(n) for n in self.pegs)])}

    def stage_start(self) -> list[float]:
        """What :meth:`stage` compares with, taken right after reset: each peg's height."""
        return [table_height(self, p) for p in self.pegs.values()]

    def stage(self, start) -> int:
        """Index in STAGES of the furthest stage that holds now (privileged state)."""
        info = self.evaluate()
        if bool(info["success"][0]):
            return len(self.STAGES) - 1
        if int(info["inserted"][0]) >= 1:
            return self.STAGES.index("inserted_one")
        return pick_stage(self, list(self.pegs.values()), start)
