"""MimicGen / robomimic datasets in robosuite: conversion to the policy's training data, and evaluation.

    e3flow mimicgen-convert IN.hdf5 OUT.hdf5 [--cameras agentview] [--n-demos N]

Conversion replays each demo's recorded simulator states in robosuite (the env rebuilt from the file's
``env_args`` and each demo's ``model_file``), renders RGB-D, builds ``point_cloud`` (1024, 6) in the world frame
(metric depth, the cameras' intrinsics and poses, workspace crop, FPS with colour: envs/observation.py's
function), takes the 84x84 eye-in-hand image, and turns the delta OSC actions into absolute 10-D actions
[goal position, goal rotation columns 1 and 2, gripper] read from the OSC controller after it takes the delta
action in the recorded state. Output: the twin's layout (envs/collect.py), so e3flow/dataset.py reads it unchanged;
finished demos are kept under OUT.parts/ (resumable), OUT is written atomically.

Evaluation (``evaluate_robosuite``) builds the env from the same ``env_args`` with absolute OSC control
(``control_delta=False``) and runs the twin's protocol: fixed seeds, stop on success.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from contract.actions import action_to_matrix
from contract.observation import OBS_KEYS, to_policy_obs
from envs.collect import atomic_savez, check_output_path, write_dataset
from envs.observation import fuse_point_cloud

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display (Mesa llvmpipe on a CPU)
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

HAND = "robot0_eye_in_hand"
CLOUD_RES = 128  # px, the cloud cameras' render size (the eye-in-hand camera renders at 84)
TABLE_HALF, TOP_MARGIN, HEIGHT = 0.3, 0.01, 0.6  # m: crop around the table centre, above its top


def make_env(env_args: dict, absolute: bool, cameras=("agentview",)):
    """robosuite env from a robomimic ``env_args`` (JSON dict), with cameras for the cloud and the wrist image."""
    import robosuite  # the optional mimicgen extra (robosuite, mujoco): imported only where an env is made

    kwargs = dict(env_args["env_kwargs"])
    controller = dict(kwargs.get("controller_configs") or {})
    if controller.get("type") != "OSC_POSE":
        raise ValueError(f"env_args: controller {controller.get('type')!r}, the converter needs OSC_POSE")
    kwargs["controller_configs"] = {**controller, "control_delta": not absolute}
    names = [*cameras, HAND]
    kwargs.update(has_renderer=False, has_offscreen_renderer=True, use_camera_obs=True, camera_names=names,
                  camera_depths=True, camera_heights=[CLOUD_RES] * len(cameras) + [84],
                  camera_widths=[CLOUD_RES] * len(cameras) + [84], ignore_done=True, reward_shaping=False)
    for k in ("camera_depth", "camera_height", "camera_width", "render_camera"):
        kwargs.pop(k, None)
    return robosuite.make(env_args["env_name"], **kwargs)


def camera_view(env, obs: dict, camera: str):
    """(rgb, depth in mm, K, cam_to_world of the OpenCV camera frame) for one robosuite camera."""
    model, data = env.sim.model, env.sim.data
    cid = model.camera_name2id(camera)
    rgb = obs[f"{camera}_image"][::-1]  # MuJoCo renders bottom-up
    d = obs[f"{camera}_depth"][::-1, :, 0]
    extent = model.stat.extent
    near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
    z = near / (1.0 - d * (1.0 - near / far))  # the depth buffer -> metres
    H, W = d.shape
    f = 0.5 * H / math.tan(math.radians(model.cam_fovy[cid]) / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.asarray(data.cam_xmat[cid]).reshape(3, 3), data.cam_xpos[cid]
    return rgb, z * 1000.0, K, pose @ np.diag([1.0, -1.0, -1.0, 1.0])  # MuJoCo cameras look along -z, y up


def workspace(env) -> tuple[np.ndarray, np.ndarray]:
    centre = np.asarray(getattr(env, "table_offset", [0, 0, 0.8]), float)
    return (centre + [-TABLE_HALF, -TABLE_HALF, TOP_MARGIN], centre + [TABLE_HALF, TABLE_HALF, HEIGHT])


def observation(env, obs: dict, cameras) -> dict:
    """robosuite observation -> the policy's (same keys and shapes as the twin's)."""
    cloud = fuse_point_cloud([camera_view(env, obs, c) for c in cameras], workspace(env))
    return {"point_cloud": cloud, "robot0_eye_in_hand_image": np.ascontiguousarray(obs[f"{HAND}_image"][::-1]),
            "robot0_eef_pos": obs["robot0_eef_pos"].astype(np.float32),
            "robot0_eef_quat": obs["robot0_eef_quat"].astype(np.float32),  # xyzw, as robosuite reports it
            "robot0_gripper_qpos": obs["robot0_gripper_qpos"].astype(np.float32)}


def reset_to(env, model_file: str, state: np.ndarray) -> None:
    """robomimic's reset_to: the demo's own MJCF, then its simulator state."""
    env.reset()
    env.reset_from_xml_string(env.edit_model_xml(model_file))
    env.sim.reset()
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


def absolute_action(env, delta: np.ndarray) -> np.ndarray:
    """The OSC controller's goal after it takes ``delta`` (7,) in the current state -> 10-D absolute action.

    The controller keeps its goal orientation between steps whose rotation delta is zero, as it did while the
    demo was recorded, so the goals are chained from the demo's first state (see ``convert_demo``)."""
    robot = env.robots[0]
    robot.controller.update(force=True)  # read the state just set, not the one of its last run
    robot.control(np.asarray(delta, float), policy_step=True)
    R = np.asarray(robot.controller.goal_ori).reshape(3, 3)
    return np.concatenate([robot.controller.goal_pos, R[:, 0], R[:, 1], [delta[-1]]]).astype(np.float32)


