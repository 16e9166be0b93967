"""The prepared GPU check (issue 19): training samples/s per preset, batch and precision, and the chunk latency of
RF-10 / RF-1 at batch 1, on one device. Runs wherever torch does; on a GPU machine of the `device` tool:

    PYTHONPATH=. PYTHONUNBUFFERED=1 python3 benchmarks/gpu.py --out $OUT/gpu.json          # paper + cpu presets, cuda
    .venv/bin/python benchmarks/gpu.py --device cpu --presets cpu --batches 2 --steps 1 --precisions fp32  # smoke here

Each training figure is forward + backward + AdamW on one synthetic batch like DemoDataset's (benchmarks/training.py:
76-px wrist crops, the encoder levels' graphs precomputed), the mean over ``--steps`` after ``--warmup``
steps, with the device synchronised around the timed loop. The latency is predict_action's wall time (the
observation encoded once, then the Euler steps), median of ``--repeats`` after a warm-up call. The goal for an
RF-10 chunk on a GPU is <= 50 ms (the paper: 0.51 s on an H20). Prints a markdown table; ``--out`` also writes it as
JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from training import _graph, _supports_graph, batch  # noqa: E402 - the training benchmark's batch and graph

from e3flow import E3FlowConfig, E3FlowPolicy  # noqa: E402
from e3flow.devices import autocast  # noqa: E402


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def training_rate(preset: str, B: int, precision: str, device: torch.device, steps: int, warmup: int) -> dict:
    torch.manual_seed(0)
    policy = E3FlowPolicy(E3FlowConfig.preset(preset)).to(device).train()
    data = batch(B)
    if _supports_graph(policy):
        data["point_graph"] = _graph(policy, data)
    data = {k: v.to(device) for k, v in data.items()}
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    for i in range(warmup + steps):
        if i == warmup:
            sync(device)
            t0 = time.perf_counter()
        with autocast(device, precision):
            loss, _ = policy(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    sync(device)
    dt = (time.perf_counter() - t0) / steps
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return {"preset": preset, "batch": B, "precision": precision, "s_per_step": dt, "samples_per_s": B / dt,
            "peak_gib": peak, "loss": float(loss.detach())}


def chunk_latency(preset: str, steps: int, device: torch.device, repeats: int) -> dict:
    torch.manual_seed(0)
    policy = E3FlowPolicy(E3FlowConfig.preset(preset, num_inference_steps=steps)).to(device).eval()
    obs = {k: v[:1].to(device) for k, v in batch(1).items() if k not in ("action", "noise", "noise_times")}
    times = []
    for i in range(repeats + 1):
        sync(device)
        t0 = time.perf_counter()
        policy.predict_action(obs)
        sync(device)
        if i:  # the first call builds the caches
            times.append(time.perf_counter() - t0)
    return {"preset": preset, "method": f"RF-{steps}", "ms_per_chunk": 1e3 * statistics.median(times)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    p.add_argument("--batches", nargs="+", type=int, default=[16, 64])
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", type=Path, help="JSON file for the figures")
    args = p.parse_args()
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"{name}; torch {torch.__version__}\n")
    rows, latencies = [], []
    print("| preset | batch | precision | s per step | samples/s | peak GiB |\n|---|---|---|---|---|---|")
    for preset in args.presets:
        for B in args.batches:
            for precision in args.precisions:
                try:
                    r = training_rate(preset, B, precision, device, args.steps, args.warmup)
                except torch.OutOfMemoryError:
                    print(f"| {preset} | {B} | {precision} | out of memory | | |", flush=True)
                    torch.cuda.empty_cache()
                    continue
                rows.append(r)
                peak = "-" if r["peak_gib"] is None else f"{r['peak_gib']:.1f}"
                print(f"| {preset} | {B} | {precision} | {r['s_per_step']:.3f} | {r['samples_per_s']:.1f} | {peak} |",
                      flush=True)
    print("\n| preset | method | ms per chunk (batch 1) |\n|---|---|---|")
    for preset in args.presets:
        for steps in (10, 1):
            r = chunk_latency(preset, steps, device, args.repeats)
            latencies.append(r)
            print(f"| {preset} | {r['method']} | {r['ms_per_chunk']:.1f} |", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"device": name, "torch": torch.__version__, "training": rows,
                                        "latency": latencies}, indent=2))


if __name__ == "__main__":
    main()
