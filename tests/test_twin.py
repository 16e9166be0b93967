"""The twin tasks: gym.make with no arguments on a CPU machine, observations, seeded resets, tilt, pose actions."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from envs.observation import N_TABLE, TABLE_BAND, build_point_cloud, depth_to_points, hand_image
from robots.piper.smoothing import JointLimits


@pytest.fixture(scope="module")
def env():
    e = gym.make("StackBlocks-v1")
    yield e
    e.close()


def test_make_without_arguments_gives_the_policy_observation(env):
    obs, _ = env.reset(seed=0)
    shapes = {k: (tuple(v.shape), v.dtype) for k, v in obs.items()}
    assert shapes == {"point_cloud": ((1, 1024, 6), torch.float32),
                      "robot0_eye_in_hand_image": ((1, 84, 84, 3), torch.uint8),
                      "robot0_eef_pos": ((1, 3), torch.float32), "robot0_eef_quat": ((1, 4), torch.float32),
                      "robot0_gripper_qpos": ((1, 2), torch.float32),
                      "head_image": ((1, 84, 84, 3), torch.uint8)}
    cloud = obs["point_cloud"][0].numpy()
    assert cloud[:-N_TABLE, 2].min() >= 0.004 - 1e-6  # the scene: cropped above the table top
    assert np.abs(cloud[-N_TABLE:, 2]).max() <= TABLE_BAND + 1e-6  # ... and a few points of the table's plane
    assert 0.0 <= cloud[:, 3:].min() and cloud[:, 3:].max() <= 1.0
    blue = (cloud[:, 5] > cloud[:, 3] + 0.2) & (cloud[:, 5] > cloud[:, 4] + 0.1)
    red = (cloud[:, 3] > cloud[:, 4] + 0.3) & (cloud[:, 3] > cloud[:, 5] + 0.3)
    assert blue.sum() > 20 and red.sum() > 5  # the slope and the red block are in view
    assert obs["robot0_eye_in_hand_image"].float().std() > 5
    head = obs["head_image"][0].numpy().astype(int)
    assert ((head[..., 2] > head[..., 0] + 50) & (head[..., 2] > head[..., 1] + 20)).sum() > 50  # the blue slope
    np.testing.assert_allclose(obs["robot0_gripper_qpos"][0].numpy(), [0.035, 0.035], atol=1e-3)


def test_seeded_resets_are_exactly_reproducible(env):
    a, _ = env.reset(seed=7)
    env.step(env.unwrapped.tcp_matrix()[:3, [3, 0, 1]].T.reshape(-1).tolist() + [0.02])
    b, _ = env.reset(seed=7)
    c, _ = env.reset(seed=8)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["point_cloud"], c["point_cloud"])


def test_pose_actions_move_the_tcp_there(env):
    env.reset(seed=1)
    u = env.unwrapped
    T = u.tcp_matrix()
    target = np.array([0.28, 0.22, 0.08])  # clear of the slope and the blocks
    action = np.concatenate([target, T[:3, 0], T[:3, 1], [0.01]])
    for s in np.linspace(0, 1, 12)[1:]:  # small steps, as a policy's chunk moves
        obs, *_ = env.step(np.concatenate([(1 - s) * T[:3, 3] + s * target, action[3:]]))
    for _ in range(15):
        obs, *_ = env.step(action)
    np.testing.assert_allclose(obs["robot0_eef_pos"][0].numpy(), target, atol=3e-3)
    np.testing.assert_allclose(obs["robot0_gripper_qpos"][0].numpy(), [0.01, 0.01], atol=2e-3)
    assert u.ik_failures == []
    far = action.copy()
    far[:3] = [1.5, 0, 0.5]
    env.step(far)
    assert u.ik_failures and "unreachable" in u.ik_failures[-1][1]  # reported, and the arm holds still
    assert u.ik_held == [u.ik_failures[-1][0]] and u.ik_projected == []
    np.testing.assert_allclose(u.tcp_matrix()[:3, 3], target, atol=3e-3)
    with pytest.raises(ValueError, match="10 values"):
        env.step(np.zeros(7))


def test_a_pose_action_out_of_reach_moves_the_arm_to_the_nearest_reachable_pose(env):
    """3 cm past the edge of reach (this orientation; the IK misses it by 12 mm, which the twin used to hold on):
    projected onto the nearest reachable pose, 2 mm / 2 deg off, and the arm goes there."""
    env.reset(seed=1)
    u = env.unwrapped
    T = u.tcp_matrix()
    start, edge, beyond = np.array([0.28, 0.22, 0.08]), np.array([0.28, 0.2757, 0.08]), np.array([0.28, 0.3057, 0.08])
    for s in np.linspace(0, 1, 12)[1:]:
        env.step(np.concatenate([(1 - s) * T[:3, 3] + s * start, T[:3, 0], T[:3, 1], [0.03]]))
    n = len(u.ik_failures)
    for _ in range(12):
        obs, *_ = env.step(np.concatenate([beyond, T[:3, 0], T[:3, 1], [0.03]]))
    assert len(u.ik_failures) - n == len(u.ik_projected) >= 10 and u.ik_held == []
    pos, rot = np.array(u.ik_projection_errors).T
    assert pos.max() < 5e-3 and rot.max() < np.radians(3)
    tcp = obs["robot0_eef_pos"][0].numpy()
    assert tcp[1] > edge[1] and np.linalg.norm(tcp - beyond) < 6e-3, tcp


def test_pose_actions_follow_the_deploy_smoother(env, monkeypatch):
    """A pose far from the arm is not jumped to: IK -> ruckig at 200 Hz sets every physics step's drive target."""
    env.reset(seed=2)
    u = env.unwrapped
    arm = u.agent.controller.controllers["arm"]
    sent = []
    original = arm.set_drive_targets
    monkeypatch.setattr(arm, "set_drive_targets", lambda q: (sent.append(q[0].numpy().astype(float)), original(q)))
    T = u.tcp_matrix()
    action = np.concatenate([T[:3, 3] + [0.0, 0.15, -0.05], T[:3, 0], T[:3, 1], [0.03]])
    q0 = u.agent.robot.get_qpos()[0, :6].numpy().astype(float)
    for _ in range(20):
        env.step(action)
    per_step = [np.stack(sent[i + 1 : i + 11]) for i in range(0, len(sent), 11)]  # set_action's target, 10 ticks
    assert len(per_step) == 20 and all(len(p) == 10 for p in per_step)
    q = np.concatenate([q0[None], *per_step])
    lim = JointLimits()
    dt = 1 / 100
    assert np.abs(np.diff(q, axis=0)).max(0).max() <= lim.velocity.max() * dt + 1e-6
    assert np.abs(np.diff(q, 2, axis=0)).max() <= lim.acceleration.max() * dt**2 * 1.01 + 1e-6
    far = np.abs(u._joint_target - q0).max()
    assert far > 0.3 and np.abs(per_step[0][-1] - q0).max() < 0.5 * far  # not reached within one step
    np.testing.assert_allclose(per_step[-1][-1], u._joint_target, atol=1e-6)  # ... but arrives and rests
    with pytest.raises(ValueError, match=r"\(20, 6\)"):
        u.follow_ticks(np.zeros((10, 6)))


