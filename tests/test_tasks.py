"""The four twin tasks: reset and step with the real renderer, the policy observation, success set by hand,
seeded resets. One environment per task, all in this process."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from envs.observation import N_TABLE, TABLE_BAND, WORKSPACE
from envs.tasks.common import actor_matrix, rot_y, rot_z, set_actor

TASKS = ["StoringToys-v1", "BottlePlace-v1", "StackBlocks-v1", "Assembly-v1"]


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    e = gym.make(request.param)
    yield e
    e.close()


def hold_still(env, steps=15):
    """Step with the arm holding its pose, gripper open, until things settle; returns the last info."""
    T = env.unwrapped.tcp_matrix()
    action = np.concatenate([T[:3, 3], T[:3, 0], T[:3, 1], [0.035]])
    for _ in range(steps):
        _, _, _, _, info = env.step(action)
    return info


def table_xy(env, p_world):
    return (np.linalg.inv(env.unwrapped.base_pose.to_transformation_matrix()) @ np.r_[p_world, 1.0])[:3]


def solve_by_hand(env) -> None:
    """Put the task's objects in a state that satisfies its goal (table frame)."""
    u = env.unwrapped
    name = u.spec.id
    if name == "StackBlocks-v1":
        set_actor(u, u.blocks[0], [0.22, 0.15, u.BLOCK / 2 + 1e-3], np.eye(3))
        set_actor(u, u.blocks[1], [0.22, 0.15, 1.5 * u.BLOCK + 2e-3], rot_z(0.3))
    elif name == "StoringToys-v1":
        set_actor(u, u.toy, u.bowl_p + [0, 0, u.BOWL_FLOOR + u.TOY_BODY[2] + 1e-3], rot_z(1.0))
    elif name == "BottlePlace-v1":
        set_actor(u, u.bottle, u.mat_p + [0, 0, 2 * u.MAT_HALF[2] + u.BODY_HALF + 1e-3], rot_z(0.5))
    elif name == "Assembly-v1":
        for peg_name, peg in u.pegs.items():
            slot = table_xy(u, u.slot_matrix(peg_name)[:3, 3])
            set_actor(u, peg, slot + [0, 0, u.PEG_HALF_H + 1e-3], rot_z(u.board_yaw))


def test_observation_is_the_policys_and_inside_the_workspace(env):
    obs, _ = env.reset(seed=3)
    assert obs["point_cloud"].shape == (1, 1024, 6) and obs["robot0_eye_in_hand_image"].shape == (1, 84, 84, 3)
    cloud = obs["point_cloud"][0].numpy()
    assert np.isfinite(cloud).all()
    lo, hi = WORKSPACE
    scene, table = cloud[:-N_TABLE, :3], cloud[-N_TABLE:, :3]  # the scene above the table, then its plane
    assert (scene >= lo - 1e-6).all() and (scene <= hi + 1e-6).all()
    assert (np.abs(table[:, 2]) <= TABLE_BAND + 1e-6).all()
    # real samples, not one point repeated: every scene pixel the 160x120 head camera sees without the robot
    # (227-521 on seed 3 of the four tasks) is in the cloud, the rest are repeats
    assert len(np.unique(scene.round(4), axis=0)) > 200
    obs, reward, terminated, truncated, info = env.step(env.unwrapped.tcp_matrix()[:3, [3, 0, 1]].T.reshape(-1).tolist() + [0.03])
    assert obs["robot0_eef_pos"].shape == (1, 3) and not bool(info["success"][0])


def test_success_is_false_at_reset_and_true_when_solved_by_hand(env):
    env.reset(seed=5)
    assert not bool(env.unwrapped.evaluate()["success"][0])
    solve_by_hand(env)
    assert bool(hold_still(env)["success"][0])


def test_seeded_resets_repeat(env):
    a, _ = env.reset(seed=21)
    hold_still(env, 2)
    b, _ = env.reset(seed=21)
    c, _ = env.reset(seed=22)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["point_cloud"], c["point_cloud"])


def test_bottle_upside_down_on_the_mat_fails():
    env = gym.make("BottlePlace-v1", obs_mode="state")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        cap_top = u.PARTS[-1][1] + u.PARTS[-1][2]
        set_actor(u, u.bottle, u.mat_p + [0, 0, 2 * u.MAT_HALF[2] + cap_top + 1e-3], rot_y(math.pi))
        info = hold_still(env, 10)
        bottom, axis = u.bottom_on_mat()
        assert axis[2] < -0.95 and not bool(info["success"][0])  # it stands on its cap: not upright
        set_actor(u, u.bottle, u.mat_p + [0, 0, 2 * u.MAT_HALF[2] + u.BODY_HALF + 1e-3], np.eye(3))
        assert bool(hold_still(env, 10)["success"][0])
    finally:
        env.close()


def test_assembly_needs_both_pegs_in_their_own_slots():
    env = gym.make("Assembly-v1", obs_mode="state")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        slot = table_xy(u, u.slot_matrix("cylinder")[:3, 3])
        set_actor(u, u.pegs["cylinder"], slot + [0, 0, u.PEG_HALF_H + 1e-3], np.eye(3))
        info = hold_still(env, 10)
        assert int(info["inserted"][0]) == 1 and not bool(info["success"][0])
        # the cuboid in the round slot does not count (it does not fit: it rests on the rim)
        set_actor(u, u.pegs["cylinder"], [0.2, 0.2, u.PEG_HALF_H + 1e-3], np.eye(3))
        set_actor(u, u.pegs["cuboid"], slot + [0, 0, 0.05], rot_z(u.board_yaw))
        info = hold_still(env, 15)
        assert int(info["inserted"][0]) == 0
        assert actor_matrix(u.pegs["cuboid"])[2, 3] > 0.025  # held up by the round slot's rim
    finally:
        env.close()


@pytest.mark.parametrize("task", ["StoringToys-v1", "StackBlocks-v1"])
def test_objects_stay_put_on_the_steepest_board(task):
    """The paper's slopes go up to 60 deg: whatever its spin, an object left alone stays where it was put on the
    board (it neither slides nor tumbles off it), so the expert and the policy find it there."""
    env = gym.make(task, obs_mode="state")
    try:
        for seed in range(6):  # six spins about the board's normal
            env.reset(seed=seed, options={"slope_deg": 60.0})
            u = env.unwrapped
            assert math.isclose(math.degrees(u.slope_angle), 60.0)
            objects = u.blocks if task == "StackBlocks-v1" else [u.toy]
            start = [actor_matrix(o)[:3, 3] for o in objects]
            hold_still(env, 20)
            moved = [np.linalg.norm(actor_matrix(o)[:3, 3] - p) for o, p in zip(objects, start)]
            assert max(moved) < 0.006, (seed, moved)
        with pytest.raises(ValueError, match="slope_deg"):
            env.reset(seed=0, options={"slope_deg": 90.0})
    finally:
        env.close()
