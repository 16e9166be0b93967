"""How fast the denoiser fits: the cpu preset's U-Net alone (the condition of a frozen, freshly initialised encoder)
trained on a few fixed windows of a demonstration file, for each action parameterisation side by side.

    .venv/bin/python benchmarks/fit_windows.py --data data/storing_toys.hdf5 [--windows 8] [--steps 1000] [--lr 3e-3]

Rows: rectified flow predicting the clean chunk ("sample") or the velocity, with the action positions scaled to
unit per-axis RMS (Normalizer.action_pos_scale, today's) or, as before 2026-12-18, by the cloud's unit-ball scale
(pos_scale). Printed: the sampled chunks' mean position error over the executed steps (mm; RF-10 from fixed noise,
`train.validation_errors`) at a few steps, and the error of holding the current position. Memorising a handful of
windows is the easiest thing a policy must do; a parameterisation that cannot is not worth a long run.
"""

from __future__ import annotations

import argparse
import time

import torch

from e3flow.config import E3FlowConfig
from e3flow.dataset import DemoDataset
from e3flow.policy import E3FlowPolicy
from e3flow.train import lr_factor, validation_errors

VARIANTS = [("velocity", "ball"), ("velocity", "rms"), ("sample", "ball"), ("sample", "rms")]


def fit(data: str, windows: int, steps: int, lr: float, prediction: str, scale: str, seed: int = 0) -> dict:
    """Position error (mm) of the sampled chunks on the fixed windows at a few optimizer steps."""
    torch.manual_seed(seed)
    ds = DemoDataset(data, split="train", augment=False)
    policy = E3FlowPolicy(E3FlowConfig.preset("cpu", prediction=prediction))
    policy.normalizer.fit(**ds.normalizer_stats())
    if scale == "ball":
        policy.normalizer.action_pos_scale.copy_(policy.normalizer.pos_scale)
    picks = torch.linspace(0, len(ds) - 1, windows).long().tolist()
    batch = torch.utils.data.default_collate([ds[i] for i in picks])
    with torch.no_grad():
        cond, center = policy._encode(batch)  # frozen: only the U-Net learns
    a = policy.normalizer.action(batch["action"], center)
    noise = torch.randn(a.shape, generator=torch.Generator().manual_seed(seed + 1))
    optimizer = torch.optim.AdamW(policy.network.unet.parameters(), lr=lr, betas=(0.95, 0.999), weight_decay=1e-6)
    encode = policy._encode
    policy._encode = lambda obs: (cond, center)  # validation_errors samples through predict_action
    errors, t0 = {}, time.perf_counter()
    for step in range(steps + 1):
        if step in (steps // 5, steps // 2, steps):
            errors[step] = validation_errors(policy, batch, noise)["valid_pos_mm"]
        if step == steps:
            break
        for group in optimizer.param_groups:
            group["lr"] = lr * lr_factor(step, 50, steps)
        loss = policy.method.loss(policy._model(cond), a, torch.randn_like(a))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy._encode = encode
    hold = 1e3 * float((center[:, None] - batch["action"][:, 1:9, :3]).norm(dim=-1).mean())
    return {"errors": errors, "hold_mm": hold, "seconds": time.perf_counter() - t0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="demonstration file (envs/collect.py)")
    p.add_argument("--windows", type=int, default=8)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--lr", type=float, default=3e-3)
    args = p.parse_args()
    rows = []
    for prediction, scale in VARIANTS:
        r = fit(args.data, args.windows, args.steps, args.lr, prediction, scale)
        rows.append((prediction, scale, r))
        print(f"{prediction:8s} {scale:4s} " + "  ".join(f"step {s}: {e:6.1f} mm" for s, e in r["errors"].items())
              + f"  ({r['seconds']:.0f} s)", flush=True)
    hold = rows[0][2]["hold_mm"]
    last = {(pr, sc): r["errors"][args.steps] for pr, sc, r in rows}
    print(f"\n| prediction | action position scale | error after {args.steps} steps (mm) | vs velocity + ball |")
    print("|---|---|---|---|")
    for (pr, sc), e in last.items():
        print(f"| {pr} | {'unit RMS' if sc == 'rms' else 'unit ball'} | {e:.1f} | {last[('velocity', 'ball')] / e:.1f}x |")
    print(f"\nholding the current position: {hold:.1f} mm ({args.windows} windows of {args.data})")


if __name__ == "__main__":
    main()
