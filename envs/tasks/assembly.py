"""Assembly-v1: a cylinder and a cuboid peg stand left and right of a board with a round and a square slot;
success only when both pegs are inserted in their own slots."""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from envs.tasks.common import GRIP, actor_matrix, material, quat_from_matrix, ring, rot_y, rot_z, set_actor
from envs.twin import PiperTwinEnv

PEG_R, PEG_HALF_H = 0.012, 0.025  # m: the cylinder's radius (= the cuboid's half-width), half the pegs' height
CLEARANCE = 0.004  # m between a peg and its slot's walls
BOARD_HALF = (0.04, 0.09, 0.0125)  # m; the slots are blind, 20 mm deep above a 5 mm floor
FLOOR = 0.005
SLOT_Y = 0.045  # m, the round slot at +y (the robot's left), the square one at -y
WOOD, RIM = [0.7, 0.55, 0.35, 1], [0.45, 0.3, 0.2, 1]


def _box(b, lo, hi, rgba) -> None:
    """An axis-aligned box from corner lo to corner hi (board frame)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pose, half = sapien.Pose(((lo + hi) / 2).tolist()), ((hi - lo) / 2).tolist()
    b.add_box_collision(pose, half_size=half, material=GRIP)
    b.add_box_visual(pose, half_size=half, material=material(rgba))


def build_board(scene):
    """Board frame: origin on the table under the board's centre, z up. Each slot sits in a square cell of
    half-width ``cell``; the square slot is the cell's hole, the round one a ring inside it."""
    b = scene.create_actor_builder()
    hx, hy, hz = BOARD_HALF
    top = 2 * hz
    _box(b, [-hx, -hy, 0], [hx, hy, FLOOR], WOOD)  # floor
    cell = PEG_R + CLEARANCE + 0.006  # room for the round slot's ring
    for y0, y1 in ((-hy, -SLOT_Y - cell), (-SLOT_Y + cell, SLOT_Y - cell), (SLOT_Y + cell, hy)):
        _box(b, [-hx, y0, FLOOR], [hx, y1, top], WOOD)  # bars across the board between and beside the cells
    for yc in (SLOT_Y, -SLOT_Y):
        _box(b, [-hx, yc - cell, FLOOR], [-cell, yc + cell, top], WOOD)  # in front of and behind the cell
        _box(b, [cell, yc - cell, FLOOR], [hx, yc + cell, top], WOOD)
    square = PEG_R + CLEARANCE
    yc = -SLOT_Y
    _box(b, [-cell, yc - cell, FLOOR], [cell, yc - square, top], RIM)  # the square slot's walls
    _box(b, [-cell, yc + square, FLOOR], [cell, yc + cell, top], RIM)
    _box(b, [-cell, yc - square, FLOOR], [-square, yc + square, top], RIM)
    _box(b, [square, yc - square, FLOOR], [cell, yc + square, top], RIM)
    for corner in ((1, 1), (1, -1), (-1, 1), (-1, -1)):  # fill the cell's corners around the ring
        cx, cy = corner[0] * (cell - 0.003), SLOT_Y + corner[1] * (cell - 0.003)
        _box(b, [cx - 0.003, cy - 0.003, FLOOR], [cx + 0.003, cy + 0.003, top], RIM)
    ring(b, PEG_R + CLEARANCE, cell - PEG_R - CLEARANCE, top - FLOOR, FLOOR, RIM, centre=(0.0, SLOT_Y))
    b.initial_pose = sapien.Pose([0.3, 0, 0])
    return b.build_kinematic(name="board")


@register_env("Assembly-v1", max_episode_steps=300)
class AssemblyEnv(PiperTwinEnv):
    """Randomised per episode: the board's place (within 3 cm) and yaw (+-15 deg), each peg's place (within
    3 cm) and yaw."""

    SLOTS = {"cylinder": SLOT_Y, "cuboid": -SLOT_Y}

    def _load_objects(self, options):
        self.board = build_board(self.scene)
        self.pegs = {}
        b = self.scene.create_actor_builder()
        upright = sapien.Pose(q=quat_from_matrix(rot_y(-math.pi / 2)))  # SAPIEN cylinders lie along x
        b.add_cylinder_collision(upright, radius=PEG_R, half_length=PEG_HALF_H, material=GRIP, density=500)
        b.add_cylinder_visual(upright, radius=PEG_R, half_length=PEG_HALF_H, material=material([0.9, 0.2, 0.2, 1]))
        b.initial_pose = sapien.Pose([0.2, 0.15, 0.3])
        self.pegs["cylinder"] = b.build(name="cylinder")
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=[PEG_R, PEG_R, PEG_HALF_H], material=GRIP, density=500)
        b.add_box_visual(half_size=[PEG_R, PEG_R, PEG_HALF_H], material=material([0.2, 0.4, 0.9, 1]))
        b.initial_pose = sapien.Pose([0.2, -0.15, 0.3])
        self.pegs["cuboid"] = b.build(name="cuboid")

    def _initialize_objects(self, options):
        rng = self._episode_rng
        self.board_yaw = math.radians(rng.uniform(-15, 15))
        self.board_p = np.array([0.3, 0.0, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
        self.board.set_pose(self.on_table(self.board_p.tolist(), quat_from_matrix(rot_z(self.board_yaw))))
        for name, side in (("cylinder", 1.0), ("cuboid", -1.0)):
            p = np.array([0.26, 0.16 * side, PEG_HALF_H + 1e-3]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
            set_actor(self, self.pegs[name], p, rot_z(rng.uniform(-math.pi / 4, math.pi / 4)))

    def slot_matrix(self, name: str) -> np.ndarray:
        """World-frame pose of a slot's centre on its floor, axes as the board's."""
        T = np.eye(4)
        T[:3, 3] = [0, self.SLOTS[name], FLOOR]
        return actor_matrix(self.board) @ T

    def inserted(self, name: str) -> bool:
        rel = np.linalg.inv(self.slot_matrix(name)) @ actor_matrix(self.pegs[name])
        return bool(np.linalg.norm(rel[:2, 3]) < CLEARANCE + 0.003 and rel[2, 3] - PEG_HALF_H < 0.01)

    def evaluate(self):
        both = all(self.inserted(n) for n in self.pegs)
        released = not any(bool(self.agent.is_grasping(p)[0]) for p in self.pegs.values())
        return {"success": torch.tensor([bool(both and released)]),
                "inserted": torch.tensor([sum(self.inserted(n) for n in self.pegs)])}
