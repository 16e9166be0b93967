"""Per-chunk latency at batch 1, like the paper's Table 2, both presets, measured side by side in one run.

    .venv/bin/python benchmarks/latency.py [--threads N] [--repeats R] [--presets cpu paper]

A chunk = normalise + encode the observation once + all sampling steps + unnormalise (predict_action).
Weights are random: latency does not depend on them.
"""

from __future__ import annotations

import argparse
import statistics

import torch

from e3flow import E3FlowConfig, E3FlowPolicy

ROWS = [("RF-1", "rectified_flow", 1), ("RF-5", "rectified_flow", 5), ("RF-10", "rectified_flow", 10),
        ("DDIM-10", "ddim", 10), ("DDPM-100", "ddpm", 100), ("MeanFlow-1", "meanflow", 1)]


def observation(n_points: int = 1024):
    return {"point_cloud": torch.cat([torch.randn(1, 2, n_points, 3) * 0.3, torch.rand(1, 2, n_points, 3)], -1),
            "robot0_eye_in_hand_image": torch.rand(1, 2, 3, 84, 84), "robot0_eef_pos": torch.zeros(1, 2, 3),
            "robot0_eef_quat": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(1, 2, 4),
            "robot0_gripper_qpos": torch.zeros(1, 2, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    obs = observation()
    print(f"CPU, {args.threads} thread(s), batch 1, median of {args.repeats}")
    print(f"{'preset':7} {'method':11} {'chunk s':>9} {'encoder s':>10} {'encoder %':>10}")
    for preset in args.presets:
        results = {}
        for label, method, steps in ROWS:
            policy = E3FlowPolicy(E3FlowConfig.preset(preset, method=method, num_inference_steps=steps)).eval()
            policy.predict_action(obs)  # warm-up
            runs = [policy.predict_action(obs)["timing"] for _ in range(args.repeats)]
            total = statistics.median(r["total_ms"] for r in runs) / 1e3
            enc = statistics.median(r["encode_ms"] for r in runs) / 1e3
            results[label] = total
            print(f"{preset:7} {label:11} {total:9.3f} {enc:10.3f} {100 * enc / total:9.0f}%")
        print(f"{preset:7} DDPM-100 / RF-10 = {results['DDPM-100'] / results['RF-10']:.1f}x")


if __name__ == "__main__":
    main()
