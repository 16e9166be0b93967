"""Write robots/piper/piper.urdf from the PIPER's published kinematics (piper_sdk's modified DH table).

    .venv/bin/python robots/piper/build_urdf.py          # rewrites piper.urdf next to this file

Every number is named below with its source (see README.md beside this file). Shapes are primitives (boxes and
cylinders) for both collision and visuals: fast contacts, a recognisable silhouette, nothing downloaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from contract.rotations import rot_x, rot_z

HERE = Path(__file__).resolve().parent

# piper_sdk/kinematics/piper_fk.py, dh_is_offset=1 (firmware >= S-V1.6-3): modified (Craig) DH,
# T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i + offset_i) TransZ(d_i); lengths converted mm -> m.
DH = [  # (alpha_{i-1} rad, a_{i-1} m, d_i m, offset_i rad)
    (0.0, 0.0, 0.123, 0.0),
    (-math.pi / 2, 0.0, 0.0, math.radians(-172.22)),
    (0.0, 0.28503, 0.0, math.radians(-102.78)),
    (math.pi / 2, -0.02198, 0.25075, 0.0),
    (-math.pi / 2, 0.0, 0.0, 0.0),
    (math.pi / 2, 0.0, 0.091, 0.0),
]
# piper_sdk default joint limits (rad) and the firmware's speed cap (3 rad/s).
LIMITS = [(-2.618, 2.618), (0.0, 3.14), (-2.967, 0.0), (-1.745, 1.745), (-1.22, 1.22), (-2.094, 2.094)]
VELOCITY = 3.0
EFFORT = [40.0, 40.0, 40.0, 10.0, 10.0, 10.0]  # N m; assumed (not published), generous for PD control
# Link masses from the official description (kg); gripper about 0.45 kg in all.
MASS = {"base_link": 1.02, "link1": 0.71, "link2": 1.17, "link3": 0.5, "link4": 0.38, "link5": 0.383,
        "link6": 0.007 + 0.35, "finger_left": 0.05, "finger_right": 0.05}
FINGER_STROKE = 0.035  # m per finger, 0-70 mm total opening
FINGER_BASE_Z = 0.095  # m along flange z where the fingers slide
TCP_Z = 0.145  # m along flange z, between the fingertip pads (calibrate on the real arm)
CAMERA_XYZ = (-0.04, 0.0, 0.065)  # m in the flange frame: the wrist D435 above the gripper body
CAMERA_LOOKAT = (0.0, 0.0, TCP_Z + 0.05)  # it looks just past the fingertips


def rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def z_to(direction) -> np.ndarray:
    """A rotation taking +z onto ``direction``."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    x = helper - helper @ d * d
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(d, x), d], axis=1)


@dataclass
class Shape:
    kind: str  # "box" (size xyz) or "cylinder" (radius, length along its z)
    dims: tuple
    xyz: tuple = (0.0, 0.0, 0.0)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def mesh(self) -> trimesh.Trimesh:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.xyz
        if self.kind == "box":
            return trimesh.creation.box(self.dims, T)
        return trimesh.creation.cylinder(self.dims[0], self.dims[1], transform=T)

    def xml(self) -> str:
        geom = (f'<box size="{self.dims[0]:.5f} {self.dims[1]:.5f} {self.dims[2]:.5f}"/>' if self.kind == "box"
                else f'<cylinder radius="{self.dims[0]:.5f}" length="{self.dims[1]:.5f}"/>')
        return f'<origin xyz="{_vec(self.xyz)}" rpy="{_vec(rpy(self.R))}"/><geometry>{geom}</geometry>'


def bone(start, end, radius) -> Shape:
    """A cylinder from ``start`` to ``end`` (link frame)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    return Shape("cylinder", (radius, float(np.linalg.norm(end - start))), tuple((start + end) / 2), z_to(end - start))


def housing(radius, z0, z1) -> Shape:
    """A joint housing: a cylinder about the link's own z axis from z0 to z1."""
    return Shape("cylinder", (radius, z1 - z0), (0.0, 0.0, (z0 + z1) / 2))


