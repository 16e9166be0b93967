"""Evaluation on a twin task: fixed seeds (identical initial states for every method), chunked execution,
stop on success or at the task's step limit; success rate (with its 95% Wilson interval), mean episode length,
inference latency, per-episode diagnostics (IK failures, held steps, the furthest task stage), mp4 videos.

    e3flow eval --checkpoint runs/stack_blocks --episodes 50 [--tilt-deg 10] [--workers 2]

An episode's result depends only on its seed: the policy's noise comes from torch's global RNG, seeded with the
episode's seed at its start, so ``workers`` (processes, each loading the checkpoint) changes nothing but the time.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

from contract.observation import ObservationHistory, to_policy_obs
from envs.seeds import EVAL_SEED  # noqa: F401  (re-exported: evaluation seeds start here)
from robots.piper import FINGER_OPEN, FINGER_SQUEEZE

#: a gripper command above it opens the fingers, below it closes them
GRIPPER_MID = (FINGER_OPEN + FINGER_SQUEEZE) / 2
#: GripperChanges(settle_mm=...): the most steps a release waits for the arm
SETTLE_STEPS = 10


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = 10) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def wilson_interval(successes: int, n: int, z: float = 1.96) -> list[float]:
    """The Wilson score interval [lo, hi] of a success rate from ``successes`` of ``n`` trials (z = 1.96: 95%);
    [0, 1] for no trials."""
    if n <= 0:
        return [0.0, 1.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return [max(0.0, centre - half), min(1.0, centre + half)]


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """McNemar's exact two-sided p-value for two policies scored on the same episodes: the binomial test at 1/2 of
    the discordant pairs, ``only_a`` episodes where only a succeeded against ``only_b`` where only b did (the pairs
    where both or neither succeeded say nothing about which is better); 1 with no discordant pair."""
    n = only_a + only_b
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1))
    return min(1.0, 2 * tail / 2 ** n)


def run_episodes(policy, env_id: str, seeds, limit: int, out_dir: Path | None = None, record_below: int = 0,
                 tilt_deg: float = 0.0, first_seed: int = 0,
                 release_settle_mm: float | None = None) -> tuple[list[dict], list[float]]:
    """The episode loop: one episode per seed -> (per-episode results, per-chunk latencies). Episodes from
    seeds below ``record_below`` are written to ``out_dir`` as episode_{seed - first_seed:03d}.mp4.

    ``release_settle_mm``: :class:`GripperChanges`' ``settle_mm``.
    """
    seeds = list(seeds)
    record = out_dir is not None and any(s < record_below for s in seeds)
    env = gym.make(env_id, tilt_deg=tilt_deg, render_mode="rgb_array" if record else None)
    twin = env.unwrapped
    stages = getattr(twin, "STAGES", None)
    policy.eval()
    results, latencies = [], []
    history = ObservationHistory(policy.config.n_obs_steps)
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            torch.manual_seed(seed)  # the policy's noise: the same whichever process runs the episode
            if hasattr(policy, "reset"):
                policy.reset()
            history.reset()
            start = twin.stage_start() if stages else None
            stage = 0
            chunk: list[torch.Tensor] = []
            frames, success, steps = [], False, 0
            gripper = GripperChanges(release_settle_mm)
            while steps < limit:
                now = to_policy_obs(obs)
                history.push(now)
                if not chunk:  # a new chunk when the last one is used up
                    out = policy.predict_action(history.stacked())
                    latencies.append(out["timing"]["total_ms"])
                    chunk = list(out["action"].unbind(1))
                action, used = gripper.filter(chunk[0][0].cpu().numpy(), now["robot0_eef_pos"][0].numpy())
                if used:
                    chunk.pop(0)
                obs, _, terminated, truncated, info = env.step(action)
                steps += 1
                if stages:
                    stage = max(stage, twin.stage(start))
                if record and seed < record_below:
                    frames.append(env.render()[0].cpu().numpy())
                if bool(info["success"][0]):
                    success = True
                    break
                if bool(terminated) or bool(truncated):
                    break
            if frames:
                write_mp4(frames, out_dir / f"episode_{seed - first_seed:03d}.mp4")
            # the twin's own per-episode records of the poses its IK did not reach exactly (PiperTwinEnv)
            results.append({"seed": seed, "success": success, "steps": steps, "ik_failures": len(twin.ik_failures),
                            "steps_held": len(twin.ik_held), "steps_projected": len(twin.ik_projected),
                            "steps_at_joint_limit": len(twin.ik_at_limit),
                            "joints_at_limit": joint_counts(twin.ik_at_limit),
                            "stage": stages[stage] if stages else None, "final": final_state(twin),
                            "release_distance_mm": gripper.release_mm, "steps_settling": gripper.steps_settling})
    finally:
        env.close()
    return results, latencies


class GripperChanges:
    """One episode's changes of the gripper command (open <-> closed), step by step: records how far the commanded
    TCP position is from the measured one at each release (``release_mm``: the arm trails its commands while it
    moves, so a release commanded before the arm has arrived shows here), and with ``settle_mm`` holds a release
    back until the arm is within that distance of its pose: meanwhile the pose is sent with the fingers still
    closed, for at most SETTLE_STEPS steps (``steps_settling`` counts them; the StackBlocks expert's releases come
    11.5 mm from its pose, median of its demos). Grasps are not held back: the expert closes a median 18 mm from
    a grasp pose that the fingers on the object keep the arm from reaching."""

    def __init__(self, settle_mm: float | None = None):
        if settle_mm is not None and not settle_mm >= 0:  # NaN too
            raise ValueError(f"release_settle_mm {settle_mm}: must be a distance >= 0 (mm)")
        self.settle_mm = settle_mm
        self.closed: bool | None = None  # the last executed command's; None before the first
        self.previous, self.waited = 0.0, 0
        self.release_mm: list[float] = []
        self.steps_settling = 0

    def filter(self, action: np.ndarray, tcp: np.ndarray) -> tuple[np.ndarray, bool]:
        """The chunk's next action (10,) and the measured TCP position (3,) -> (the action to send now, whether it
        was the chunk's: False while a change waits)."""
        opens = bool(action[9] > GRIPPER_MID)
        gap_mm = 1000 * float(np.linalg.norm(action[:3] - tcp))
        change = self.closed is not None and opens == self.closed
        if change and opens and self.settle_mm is not None and gap_mm > self.settle_mm and self.waited < SETTLE_STEPS:
            self.waited += 1
            self.steps_settling += 1
            return np.concatenate([action[:9], [self.previous]]).astype(action.dtype), False
        if change and opens:
            self.release_mm.append(round(gap_mm, 1))
        self.closed, self.previous, self.waited = not opens, float(action[9]), 0
        return action, True


