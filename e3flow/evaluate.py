"""Evaluation on a twin task: fixed seeds (identical initial states for every method), chunked execution,
stop on success or at the task's step limit; success rate, mean episode length, inference latency, mp4 videos.

    e3flow eval --checkpoint runs/stack_blocks --episodes 50 [--tilt-deg 10]
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

EVAL_SEED = 100_000  # evaluation seeds start here, far from the demonstration seeds


def to_policy_obs(obs: dict) -> dict:
    """Twin observation (1, *) -> the policy's per-step observation (1, *): image float (1, 3, 84, 84) in [0, 1]."""
    out = {k: v.float() for k, v in obs.items() if k != "robot0_eye_in_hand_image"}
    out["robot0_eye_in_hand_image"] = obs["robot0_eye_in_hand_image"].permute(0, 3, 1, 2).float() / 255.0
    return out


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = 10) -> None:
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def evaluate(policy, env_id: str, episodes: int, out_dir: str | Path | None = None, record: int = 1,
             tilt_deg: float = 0.0, seed: int = EVAL_SEED, max_steps: int | None = None) -> dict:
    import gymnasium as gym

    import envs  # noqa: F401

    from mani_skill.utils.registration import REGISTERED_ENVS

    env = gym.make(env_id, tilt_deg=tilt_deg, render_mode="rgb_array" if record else None)
    limit = max_steps or REGISTERED_ENVS[env_id].max_episode_steps  # gym's spec does not carry ManiSkill's limit
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    policy.eval()
    results, latencies = [], []
    original = policy.predict_action

    def timed_predict(*args, **kwargs):
        out = original(*args, **kwargs)
        latencies.append(out["timing"]["total_ms"])
        return out

    policy.predict_action = timed_predict
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            policy.reset()
            frames, success, steps = [], False, 0
            while steps < limit:
                with torch.no_grad():
                    action = policy.select_action(to_policy_obs(obs))
                obs, _, terminated, truncated, info = env.step(action[0].cpu().numpy())
                steps += 1
                if out_dir is not None and i < record:
                    frames.append(env.render()[0].cpu().numpy())
                if bool(info["success"][0]):
                    success = True
                    break
                if bool(terminated) or bool(truncated):
                    break
            if frames:
                write_mp4(frames, out_dir / f"episode_{i:03d}.mp4")
            results.append({"seed": seed + i, "success": success, "steps": steps})
    finally:
        policy.predict_action = original
        env.close()
    summary = {"env_id": env_id, "episodes": episodes, "tilt_deg": tilt_deg,
               "success_rate": float(np.mean([r["success"] for r in results])) if results else 0.0,
               "mean_episode_length": float(np.mean([r["steps"] for r in results])) if results else 0.0,
               "latency_ms_per_chunk": float(np.median(latencies)) if latencies else None,
               "episodes_detail": results}
    if out_dir is not None:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