def joint_origin(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed part of DH row i: RotX(alpha) TransX(a) RotZ(offset) TransZ(d), as (xyz, R)."""
    alpha, a, d, off = DH[i]
    R = rot_x(alpha) @ rot_z(off)
    return np.array([a, 0.0, 0.0]) + rot_x(alpha) @ np.array([0.0, 0.0, d]), R


def next_joint(i: int) -> np.ndarray:
    """Origin of joint i+2 (0-based row i+1) in the frame of link i+1."""
    return joint_origin(i + 1)[0]


# Shapes per link, in that link's frame. Non-adjacent links keep clear of each other in the rest pose.
SHAPES = {
    "base_link": [Shape("cylinder", (0.055, 0.07), (0.0, 0.0, 0.035))],
    "link1": [housing(0.045, -0.045, 0.0)],
    "link2": [housing(0.042, -0.045, 0.045), bone((0.04, 0, 0), next_joint(1) - np.array([0.04, 0, 0]), 0.03)],
    "link3": [housing(0.035, -0.04, 0.04), bone((0.0, -0.03, 0), next_joint(2) * 0.72, 0.027)],
    "link4": [housing(0.027, -0.07, -0.035)],
    "link5": [housing(0.026, -0.03, 0.03), bone((0, -0.03, 0), next_joint(4) + np.array([0, 0.012, 0]), 0.022)],
    "link6": [Shape("cylinder", (0.03, 0.008), (0.0, 0.0, 0.004)),  # flange
              Shape("box", (0.05, 0.1, 0.085), (0.0, 0.0, 0.0505))],  # gripper body
    "camera_link": [Shape("box", (0.025, 0.09, 0.025))],  # RealSense D435 housing (x forward)
}
FINGER = [Shape("box", (0.02, 0.008, 0.065), (0.0, 0.004, 0.0325))]  # inner face at the joint's y = 0
COLOURS = {"base_link": "dark", "link1": "light", "link2": "light", "link3": "light", "link4": "dark",
           "link5": "light", "link6": "dark", "finger_left": "dark", "finger_right": "dark", "camera_link": "dark"}


def _vec(v) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def inertial(name: str, shapes: list[Shape]) -> str:
    """Mass from MASS, centre of mass and inertia of the shapes at uniform density."""
    mesh = trimesh.util.concatenate([s.mesh() for s in shapes])
    mass = MASS[name]
    com = mesh.center_mass
    inertia = mesh.moment_inertia * (mass / mesh.mass)  # about the centre of mass, density 1 scaled to mass
    I = inertia
    return (f'<inertial><origin xyz="{_vec(com)}" rpy="0 0 0"/><mass value="{mass:.4f}"/>'
            f'<inertia ixx="{I[0, 0]:.3e}" ixy="{I[0, 1]:.3e}" ixz="{I[0, 2]:.3e}" iyy="{I[1, 1]:.3e}"'
            f' iyz="{I[1, 2]:.3e}" izz="{I[2, 2]:.3e}"/></inertial>')


def link(name: str, shapes: list[Shape], mass: bool = True) -> str:
    parts = [f'  <link name="{name}">']
    if mass:
        parts.append("    " + inertial(name, shapes))
    for s in shapes:
        parts.append(f'    <visual>{s.xml()}<material name="{COLOURS[name]}"/></visual>')
        if name != "camera_link":
            parts.append(f"    <collision>{s.xml()}</collision>")
    parts.append("  </link>")
    return "\n".join(parts)


def build() -> str:
    out = ['<?xml version="1.0"?>',
           "<!-- Generated by robots/piper/build_urdf.py from piper_sdk's DH table; edit that script, not this file. -->",
           '<robot name="piper">',
           '  <material name="light"><color rgba="0.82 0.82 0.84 1"/></material>',
           '  <material name="dark"><color rgba="0.15 0.15 0.17 1"/></material>']
    out.append(link("base_link", SHAPES["base_link"]))
    parent = "base_link"
    for i in range(6):
        child = f"link{i + 1}"
        out.append(link(child, SHAPES[child]))
        xyz, R = joint_origin(i)
        lo, hi = LIMITS[i]
        out.append(f'  <joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                   f'<origin xyz="{_vec(xyz)}" rpy="{_vec(rpy(R))}"/><axis xyz="0 0 1"/>'
                   f'<limit lower="{lo}" upper="{hi}" velocity="{VELOCITY}" effort="{EFFORT[i]}"/></joint>')
        parent = child
    for name, sign in (("finger_left", 1), ("finger_right", -1)):
        shapes = [Shape(s.kind, s.dims, (s.xyz[0], sign * s.xyz[1], s.xyz[2]), s.R) for s in FINGER]
        out.append(link(name, shapes))
        mimic = '<mimic joint="finger_left_joint" multiplier="1" offset="0"/>' if sign < 0 else ""
        out.append(f'  <joint name="{name}_joint" type="prismatic"><parent link="link6"/><child link="{name}"/>'
                   f'<origin xyz="0 0 {FINGER_BASE_Z}" rpy="0 0 0"/><axis xyz="0 {sign} 0"/>'
                   f'<limit lower="0" upper="{FINGER_STROKE}" velocity="0.1" effort="20"/>{mimic}</joint>')
    out.append('  <link name="tcp"/>')
    out.append(f'  <joint name="tcp_joint" type="fixed"><parent link="link6"/><child link="tcp"/>'
               f'<origin xyz="0 0 {TCP_Z}" rpy="0 0 0"/></joint>')
    # camera_link: x forward (optical axis), y left, z up: SAPIEN's camera convention.
    forward = np.subtract(CAMERA_LOOKAT, CAMERA_XYZ)
    forward = forward / np.linalg.norm(forward)
    up = np.array([-1.0, 0.0, 0.0]) - (np.array([-1.0, 0.0, 0.0]) @ forward) * forward
    up /= np.linalg.norm(up)
    R_cam = np.stack([forward, np.cross(up, forward), up], axis=1)
    out.append(link("camera_link", SHAPES["camera_link"], mass=False))
    out.append(f'  <joint name="camera_joint" type="fixed"><parent link="link6"/><child link="camera_link"/>'
               f'<origin xyz="{_vec(CAMERA_XYZ)}" rpy="{_vec(rpy(R_cam))}"/></joint>')
    out.append("</robot>")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    path = HERE / "piper.urdf"
    path.write_text(build())
    print(f"wrote {path}")
