"""The experts' orientation maths (pure numpy) and their grasps of objects lying on the board or the table (one
StackBlocks env; the whole experts run in test_collect and the benchmark)."""

import math

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.experts.geometry import align_axis, align_to, angle_deg, frame, rotation, turn_towards
from envs.experts.noise import ExecutionNoise
from envs.experts.grasps import GRASP_LEAN_DEG, lying_grasp, on_board
from envs.experts.planner import Planner
from envs.experts.skills import faces_down
from envs.experts.storing_toys import toy_grasp
from contract.actions import matrix_to_action
from contract.rotations import rot_z
from envs.tasks.common import actor_matrix, against_stop, set_actor
from envs.tasks.stack_blocks import StackBlocksEnv

BLOCK = StackBlocksEnv.BLOCK

UP = np.array([0.0, 0.0, 1.0])


def random_rotations(n: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    return q * np.linalg.det(q)[:, None, None]  # det +1


@pytest.mark.parametrize("k", [0, 1, 2])
def test_align_axis_is_the_smallest_turn_onto_the_direction(k):
    rng = np.random.default_rng(k)
    for R in random_rotations(20, k):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        out = align_axis(R, k, d)
        np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(out[:, k], d, atol=1e-12)
        # the turn from R is exactly the angle between its axis k and d: nothing more
        assert angle_deg((np.trace(out @ R.T) - 1) / 2) == pytest.approx(angle_deg(R[:, k] @ d), abs=1e-6)
    R = random_rotations(1, 9)[0]
    np.testing.assert_allclose(align_axis(R, k, -R[:, k])[:, k], -R[:, k], atol=1e-12)  # antiparallel
    np.testing.assert_allclose(align_axis(R, k, R[:, k]), R, atol=1e-12)  # already aligned


def test_faces_down_turns_a_steep_grasp_back_towards_vertical():
    """A block grasped along a 60 deg slope's normal: set down on the face nearest to up (its x, 30 deg from
    vertical on the board), the tool would be horizontal; faces_down puts first the face that stands the tool
    straight down, and every option keeps a face down."""
    slope = rotation(np.array([0.0, 1.0, 0.0]), -math.radians(60))  # the block's frame on the board
    tcp = frame(-slope[:, 2], slope[:, 1], np.zeros(3))  # tool along the normal, closing across the block
    block = np.eye(4)
    block[:3, :3] = slope
    in_hand = np.linalg.inv(tcp) @ block
    lean = lambda R: angle_deg(-(R @ np.linalg.inv(in_hand)[:3, :3])[:, 2] @ UP)
    nearest_up = align_to(slope, UP)
    assert lean(nearest_up) == pytest.approx(90, abs=1e-6)
    options = faces_down(UP)(nearest_up, in_hand)
    assert len(options) == 6 * 24
    assert lean(options[0]) == pytest.approx(0, abs=1e-6)
    for R in options:
        assert np.max(np.abs(R.T @ UP)) == pytest.approx(1.0, abs=1e-9)  # one of its axes is vertical


@pytest.fixture(scope="module")
def blocks_env():
    env = gym.make("StackBlocks-v1", obs_mode="state")
    yield env
    env.close()


def test_a_steep_grasp_turns_about_the_closing_axis_towards_vertical(blocks_env):
    """On a 60 deg board a block's normal would lean the tool 60 deg from vertical, at the edge of the PIPER's
    reach: the grasp turns the approach about the closing axis instead, so the fingers still close on two
    opposite faces of the block, with the tool leaning no more than GRASP_LEAN_DEG."""
    env = blocks_env
    for seed in range(3):
        env.reset(seed=seed, options={"slope_deg": 60.0})
        u = env.unwrapped
        up = u.base_pose.to_transformation_matrix()[:3, 2]
        block = actor_matrix(u.blocks[0])
        planner = Planner(env)
        assert on_board(planner, block[:3, 3])
        T, approach, joints = lying_grasp(planner, u.blocks[0], [BLOCK / 2] * 3)
        assert joints is not None
        assert angle_deg(approach @ up) <= GRASP_LEAN_DEG + 1e-6
        np.testing.assert_allclose(T[:3, 2], -approach, atol=1e-12)
        assert max(abs(T[:3, 1] @ block[:3, j]) for j in (0, 1)) == pytest.approx(1.0, abs=1e-6)  # float32 poses
        # the planned approach ends at the grasp: forward kinematics of its last joints
        reached = u.base_pose.to_transformation_matrix() @ u.ik.forward(joints[-1])
        np.testing.assert_allclose(reached[:3, 3], T[:3, 3], atol=2e-3)


def test_a_block_on_the_table_is_grasped_from_straight_above(blocks_env):
    env = blocks_env
    env.reset(seed=0, options={"slope_deg": 50.0})
    u = env.unwrapped
    base = u.base_pose.to_transformation_matrix()
    set_actor(u, u.blocks[0], [0.22, 0.15, BLOCK / 2 + 1e-3], rot_z(0.4))
    T_hold = u.tcp_matrix()
    for _ in range(5):
        env.step(np.concatenate([T_hold[:3, 3], T_hold[:3, 0], T_hold[:3, 1], [0.035]]))
    block = actor_matrix(u.blocks[0])
    planner = Planner(env)
    assert not on_board(planner, block[:3, 3])
    T, approach, joints = lying_grasp(planner, u.blocks[0], [BLOCK / 2] * 3)
    assert joints is not None and angle_deg(approach @ base[:3, 2]) < 1e-6
    np.testing.assert_allclose(T[:3, 3], block[:3, 3] + 0.006 * base[:3, 2], atol=1e-6)  # float32 poses


def test_turn_towards_goes_the_given_share_of_the_way():
    A, B = random_rotations(2, 4)
    for share in (0.0, 0.25, 0.5, 1.0):
        R = turn_towards(A, B, share)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        whole = angle_deg((np.trace(B @ A.T) - 1) / 2)
        assert angle_deg((np.trace(R @ A.T) - 1) / 2) == pytest.approx(share * whole, abs=1e-5)  # deg; acos near 1
        assert angle_deg((np.trace(B @ R.T) - 1) / 2) == pytest.approx((1 - share) * whole, abs=1e-5)
    np.testing.assert_allclose(turn_towards(A, B, 1.0), B, atol=1e-12)


def test_the_toy_is_closed_on_along_its_body_where_across_runs_down_a_steep_board():
    """Across the toy's body is the grasp; where that axis runs down a 60 deg board the tool would have to lean
    60 deg, so the fingers close along the body (back to head) instead, the tool within GRASP_LEAN_DEG."""
    env = gym.make("StoringToys-v1", obs_mode="state")
    try:
        for spin, axis in ((0.0, 1), (math.pi / 2, 0)):
            env.reset(seed=0, options={"slope_deg": 60.0})
            u = env.unwrapped
            up = u.base_pose.to_transformation_matrix()[:3, 2]
            p = against_stop(u.slope_R, u.slope_p, u.TOY_CLEAR_OF_STOP, u.TOY_BODY[2], 0.0)
            set_actor(u, u.toy, p, u.slope_R @ rot_z(spin))
            toy = actor_matrix(u.toy)
            T, approach, joints = toy_grasp(Planner(env))
            assert abs(T[:3, 1] @ toy[:3, axis]) == pytest.approx(1.0, abs=1e-6), spin
            assert joints is not None and angle_deg(approach @ up) <= GRASP_LEAN_DEG + 1e-6
    finally:
        env.close()


def test_execution_noise_drifts_with_the_stated_spread_and_leaves_the_fingers():
    action = matrix_to_action(np.eye(4), 0.02).astype(np.float32)
    noise = ExecutionNoise(7, pos_sigma=0.006, rot_sigma_deg=3.0, tau=5.0)
    executed = np.array([noise(action) for _ in range(20000)])
    offsets = executed[:, :3] - action[:3]
    assert np.allclose(offsets.std(0), 0.006, rtol=0.1) and np.all(executed[:, 9] == action[9])
    lag1 = [np.corrcoef(offsets[:-1, k], offsets[1:, k])[0, 1] for k in range(3)]
    assert np.allclose(lag1, math.exp(-1 / 5.0), atol=0.03)  # a drift (Ornstein-Uhlenbeck), not white noise
    angles = np.degrees(np.arccos(np.clip(executed[:, 3], -1, 1)))  # column 1 against x: rotated by the offset
    assert 1.0 < angles.std() < 6.0
    again = ExecutionNoise(7, 0.006, 3.0, 5.0)
    np.testing.assert_array_equal(again(action), executed[0])  # seeded: the same file with any number of workers
    np.testing.assert_allclose(ExecutionNoise(7, 0.0, 0.0)(action), action, atol=1e-7)
    with pytest.raises(ValueError, match="pos_sigma"):
        ExecutionNoise(0, -0.001, 0.0)

