"""A scripted source of raw MimicGen-layout files for tests/test_mimicgen.py: pick-and-place demos on robosuite's
built-in Stack with delta OSC actions, turning and tilting the gripper on the way, so that rotations are exercised."""

import json
from pathlib import Path

import h5py
import numpy as np
import robosuite
import robosuite.utils.transform_utils as T

STACK_ENV_KWARGS = {"robots": ["Panda"], "control_freq": 20, "reward_shaping": False,
                    "controller_configs": {"type": "OSC_POSE", "input_max": 1, "input_min": -1,
                                           "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
                                           "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5], "kp": 150,
                                           "damping_ratio": 1, "impedance_mode": "fixed", "kp_limits": [0, 300],
                                           "damping_ratio_limits": [0, 10], "position_limits": None,
                                           "orientation_limits": None, "uncouple_pos_ori": True,
                                           "control_delta": True, "interpolation": None, "ramp_ratio": 0.2}}
TURN, TILT = np.radians(45), np.radians(15)  # while the cube is carried: turned about world z, tilted about x
ROT_TOL, MAX_ROT_STEP = np.radians(2), 0.15  # rad: a phase ends within ROT_TOL; the goal leads by at most this


def rotation(axis_angle) -> np.ndarray:
    return T.quat2mat(T.axisangle2quat(np.asarray(axis_angle, float)))


def _stack_phases(env, R0):
    """Pick cubeA, carry it turned and tilted, put it on cubeB level but turned:
    (target position fn and orientation, or None to hold still; gripper; position tolerance or hold steps)."""
    a = lambda: env.sim.data.body_xpos[env.cubeA_body_id].copy()  # noqa: E731
    b = lambda: env.sim.data.body_xpos[env.cubeB_body_id].copy()  # noqa: E731
    start = a()
    turned = rotation([0, 0, TURN]) @ R0
    carried = rotation([TILT, 0, 0]) @ turned
    return [(lambda: a() + [0, 0, 0.08], R0, -1, 0.01), (lambda: a() + [0, 0, 0.0], R0, -1, 0.006),
            (None, None, 1, 12), (lambda: start + [0, 0, 0.12], carried, 1, 0.015),
            (lambda: b() + [0, 0, 0.12], carried, 1, 0.01), (lambda: b() + [0, 0, 0.055], turned, 1, 0.006),
            (None, None, -1, 10)]


def _errors(target_pos, target_ori, obs) -> tuple[np.ndarray, np.ndarray]:
    """Position error and rotation error (axis-angle in the world frame) of the eef from the target."""
    rot = target_ori @ T.quat2mat(obs["robot0_eef_quat"]).T
    return target_pos - obs["robot0_eef_pos"], T.quat2axisangle(T.mat2quat(rot))


def write_scripted_stack(path: Path, seeds) -> int:
    """Scripted demos in MimicGen's raw layout (``data`` attrs env_args/total; ``data/demo_i`` attrs
    model_file/num_samples/seed; actions (T, 7), states, rewards, dones, obs/robot0_eef_pos and
    obs/robot0_eef_quat after each step). Only successful demos are written; returns how many."""
    env = robosuite.make("Stack", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                         ignore_done=True, **STACK_ENV_KWARGS)
    env_args = {"env_name": "Stack", "env_version": robosuite.__version__, "type": 1, "env_kwargs": STACK_ENV_KWARGS}
    kept = 0
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for seed in seeds:
            np.random.seed(seed)
            obs = env.reset()
            model_file = env.sim.model.get_xml()
            states, actions, eef_pos, eef_quat = [], [], [], []

            def step(action):
                states.append(env.sim.get_state().flatten())
                actions.append(action)
                obs, _, _, _ = env.step(action)
                eef_pos.append(obs["robot0_eef_pos"])
                eef_quat.append(obs["robot0_eef_quat"])
                return obs

            for target, ori, grip, tol in _stack_phases(env, T.quat2mat(obs["robot0_eef_quat"])):
                for k in range(200):
                    if target is None:
                        if k >= tol:
                            break
                        obs = step(np.r_[np.zeros(6), grip])  # hold: a zero rotation keeps the goal orientation
                        continue
                    pos_err, rot_err = _errors(target(), ori, obs)
                    if np.linalg.norm(pos_err) < tol and np.linalg.norm(rot_err) < ROT_TOL:
                        break
                    rot_step = rot_err * min(1.0, MAX_ROT_STEP / max(np.linalg.norm(rot_err), 1e-9))
                    obs = step(np.r_[np.clip(pos_err / 0.05 * 2, -1, 1), rot_step / 0.5, grip])
            for _ in range(10):  # let the stack settle
                obs = step(np.r_[np.zeros(6), -1])
            if not env._check_success():
                continue
            g = data.create_group(f"demo_{kept}")
            g.attrs["model_file"], g.attrs["num_samples"], g.attrs["seed"] = model_file, len(actions), seed
            g.create_dataset("actions", data=np.asarray(actions))
            g.create_dataset("states", data=np.asarray(states))
            g.create_dataset("rewards", data=np.zeros(len(actions)))
            g.create_dataset("dones", data=np.r_[np.zeros(len(actions) - 1), 1])
            g.create_dataset("obs/robot0_eef_pos", data=np.asarray(eef_pos))
            g.create_dataset("obs/robot0_eef_quat", data=np.asarray(eef_quat))  # xyzw, as robosuite reports it
            total += len(actions)
            kept += 1
        data.attrs["env_args"], data.attrs["total"] = json.dumps(env_args), total
    env.close()
    return kept
