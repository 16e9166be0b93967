"""Shared pieces of the twin task scenes: rotations, the inclined board with a stop, simple composite objects."""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.structs.pose import Pose

from contract.rotations import matrix_to_quat_xyzw, rot_y, rot_z

#: rubber-like contact: objects stay put on a 60 deg board and in the PIPER's fingers
GRIP = sapien.physx.PhysxMaterial(static_friction=2.0, dynamic_friction=2.0, restitution=0.0)
SLOPE_HALF = (0.07, 0.09, 0.006)  # m, the inclined board
LEDGE = (0.006, 0.02)  # m, half-thickness and height of the stop along the board's lower edge


def quat_from_matrix(R: np.ndarray) -> list[float]:
    """(3, 3) -> wxyz (SAPIEN order)."""
    x, y, z, w = matrix_to_quat_xyzw(R)
    return [float(w), float(x), float(y), float(z)]


def material(rgba) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=list(rgba))


def build_slope(scene, rgba, name: str = "slope"):
    """A kinematic board (frame: z = surface normal, x = up the slope) with a stop along its lower edge, so
    objects stay on it at steep angles as they would against a real board's lip."""
    b = scene.create_actor_builder()
    b.add_box_collision(half_size=SLOPE_HALF, material=GRIP)
    b.add_box_visual(half_size=SLOPE_HALF, material=material(rgba))
    ledge_pose = sapien.Pose([-SLOPE_HALF[0] + LEDGE[0], 0, SLOPE_HALF[2] + LEDGE[1] / 2])
    ledge_half = [LEDGE[0], SLOPE_HALF[1], LEDGE[1] / 2]
    b.add_box_collision(ledge_pose, half_size=ledge_half, material=GRIP)
    b.add_box_visual(ledge_pose, half_size=ledge_half, material=material(rgba))
    b.initial_pose = sapien.Pose([0.3, 0, 0.1])
    return b.build_kinematic(name=name)


def slope_angle(rng, options: dict | None) -> float:
    """The board's angle (rad): 15-60 deg at random, or ``options["slope_deg"]`` given to reset (the draw is
    made either way, so the rest of the episode is the same)."""
    angle = math.radians(rng.uniform(15.0, 60.0))
    if options and options.get("slope_deg") is not None:
        deg = float(options["slope_deg"])
        if not 0.0 <= deg <= 75.0:
            raise ValueError(f"reset option 'slope_deg' must be within 0-75 deg, got {deg}")
        angle = math.radians(deg)
    return angle


def place_slope(env, slope, angle: float, yaw: float, centre_xy) -> tuple[np.ndarray, np.ndarray]:
    """Stand the board on the table, rising away from the robot (so it faces the robot). Returns its rotation
    and centre in the table frame."""
    R = rot_z(yaw) @ rot_y(-angle)
    h = SLOPE_HALF
    lift = h[0] * math.sin(angle) + h[2] * math.cos(angle)
    p = np.array([centre_xy[0], centre_xy[1], lift])
    slope.set_pose(Pose.create(env.on_table(p.tolist(), quat_from_matrix(R))))
    return R, p


def against_stop(slope_R, slope_p, half_along: float, half_normal: float, across: float) -> np.ndarray:
    """Table-frame centre of an object resting on the board against its stop (half-extents along the slope and
    along the normal), ``across`` metres off the board's centre line."""
    local = np.array([-SLOPE_HALF[0] + 2 * LEDGE[0] + half_along + 2e-3, across, SLOPE_HALF[2] + half_normal + 1e-3])
    return slope_p + slope_R @ local


def set_actor(env, actor, p_table, R_table) -> None:
    """Place a dynamic actor at rest at a table-frame pose."""
    actor.set_pose(Pose.create(env.on_table(np.asarray(p_table).tolist(), quat_from_matrix(R_table))))
    actor.set_linear_velocity(torch.zeros(1, 3))
    actor.set_angular_velocity(torch.zeros(1, 3))


def actor_matrix(actor) -> np.ndarray:
    """World-frame 4x4 pose of an actor."""
    return actor.pose.to_transformation_matrix()[0].cpu().numpy()


def ring(builder, radius: float, wall: float, height: float, z0: float, rgba, n: int = 16, centre=(0.0, 0.0)) -> None:
    """A round wall of ``n`` boxes (a bowl's side, a round slot's rim) about a vertical axis through ``centre``."""
    chord = 2 * (radius + wall) * math.tan(math.pi / n)
    for i in range(n):
        a = 2 * math.pi * i / n
        pose = sapien.Pose([centre[0] + (radius + wall / 2) * math.cos(a), centre[1] + (radius + wall / 2) * math.sin(a),
                            z0 + height / 2],
                           quat_from_matrix(rot_z(a)))
        half = [wall / 2, chord / 2, height / 2]
        builder.add_box_collision(pose, half_size=half, material=GRIP)
        builder.add_box_visual(pose, half_size=half, material=material(rgba))


# ---- task stages (evaluation diagnostics from privileged state) ----------------------------------------------
#: the stages every pick task shares, in order; a task appends its own before its last, "placed" (= success)
PICK_STAGES = ("none", "reached", "grasped", "lifted")
REACH, LIFT = 0.03, 0.02  # m: the TCP this close to an object's centre; an object this far above its start


def table_height(env, actor) -> float:
    """Height of an actor's centre above the table top (the tilted table's frame)."""
    return float((np.linalg.inv(env.base_pose.to_transformation_matrix()) @ actor_matrix(actor))[2, 3])


def pick_stage(env, actors, start_heights, reach: float = REACH) -> int:
    """The furthest of PICK_STAGES that holds now for any of ``actors`` (index): 1 the TCP within ``reach`` of its
    centre, 2 grasped, 3 its centre more than LIFT above ``start_heights`` (its own, from the episode start)."""
    tcp = env.agent.tcp_pose.p[0].cpu().numpy()
    stage = 0
    for actor, h0 in zip(actors, start_heights):
        if table_height(env, actor) > h0 + LIFT:
            return 3
        if bool(env.agent.is_grasping(actor)[0]):
            stage = 2
        elif stage < 1 and np.linalg.norm(actor.pose.p[0].cpu().numpy() - tcp) < reach:
            stage = 1
    return stage