def to_robosuite_action(action10: np.ndarray) -> np.ndarray:
    """10-D absolute action -> robosuite's absolute OSC input [position, axis-angle, gripper], converted with
    robosuite's own transform utilities (the ones its controller decodes with)."""
    import robosuite.utils.transform_utils as T  # the optional mimicgen extra, as in make_env

    R = action_to_matrix(torch.as_tensor(action10, dtype=torch.float64)).numpy()[:3, :3]
    return np.concatenate([action10[:3], T.quat2axisangle(T.mat2quat(R)), [action10[9]]])


def convert_demo(env, model_file: str, states: np.ndarray, actions: np.ndarray, cameras) -> dict:
    """One demo -> arrays of the training layout."""
    frames = {k: [] for k in OBS_KEYS}
    absolute = []
    reset_to(env, model_file, states[0])
    env.robots[0].controller.update(force=True)
    env.robots[0].controller.reset_goal()  # as at the recording's reset: hold the first state's pose
    for t in range(len(actions)):
        env.sim.set_state_from_flattened(states[t])
        env.sim.forward()
        obs = env._get_observations(force_update=True)
        for k, v in observation(env, obs, cameras).items():
            frames[k].append(v)
        absolute.append(absolute_action(env, actions[t]))
    return {"actions": np.stack(absolute), **{k: np.stack(v) for k, v in frames.items()}}


def convert(inp: Path, out: Path, cameras=("agentview",), n_demos: int | None = None) -> dict:
    inp, out = Path(inp), Path(out)
    if not inp.is_file():
        raise SystemExit(f"{inp}: no such file")
    check_output_path(out)
    with h5py.File(inp) as f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise SystemExit(f"{inp}: not a robomimic/MimicGen file (no data group with env_args)")
        env_args = json.loads(f["data"].attrs["env_args"])
        names = sorted(f["data"], key=lambda s: int(s.split("_")[-1]))[:n_demos]
        for name in names:
            for key in ("states", "actions"):
                if key not in f["data"][name]:
                    raise SystemExit(f"{inp}: data/{name} has no {key!r}")
            if "model_file" not in f["data"][name].attrs:
                raise SystemExit(f"{inp}: data/{name} has no model_file attribute")
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(exist_ok=True)
    env = make_env(env_args, absolute=False, cameras=cameras)
    with h5py.File(inp) as f:
        for name in tqdm(names, desc=f"convert {inp.name}", unit="demo"):
            part = parts / f"{name}.npz"
            if part.is_file():
                continue  # done by an earlier, interrupted run
            g = f["data"][name]
            atomic_savez(part, **convert_demo(env, g.attrs["model_file"], g["states"][:], g["actions"][:], cameras))
    env.close()
    meta = {**env_args, "converted_by": "e3flow mimicgen-convert", "cameras": list(cameras),
            "action": "10-D absolute OSC goal: position, rotation column 1, column 2, gripper (-1 open, 1 closed)"}
    write_dataset(out, [({"source_demo": n}, parts / f"{n}.npz") for n in names], len(names), meta)
    shutil.rmtree(parts)
    return {"out": str(out), "demos": len(names)}


def evaluate_robosuite(policy, env_args: dict, episodes: int, cameras=("agentview",), max_steps: int = 400,
                       seed0: int = 100000) -> dict:
    """Absolute-OSC rollouts from fixed seeds, stopping on success; the policy's per-chunk actions in order."""
    env = make_env(env_args, absolute=True, cameras=cameras)
    results = []
    for ep in range(episodes):
        np.random.seed(seed0 + ep)  # robosuite's placement samplers draw from numpy's global RNG
        obs = env.reset()
        policy.reset()
        success, steps = False, 0
        while steps < max_steps and not success:
            o = {k: torch.from_numpy(v)[None] for k, v in observation(env, obs, cameras).items()}
            action = policy.select_action(to_policy_obs(o))[0].double().numpy()
            obs, _, _, _ = env.step(to_robosuite_action(action))
            steps += 1
            success = bool(env._check_success())
        results.append({"seed": seed0 + ep, "success": success, "steps": steps})
    env.close()
    return {"episodes": episodes, "success_rate": float(np.mean([r["success"] for r in results])),
            "episodes_detail": results}