def final_state(twin) -> dict[str, float]:
    """The task's success check at the episode's end, every entry but ``success`` (StackBlocks: whether the red
    block is on the table, the green one's offset from it): which part of a failed episode missed."""
    return {k: round(float(v.reshape(-1)[0]), 1) for k, v in twin.evaluate().items() if k != "success"}


def joint_counts(at_limit: list[tuple[int, tuple[int, ...]]]) -> dict[str, int]:
    """The twin's (step, joints at a limit) records -> {"J1".."J6": steps with that joint at a limit}, nonzero only."""
    counts = np.bincount([j for _, joints in at_limit for j in joints], minlength=6)
    return {f"J{j + 1}": int(c) for j, c in enumerate(counts) if c}


def _worker(job: tuple) -> tuple[list[dict], list[float]]:
    """One process's slice of the seeds, with the checkpoint it loads itself."""
    from e3flow.policy import E3FlowPolicy  # envs may import e3flow; only the workers need the policy class

    checkpoint, device, threads, execution, kwargs = job
    torch.set_num_threads(threads)
    policy = E3FlowPolicy.from_pretrained(checkpoint, device=device)
    policy.set_execution(**execution)
    return run_episodes(policy, **kwargs)


def evaluate(policy, env_id: str, episodes: int, out_dir: str | Path | None = None, record: int = 1,
             tilt_deg: float = 0.0, seed: int = EVAL_SEED, max_steps: int | None = None, workers: int = 1,
             checkpoint: str | Path | None = None, device: str | torch.device = "cpu",
             seeds: list[int] | None = None, execution: dict | None = None,
             release_settle_mm: float | None = None) -> dict:
    """The policy's chunks (``predict_action`` on the last ``n_obs_steps`` observations, ``n_action_steps``
    actions executed each) from seeds seed, seed + 1, ...; the latency is the median of what predict_action
    reports per chunk (its ``timing``). The first ``record`` episodes are written to ``out_dir`` as mp4.

    ``workers`` > 1 runs the episodes in that many processes, each loading ``checkpoint`` (a folder with
    config.json + model.safetensors) onto ``device`` with cpu_count // workers torch threads; the results are
    those of one process, in seed order. ``policy`` may be None when ``checkpoint`` is given. ``seeds``: an
    explicit list of episode seeds instead of seed .. seed + episodes - 1 (videos: its first ``record``).
    ``execution``: E3FlowPolicy.set_execution's overrides (n_action_steps, num_inference_steps, noise_scale,
    n_samples; None values ignored), applied to the policy (also a given one) before the first episode; the summary
    names them.
    ``release_settle_mm``: :func:`run_episodes`' (named in the summary when given).
    """
    limit = max_steps or REGISTERED_ENVS[env_id].max_episode_steps  # gym's spec does not carry ManiSkill's limit
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    if seeds is None:
        seeds = list(range(seed, seed + episodes))
    else:
        seeds, seed, episodes = sorted(seeds), min(seeds), len(seeds)
    recorded = seeds[record - 1] + 1 if record else seed
    common = dict(env_id=env_id, limit=limit, out_dir=out_dir, record_below=recorded, tilt_deg=tilt_deg,
                  first_seed=seed, release_settle_mm=release_settle_mm)
    workers = max(1, min(int(workers), episodes))
    execution = {k: v for k, v in (execution or {}).items() if v is not None}
    if workers > 1:
        if checkpoint is None:
            raise ValueError("evaluate(workers > 1) needs checkpoint= (each worker process loads it)")
        threads = max(1, (os.cpu_count() or 1) // workers)
        jobs = [(str(checkpoint), str(device), threads, execution, dict(common, seeds=seeds[w::workers]))
                for w in range(workers)]
        with mp.get_context("spawn").Pool(workers) as pool:
            parts = pool.map(_worker, jobs)
        results = sorted((r for part, _ in parts for r in part), key=lambda r: r["seed"])
        latencies = [t for _, part in parts for t in part]
    else:
        if policy is None:
            if checkpoint is None:
                raise ValueError("evaluate needs a policy or checkpoint=")
            from e3flow.policy import E3FlowPolicy

            policy = E3FlowPolicy.from_pretrained(checkpoint, device=device)
        if execution:  # a stand-in policy without set_execution fails here, not silently
            policy.set_execution(**execution)
        results, latencies = run_episodes(policy, seeds=seeds, **common)
    summary = summarise(results, latencies, getattr(REGISTERED_ENVS[env_id].cls, "STAGES", None))
    settle = {} if release_settle_mm is None else {"release_settle_mm": release_settle_mm}
    summary = {"env_id": env_id, "episodes": episodes, "tilt_deg": tilt_deg, "workers": workers, **execution,
               **settle, **summary}
    if out_dir is not None:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def summarise(results: list[dict], latencies: list[float], stages: tuple[str, ...] | None = None) -> dict:
    """Per-episode results -> the summary's rates, means, stage counts (episodes that reached at least each
    stage, in the task's order) and ``episodes_detail`` (the results themselves)."""
    n, wins = len(results), sum(bool(r["success"]) for r in results)

    def mean(key):
        return float(np.mean([r[key] for r in results])) if results else 0.0

    reached = [stages.index(r["stage"]) for r in results if r.get("stage") in stages] if stages else []
    return {"success_rate": wins / n if n else 0.0, "success_ci95": wilson_interval(wins, n),
            "mean_episode_length": mean("steps"),
            "latency_ms_per_chunk": float(np.median(latencies)) if latencies else None,
            "mean_ik_failures": mean("ik_failures"), "mean_steps_held": mean("steps_held"),
            "mean_steps_projected": mean("steps_projected"),
            "mean_steps_at_joint_limit": mean("steps_at_joint_limit"),
            "joints_at_limit": {f"J{j}": sum(r["joints_at_limit"].get(f"J{j}", 0) for r in results)
                                for j in range(1, 7)},
            "stages": {name: sum(k >= i for k in reached) for i, name in enumerate(stages)} if stages else None,
            "episodes_detail": results}
