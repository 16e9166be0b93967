"""The PIPER description: kinematics against piper_sdk, a valid URDF, and the ManiSkill agent in simulation."""

import math

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
import yourdfpy
from piper_sdk.kinematics.piper_fk import C_PiperForwardKinematics
from scipy.optimize import least_squares

import envs  # noqa: F401  (Vulkan driver, BRDF table, the ``piper`` agent)
from robots.piper import PIPER_DIR
from robots.piper.build_urdf import LIMITS, MASS, build

URDF = PIPER_DIR / "piper.urdf"


@pytest.fixture(scope="module")
def urdf():
    return yourdfpy.URDF.load(str(URDF))


def fk(urdf, q, frame="link6", fingers=0.0):
    urdf.update_cfg(np.concatenate([q, [fingers]]))
    return urdf.get_transform(frame, "base_link")


def rpy_matrix(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll), piper_sdk's convention (its __MatrixToeula inverts this)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def test_link6_matches_piper_sdk_forward_kinematics(urdf):
    sdk = C_PiperForwardKinematics(dh_is_offset=1)
    lo, hi = np.array(LIMITS).T
    rng = np.random.default_rng(0)
    worst_mm = worst_deg = 0.0
    for q in rng.uniform(lo, hi, size=(500, 6)):
        x, y, z, r, p, yw = sdk.CalFK(list(q))[-1]  # the J6 flange: mm and degrees
        T = fk(urdf, q)
        worst_mm = max(worst_mm, np.linalg.norm(T[:3, 3] * 1000 - [x, y, z]))
        R_sdk = rpy_matrix(*np.radians([r, p, yw]))
        cos = np.clip((np.trace(R_sdk.T @ T[:3, :3]) - 1) / 2, -1, 1)
        worst_deg = max(worst_deg, math.degrees(math.acos(cos)))
    print(f"URDF vs piper_sdk over 500 poses: {worst_mm:.4f} mm, {worst_deg:.5f} deg")
    assert worst_mm < 0.5 and worst_deg < 0.1
    # the documented home: flange at (56.128, 0, 213.266) mm, pitch 85 degrees
    np.testing.assert_allclose(fk(urdf, np.zeros(6))[:3, 3] * 1000, [56.128, 0, 213.266], atol=0.01)


def test_urdf_is_valid_and_carries_the_published_numbers(urdf):
    assert urdf.validate()
    assert urdf.actuated_joint_names == [f"joint{i}" for i in range(1, 7)] + ["finger_left_joint"]
    for i, (lo, hi) in enumerate(LIMITS, start=1):
        lim = urdf.joint_map[f"joint{i}"].limit
        assert (lim.lower, lim.upper, lim.velocity) == (lo, hi, 3.0)
    for name in ("finger_left_joint", "finger_right_joint"):
        j = urdf.joint_map[name]
        assert j.type == "prismatic" and (j.limit.lower, j.limit.upper) == (0.0, 0.035)
    assert urdf.joint_map["finger_right_joint"].mimic.joint == "finger_left_joint"
    masses = {name: link.inertial.mass for name, link in urdf.link_map.items() if link.inertial is not None}
    assert masses == pytest.approx(MASS)
    assert sum(masses.values()) == pytest.approx(4.17 + 0.457, abs=0.01)  # arm about 4.2 kg, gripper about 0.45
    for name, link in urdf.link_map.items():
        if link.inertial is not None:
            assert np.all(np.linalg.eigvalsh(link.inertial.inertia) > 0), name
    # tcp between the fingertips, 0.145 m along the flange z axis; fingers mirrored about it
    np.testing.assert_allclose(urdf.get_transform("tcp", "link6")[:3, 3], [0, 0, 0.145])
    urdf.update_cfg(np.concatenate([np.zeros(6), [0.02]]))
    left, right = urdf.get_transform("finger_left", "link6")[:3, 3], urdf.get_transform("finger_right", "link6")[:3, 3]
    np.testing.assert_allclose(left, right * [1, -1, 1])
    np.testing.assert_allclose(left[1], 0.02)
    scene = yourdfpy.URDF.load(str(URDF), build_scene_graph=True, load_meshes=True).scene
    triangles = sum(len(g.faces) for g in scene.geometry.values())
    print(f"visual triangles: {triangles}")
    assert 0 < triangles < 20000


def test_urdf_file_is_what_the_generator_writes():
    assert URDF.read_text() == build(), "edit robots/piper/build_urdf.py and re-run it; do not edit piper.urdf"


# ---- in simulation -------------------------------------------------------------------------------------------
from mani_skill.envs.sapien_env import BaseEnv  # noqa: E402
from mani_skill.utils.building.ground import build_ground  # noqa: E402
from mani_skill.utils.registration import register_env  # noqa: E402

from robots.piper import FINGER_OPEN  # noqa: E402

#: the tcp where READY_QPOS has it (0.1 m above the base at x = 0.3 m) but pointing straight down (joint5 2.9 mrad
#: from its limit), so the test cube sits square between the fingers (READY_QPOS leans the tool 3 deg)
DOWN_QPOS = np.array([0.0, 1.6369, -1.1959, 0.0, 1.2171, 0.0])

