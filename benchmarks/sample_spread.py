"""Where a checkpoint's picks and places miss: the bias of its sampled chunks against their spread.

At each gripper change of the demos (held-out and training; DemoDataset.event_windows), K chunks are sampled from
K initial noises for the same observation, and the executed position just before the change is compared with the
demo's: the error of a single sample, the error of the K samples' mean (the bias, what averaging cannot remove)
and the samples' spread about their mean (what averaging removes), horizontally and vertically, in mm, median and
mean over the events. The checkpoint's own n_samples is set to 1 here: each sample is one chunk.

    .venv/bin/python benchmarks/sample_spread.py RUN [--samples 16] [--events 40] [--threads 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from e3flow.dataset import DemoDataset
from e3flow.policy import E3FlowPolicy
from e3flow.train import TrainConfig, checkpoint_folder


def event_errors(policy: E3FlowPolicy, demos: DemoDataset, samples: int, events: int) -> dict[str, list[dict]]:
    """{"grasp": [...], "release": [...]}: per event, the errors (mm) of single samples, of their mean (the bias),
    and the samples' spread about their mean."""
    start = policy.config.n_obs_steps - 1
    out = {"grasp": [], "release": []}
    for index, at in demos.event_windows(lead=max(1, policy.config.n_action_steps // 2))[:events]:
        window = demos[index]
        obs = {k: v[None].expand(samples, *v.shape) for k, v in window.items() if k != "action"}
        torch.manual_seed(0)
        pos = 1e3 * policy.predict_action(obs)["action"][:, at, :3].double()  # (K, 3)
        before, after = window["action"][start + at], window["action"][start + at + 1]
        truth, mean = 1e3 * before[:3].double(), pos.mean(0)
        out["release" if after[9] > before[9] else "grasp"].append({
            "sample_h": float((pos[:, :2] - truth[:2]).norm(dim=-1).mean()),
            "sample_v": float((pos[:, 2] - truth[2]).abs().mean()),
            "bias_h": float((mean[:2] - truth[:2]).norm()), "bias_v": float((mean[2] - truth[2]).abs()),
            "spread_h": float((pos[:, :2] - mean[:2]).norm(dim=-1).mean()),
            "spread_v": float((pos[:, 2] - mean[2]).abs().mean())})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="training run folder (train_config.json, checkpoints/)")
    p.add_argument("--samples", type=int, default=16, help="chunks sampled per event")
    p.add_argument("--events", type=int, default=40, help="at most this many events per split")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = TrainConfig.from_json(args.run / "train_config.json")
    policy = E3FlowPolicy.from_pretrained(checkpoint_folder(args.run))
    policy.set_execution(n_samples=1)
    print(f"{args.run}: {args.samples} samples per event; mm, median (mean) over the events")
    print("| demos | event | n | one sample: horizontal, vertical | their mean (bias) | spread about the mean |")
    print("|---|---|---|---|---|---|")
    for split, n_demos in (("valid", None), ("train", cfg.n_demos)):
        demos = DemoDataset(cfg.data, horizon=policy.config.horizon, n_obs_steps=policy.config.n_obs_steps,
                            split=split, n_demos=n_demos, seed=cfg.seed)
        for event, rows in event_errors(policy, demos, args.samples, args.events).items():
            if not rows:
                continue
            cell = lambda k: f"{np.median([r[k] for r in rows]):.1f} ({np.mean([r[k] for r in rows]):.1f})"
            print(f"| {'held-out' if split == 'valid' else 'training'} | {event} | {len(rows)} | "
                  f"{cell('sample_h')}, {cell('sample_v')} | {cell('bias_h')}, {cell('bias_v')} | "
                  f"{cell('spread_h')}, {cell('spread_v')} |")


if __name__ == "__main__":
    main()
