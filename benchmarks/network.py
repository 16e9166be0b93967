"""Network cost at batch 1: encoder forward and one U-Net call, both presets, beside the machine's matmul speed.

    .venv/bin/python benchmarks/network.py [--threads N] [--repeats R] [--device cpu|cuda]

The encoder figure is one observation (n_obs_steps clouds of 1024 points and wrist images), which runs once
per action chunk; the U-Net figure is one denoising call (horizon 16), with the condition's FiLM terms
prepared once per chunk beforehand. Multiply-accumulates are counted by
torch's FlopCounterMode (matmuls and convolutions; elementwise work is not counted), GFLOP/s = 2 * MAC / s.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from contract.rotations import quat_xyzw_to_matrix
from e3flow.model.network import E3FlowNetwork, NetworkConfig


def timed(fn, repeats: int, device: str) -> float:
    """Median seconds of fn() over repeats, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def macs(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 2


def matmul_gflops(device: str, n: int = 1024, repeats: int = 10) -> float:
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    return 2 * n**3 / timed(lambda: a @ b, repeats, device) / 1e9


def observation(cfg: NetworkConfig, n_points: int = 1024):
    To = cfg.n_obs_steps
    return dict(point_cloud=torch.cat([torch.randn(1, To, n_points, 3) * 0.3, torch.rand(1, To, n_points, 3)], -1),
                image=torch.rand(1, To, 3, 84, 84) * 2 - 1, eef_pos=torch.zeros(1, To, 3),
                eef_rot=quat_xyzw_to_matrix(torch.randn(1, To, 4)), gripper=torch.rand(1, To, 2),
                center=torch.zeros(1, 3), base_pos=torch.tensor([[-1.0, 0.0, -0.5]]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    dev = args.device
    peak = matmul_gflops(dev)
    name = torch.cuda.get_device_name() if dev == "cuda" else f"CPU, {args.threads} thread(s)"
    print(f"device: {name}; matmul 1024^3 float32: {peak:.1f} GFLOP/s")
    print(f"{'preset':8} {'part':8} {'params M':>9} {'ms':>9} {'GMAC':>7} {'GFLOP/s':>8} {'% of matmul':>11}")
    for preset in ("cpu", "paper"):
        cfg = NetworkConfig.preset(preset)
        net = E3FlowNetwork(cfg).eval().to(dev)
        obs = {k: v.to(dev) for k, v in observation(cfg).items()}
        with torch.inference_mode():
            cond = net.encode(**obs)
            prepared = net.prepare(cond)  # once per chunk, so not part of a denoising call
            x, t = torch.randn(1, 16, 9, 3, device=dev), torch.rand(1, 1, device=dev)
            parts = {
                "encoder": (lambda: net.encode(**obs), [net.points, net.image, net.fusion]),
                "unet": (lambda: net.denoise(x, t, prepared=prepared), [net.unet]),
            }
            for part, (fn, modules) in parts.items():
                seconds = timed(fn, args.repeats, dev)
                gmac = macs(fn) / 1e9
                params = sum(q.numel() for m in modules if m is not None for q in m.parameters()) / 1e6
                rate = 2 * gmac / seconds
                print(f"{preset:8} {part:8} {params:9.2f} {seconds * 1e3:9.1f} {gmac:7.3f} {rate:8.1f} {100 * rate / peak:10.1f}%")


if __name__ == "__main__":
    main()