CUBE = 0.03


@register_env("PiperCubeTest-v1", max_episode_steps=1000)
class PiperCubeTest(BaseEnv):
    """A 3 cm cube on a pedestal, centred between the open fingers of the PIPER in its rest pose."""

    SUPPORTED_ROBOTS = ["piper"]
    SUPPORTED_REWARD_MODES = ["none"]

    def __init__(self, *args, **kwargs):
        super().__init__(*args, robot_uids="piper", **kwargs)

    def _load_agent(self, options):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options):
        build_ground(self.scene)
        tcp = self.tcp_rest
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=[0.04, 0.04, (tcp[2] - CUBE / 2) / 2])
        b.add_box_visual(half_size=[0.04, 0.04, (tcp[2] - CUBE / 2) / 2])
        self.pedestal = b.build_kinematic(name="pedestal")
        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=[CUBE / 2] * 3, density=500)
        b.add_box_visual(half_size=[CUBE / 2] * 3, material=sapien.render.RenderMaterial(base_color=[1, 0, 0, 1]))
        self.cube = b.build(name="cube")

    @property
    def tcp_rest(self):
        u = yourdfpy.URDF.load(str(URDF))
        return fk(u, DOWN_QPOS, "tcp")[:3, 3]

    def _initialize_episode(self, env_idx, options):
        tcp = self.tcp_rest
        self.agent.robot.set_qpos(torch.tensor(np.concatenate([DOWN_QPOS, [FINGER_OPEN] * 2]), dtype=torch.float32))
        self.pedestal.set_pose(sapien.Pose([tcp[0], tcp[1], (tcp[2] - CUBE / 2) / 2]))
        self.cube.set_pose(sapien.Pose(tcp.tolist()))

    def evaluate(self):
        return {}

    def _get_obs_extra(self, info):
        return {}


@pytest.fixture(scope="module")
def cube_env():
    env = gym.make("PiperCubeTest-v1", control_mode="pd_joint_pos", obs_mode="state")
    env.reset(seed=0)
    yield env.unwrapped
    env.close()


def self_contacts(env):
    """(link a, link b, min separation, total impulse) of every contact the robot has."""
    robot_links = {link.name for link in env.agent.robot.links}
    out = []
    for c in env.scene.px.get_contacts():
        names = (c.bodies[0].entity.name, c.bodies[1].entity.name)
        if robot_links & set(names):
            out.append((*names, min(p.separation for p in c.points), sum(np.linalg.norm(p.impulse) for p in c.points)))
    return out


def test_maniskill_loads_the_agent_and_the_rest_pose_is_collision_free(cube_env, urdf):
    env = cube_env
    for _ in range(10):  # hold the rest pose
        env.step(np.concatenate([DOWN_QPOS, [FINGER_OPEN]]))
    q = env.agent.robot.get_qpos()[0].numpy()
    np.testing.assert_allclose(q[:6], DOWN_QPOS, atol=2e-3)
    # the simulated tcp is the URDF's tcp
    np.testing.assert_allclose(env.agent.tcp_pose.p[0].numpy(), fk(urdf, q[:6], "tcp", q[6])[:3, 3], atol=1e-3)
    contacts = [c for c in self_contacts(env) if not any(n.endswith(("cube", "pedestal")) for n in c[:2])]
    assert all(sep > 0 and impulse == 0 for *_, sep, impulse in contacts), contacts
    assert env.agent.robot.links_map["camera_link"] is not None
    assert len(env.agent.controller.configs) == 2 and env.action_space.shape == (7,)


def test_gripper_closes_on_a_3cm_cube_and_holds_it_while_lifting(cube_env, urdf):
    env = cube_env
    env.reset(seed=0)
    start = env.cube.pose.p[0].numpy().copy()
    for _ in range(15):  # close: per-finger target below zero keeps a squeezing force on the cube
        env.step(np.concatenate([DOWN_QPOS, [-0.005]]))
    fingers = env.agent.robot.get_qpos()[0, 6:].numpy()
    np.testing.assert_allclose(fingers, CUBE / 2, atol=2e-3)  # stopped by the cube, not closed through it
    assert bool(env.agent.is_grasping(env.cube)[0])

    target = fk(urdf, DOWN_QPOS, "tcp")[:3, 3] + [0, 0, 0.1]
    sol = least_squares(lambda q: fk(urdf, q, "tcp")[:3, 3] - target, DOWN_QPOS, bounds=np.array(LIMITS).T)
    for s in np.linspace(0, 1, 40):  # lift 10 cm in 2 s
        env.step(np.concatenate([(1 - s) * DOWN_QPOS + s * sol.x, [-0.005]]))
    for _ in range(20):
        env.step(np.concatenate([sol.x, [-0.005]]))
    cube, tcp = env.cube.pose.p[0].numpy(), env.agent.tcp_pose.p[0].numpy()
    assert cube[2] > start[2] + 0.08, (start, cube)
    assert np.linalg.norm(cube - tcp) < 0.01
    assert bool(env.agent.is_grasping(env.cube)[0])
