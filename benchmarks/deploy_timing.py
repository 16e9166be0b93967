"""Deploy-path timings on this machine: IK per 16-pose chunk, ruckig per 200 Hz tick, 200 Hz loop jitter.

    .venv/bin/python benchmarks/deploy_timing.py [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from robots.piper import READY_QPOS
from robots.piper.kinematics import PiperIK
from robots.piper.smoothing import TICK, Smoother


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    ik = PiperIK()
    lo, hi = ik.limits.numpy().T
    times, worst_mm, worst_deg = [], 0.0, 0.0
    for _ in range(20):
        q = np.clip(READY_QPOS + np.linspace(0, 1, 16)[:, None] * rng.uniform(-0.3, 0.3, 6), lo, hi)
        T = ik.forward(q)
        t0 = time.perf_counter()
        res = ik.solve(T, READY_QPOS)
        times.append(time.perf_counter() - t0)
        pos, rot = ik.pose_error(res.q, T)
        worst_mm, worst_deg = max(worst_mm, pos.max() * 1e3), max(worst_deg, np.degrees(rot.max()))
    print(f"IK, 16-pose chunk from the current joints ({args.threads} thread): median {1e3 * np.median(times):.1f} ms,"
          f" p90 {1e3 * np.percentile(times, 90):.1f} ms; worst FK error {worst_mm:.3f} mm / {worst_deg:.3f} deg")
    s = Smoother(READY_QPOS)
    waypoints = READY_QPOS + np.cumsum(rng.uniform(-0.05, 0.05, (16, 6)), axis=0)
    t0 = time.perf_counter()
    ticks = s.follow(waypoints)
    per_tick = (time.perf_counter() - t0) / len(ticks)
    print(f"ruckig: {1e6 * per_tick:.1f} us per tick ({len(ticks)} ticks for a 16-waypoint chunk)")
    period, late = TICK, []
    start = time.perf_counter()
    for k in range(1, 401):  # 2 s of a 200 Hz loop: sleep to each deadline, measure how late we wake up
        deadline = start + k * period
        time.sleep(max(0.0, deadline - time.perf_counter()))
        late.append(time.perf_counter() - deadline)
    late = np.array(late) * 1e3
    print(f"200 Hz loop wake-up lateness: p50 {np.percentile(late, 50):.3f} ms, p99 {np.percentile(late, 99):.3f} ms,"
          f" max {late.max():.3f} ms")


if __name__ == "__main__":
    main()
