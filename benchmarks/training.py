"""Training throughput (samples/s) for both presets on this machine, measured side by side.

    .venv/bin/python benchmarks/training.py [--steps 3]
"""

from __future__ import annotations

import argparse
import time

import torch

from e3flow import E3FlowConfig, E3FlowPolicy


def batch(B: int) -> dict:
    return {"point_cloud": torch.cat([torch.randn(B, 2, 1024, 3) * 0.2, torch.rand(B, 2, 1024, 3)], -1),
            "robot0_eye_in_hand_image": torch.rand(B, 2, 3, 84, 84), "robot0_eef_pos": torch.randn(B, 2, 3) * 0.1,
            "robot0_eef_quat": torch.nn.functional.normalize(torch.randn(B, 2, 4), dim=-1),
            "robot0_gripper_qpos": torch.rand(B, 2, 2) * 0.035,
            "action": torch.cat([torch.randn(B, 16, 3) * 0.1, torch.randn(B, 16, 6), torch.rand(B, 16, 1)], -1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=3)
    args = p.parse_args()
    print(f"CPU, {torch.get_num_threads()} threads; forward + backward + AdamW step")
    for preset, B in (("cpu", 8), ("paper", 2)):
        policy = E3FlowPolicy(E3FlowConfig.preset(preset)).train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        data = batch(B)
        for i in range(args.steps + 1):
            if i == 1:
                t0 = time.perf_counter()
            loss, _ = policy(data)
            opt.zero_grad()
            loss.backward()
            opt.step()
        dt = (time.perf_counter() - t0) / args.steps
        print(f"{preset:6} batch {B}: {dt:.2f} s per step, {B / dt:.1f} samples/s")


if __name__ == "__main__":
    main()
