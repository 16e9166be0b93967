"""Evaluation on a twin task: fixed seeds (identical initial states for every method), chunked execution,
stop on success or at the task's step limit; success rate, mean episode length, inference latency, mp4 videos.

    e3flow eval --checkpoint runs/stack_blocks --episodes 50 [--tilt-deg 10]
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

from contract.observation import ObservationHistory, to_policy_obs

EVAL_SEED = 100_000  # evaluation seeds start here, far from the demonstration seeds


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = 10) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def evaluate(policy, env_id: str, episodes: int, out_dir: str | Path | None = None, record: int = 1,
             tilt_deg: float = 0.0, seed: int = EVAL_SEED, max_steps: int | None = None) -> dict:
    """The policy's chunks (``predict_action`` on the last ``n_obs_steps`` observations, ``n_action_steps``
    actions executed each) from seeds seed, seed + 1, ...; the latency is the median of what predict_action
    reports per chunk (its ``timing``)."""
    env = gym.make(env_id, tilt_deg=tilt_deg, render_mode="rgb_array" if record else None)
    limit = max_steps or REGISTERED_ENVS[env_id].max_episode_steps  # gym's spec does not carry ManiSkill's limit
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    policy.eval()
    results, latencies = [], []
    history = ObservationHistory(policy.config.n_obs_steps)
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            history.reset()
            chunk: list[torch.Tensor] = []
            frames, success, steps = [], False, 0
            while steps < limit:
                history.push(to_policy_obs(obs))
                if not chunk:  # a new chunk when the last one is used up
                    out = policy.predict_action(history.stacked())
                    latencies.append(out["timing"]["total_ms"])
                    chunk = list(out["action"].unbind(1))
                action = chunk.pop(0)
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
        env.close()
    summary = {"env_id": env_id, "episodes": episodes, "tilt_deg": tilt_deg,
               "success_rate": float(np.mean([r["success"] for r in results])) if results else 0.0,
               "mean_episode_length": float(np.mean([r["steps"] for r in results])) if results else 0.0,
               "latency_ms_per_chunk": float(np.median(latencies)) if latencies else None,
               "episodes_detail": results}
    if out_dir is not None:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