def test_non_finite_and_degenerate_pose_actions_are_errors_naming_the_step(env):
    env.reset(seed=0)
    T = env.unwrapped.tcp_matrix()
    good = np.concatenate([T[:3, 3], T[:3, 0], T[:3, 1], [0.03]]).astype(np.float32)
    env.step(good)
    for bad, what in [(np.zeros(10), "zero or parallel"), (np.r_[good[:6], 2 * good[3:6], 0.03], "zero or parallel"),
                      (np.r_[np.nan, good[1:]], "not finite"), (np.r_[good[:9], np.inf], "not finite")]:
        with pytest.raises(ValueError, match=f"step 1: pose action 0 .*{what}"):
            env.step(bad.astype(np.float32))


def cloud_sources(u, obs):
    """Per cloud point, the segmentation id of the head pixel it came from; and those ids by name."""
    from scipy.spatial import cKDTree

    head = u._get_obs_sensor_data()["head_camera"]
    params = u.get_sensor_params()["head_camera"]
    w2c = np.eye(4)
    w2c[:3] = params["extrinsic_cv"][0].numpy()
    c2w = np.linalg.inv(w2c)
    pts = depth_to_points(head["depth"][0, ..., 0].numpy(), params["intrinsic_cv"][0].numpy()) @ c2w[:3, :3].T + c2w[:3, 3]
    seg = head["segmentation"][0, ..., 0].numpy().reshape(-1)
    ok = np.isfinite(pts).all(1)
    d, i = cKDTree(pts[ok]).query(obs["point_cloud"][0, :, :3].numpy())
    assert d.max() < 1e-5  # every cloud point is a head pixel's
    ids = {"robot": u.robot_seg_ids(), "blocks": [b._objs[0].per_scene_id for b in u.blocks],
           "table": [u.table._objs[0].per_scene_id]}
    return seg[ok][i], {k: np.asarray(v) for k, v in ids.items()}, seg


