"""Twin timings on this machine: gym.make, reset and step (with the policy observation) per task.

    .venv/bin/python benchmarks/twin_step.py [--steps 50] [--tasks StackBlocks-v1 ...]

A step is one 10 Hz control step: 10 physics steps, IK of the 10-D pose action, head RGB-D and wrist RGB
renders, the point cloud (crop + farthest-point sampling). Goal: <= 60 ms per step with observations.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch

from envs import TASK_ENVS  # importing envs registers the twin tasks

TASKS = list(TASK_ENVS.values())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--tasks", nargs="+", default=TASKS)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for task in args.tasks:
        t0 = time.perf_counter()
        env = gym.make(task)
        t_make = time.perf_counter() - t0
        resets = []
        for seed in range(3):
            t0 = time.perf_counter()
            env.reset(seed=seed)
            resets.append(time.perf_counter() - t0)
        T = env.unwrapped.tcp_matrix()
        steps = []
        for i in range(args.steps):  # a slow circle in front of the ready pose, like a policy's chunk
            a = i / args.steps * 2 * np.pi
            pos = T[:3, 3] + 0.03 * np.array([np.cos(a) - 1, np.sin(a), 0])
            t0 = time.perf_counter()
            env.step(np.concatenate([pos, T[:3, 0], T[:3, 1], [0.03]]))
            steps.append(time.perf_counter() - t0)
        env.close()
        rows.append({"task": task, "make_s": round(t_make, 2), "reset_ms": round(1000 * float(np.median(resets)), 1),
                     "step_ms_p50": round(1000 * float(np.median(steps)), 1),
                     "step_ms_p90": round(1000 * float(np.quantile(steps, 0.9)), 1)})
        print(json.dumps(rows[-1]), flush=True)
    print("| task | make (s) | reset (ms) | step p50 (ms) | step p90 (ms) |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['make_s']} | {r['reset_ms']} | {r['step_ms_p50']} | {r['step_ms_p90']} |")


if __name__ == "__main__":
    main()