@pytest.mark.parametrize("tilt", [0.0, 15.0])
def test_the_cloud_leaves_the_robot_out_and_keeps_a_patch_of_the_table_plane(tilt):
    """Robot pixels (the head camera's segmentation) never reach the cloud; N_TABLE points lie on the table's
    plane, tilted with it; every block pixel in view is in the cloud. Tilted 15 deg, the world-frame crop used to
    lose the whole scene below z = 4 mm (all 1024 points were the robot's)."""
    e = gym.make("StackBlocks-v1", tilt_deg=tilt)
    try:
        obs, _ = e.reset(seed=100)
        u = e.unwrapped
        src, ids, seg = cloud_sources(u, obs)
        assert not np.isin(src, ids["robot"]).any() and np.isin(seg, ids["robot"]).sum() > 500  # in view, left out
        assert np.isin(src, ids["table"]).sum() == N_TABLE and np.isin(src[-N_TABLE:], ids["table"]).all()
        on_table = np.isin(seg, ids["blocks"]).sum()
        assert on_table > 50 and len(np.unique(obs["point_cloud"][0].numpy()[np.isin(src, ids["blocks"])], axis=0)) == on_table
        T = u.base_pose.to_transformation_matrix()
        z = ((obs["point_cloud"][0, :, :3].numpy() - T[:3, 3]) @ T[:3, :3])[:, 2]  # height above the tilted table
        assert np.abs(z[-N_TABLE:]).max() <= TABLE_BAND and z[:-N_TABLE].min() >= 0.004 - 1e-6
    finally:
        e.close()


def test_tilt_rotates_table_robot_and_objects():
    tilted = gym.make("StackBlocks-v1", tilt_deg=10.0)
    try:
        tilted.reset(seed=0)
        u = tilted.unwrapped
        R = u.agent.robot.pose.to_transformation_matrix()[0, :3, :3].numpy()
        np.testing.assert_allclose(np.degrees(np.arctan2(R[0, 2], R[2, 2])), 10.0, atol=1e-4)
        table_up = u.table.pose.to_transformation_matrix()[0, :3, 2].numpy()
        np.testing.assert_allclose(table_up, [np.sin(np.radians(10)), 0, np.cos(np.radians(10))], atol=1e-5)
    finally:
        tilted.close()


def test_observation_function_geometry():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 500, np.uint16)  # a wall 0.5 m in front of the camera
    depth[0, 0] = 0  # no return
    pts = depth_to_points(depth, K)
    assert np.isnan(pts[0]).all() and np.allclose(pts[1:, 2], 0.5)
    np.testing.assert_allclose(pts[24 * 64 + 32], [0, 0, 0.5])  # the principal point looks straight ahead
    # camera 1 m above the origin looking down (OpenCV frame: z forward = world -z)
    cam_to_world = np.array([[1, 0, 0, 0.1], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]], float)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 255
    cloud = build_point_cloud(rgb, depth, K, cam_to_world, workspace=(np.array([-1, -1, 0.0]), np.array([1, 1, 1.0])), n=64)
    assert cloud.shape == (64, 6) and np.allclose(cloud[:, 2], 0.5) and np.allclose(cloud[:, 3:], [1, 0, 0])
    with pytest.raises(ValueError, match="empty"):
        build_point_cloud(rgb, depth, K, cam_to_world, workspace=(np.array([5, 5, 5.0]), np.array([6, 6, 6.0])))
    assert hand_image(np.zeros((120, 160, 3), np.uint8)).shape == (84, 84, 3)
    drop = np.zeros((48, 64), bool)
    drop[:, :32] = True  # the left half of the image: gone
    cloud = build_point_cloud(rgb, depth, K, cam_to_world, workspace=(np.array([-1, -1, 0.0]), np.array([1, 1, 1.0])),
                              n=64, drop=drop)
    assert cloud[:, 0].min() >= 0.1 - 1e-6  # x = 0.1 + u-offset: only the right half's points
    with pytest.raises(ValueError, match="drop mask"):
        build_point_cloud(rgb, depth, K, cam_to_world, drop=drop[:10])


def test_cloud_turns_with_the_table_and_keeps_its_share_of_table_points():
    """A camera over a table (a plane 0.6 m below) with a box on it: the cloud has N_TABLE table points, and turning
    camera and table together by any rotation turns the cloud with them, point for point: the crop and the table
    band are taken in the table's frame (FPS depends on distances only)."""
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 600, np.uint16)
    depth[16:32, 24:40] = 560  # a box 4 cm high
    rgb = np.zeros((48, 64, 3), np.uint8)
    cam = np.array([[1, 0, 0, 0.3], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]], float)  # looking down at z = 0
    base = build_point_cloud(rgb, depth, K, cam, n=256)
    assert np.abs(base[-N_TABLE:, 2]).max() < 1e-6 and np.allclose(base[:-N_TABLE, 2], 0.04, atol=1e-6)
    from contract.rotations import rot_x, rot_y

    R = np.eye(4)
    R[:3, :3] = rot_y(0.26) @ rot_x(-0.4)
    R[:3, 3] = [0.05, -0.02, 0.1]
    turned = build_point_cloud(rgb, depth, K, R @ cam, n=256, table_pose=R)
    np.testing.assert_allclose(turned[:, :3], base[:, :3] @ R[:3, :3].T + R[:3, 3], atol=1e-5)
