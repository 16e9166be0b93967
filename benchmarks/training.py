"""Training throughput (samples/s of a step as the trainer takes it: forward, backward, clipping, AdamW) per
preset, and a side-by-side comparison with another checkout of this project (e.g. a git worktree of an older
commit) on the same batch and weights.

    .venv/bin/python benchmarks/training.py [--steps 3] [--presets cpu paper] [--baseline /tmp/oldmain]
    .venv/bin/python benchmarks/training.py --processes 2     # also: the batch split over 2 processes (DDP, gloo)

This checkout runs with the encoder levels' graphs precomputed, as DemoDataset supplies it ("point_graph");
the baseline runs its own code in a subprocess (PYTHONPATH=BASELINE) on the same batch and weights, and the
loss and every gradient of one step are compared (same noise; wrist images at the 76-px training crop). The two
run one after the other: run it on an otherwise idle machine. ``--processes N`` adds, per preset, the same global
batch split over N local processes of cores/N threads each under DistributedDataParallel (distributed.launch, as
``e3flow job`` trains), beside one process with all the threads.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

#: NetworkConfig overrides both checkouts run with, so that they compute the same function: the network of the
#: issue's baseline (2026-12-15 main, 82f2f72; a checkout without a field already is its value): its U-Net
#: normalised each time step alone (the default is now statistics over the sequence: same parameters, same cost),
#: it had no robot-base input (since 2026-12-20) and its cpu preset no landmarks (8 since 2026-12-21)
SAME_NETWORK = {"unet_norm": "step", "landmarks": 0, "base_position": False}
#: cpu at the default job's batch, paper at the largest batch that trains in seconds per step here
BATCHES = {"cpu": 16, "paper": 2}


def batch(B: int, seed: int = 0) -> dict:
    """A training batch like DemoDataset's (augmented: 76-px wrist crops), with its noise drawn."""
    g = torch.Generator().manual_seed(seed)
    return {"point_cloud": torch.cat([torch.randn(B, 2, 1024, 3, generator=g) * 0.2,
                                      torch.rand(B, 2, 1024, 3, generator=g)], -1),
            "robot0_eye_in_hand_image": torch.rand(B, 2, 3, 76, 76, generator=g),
            "robot0_eef_pos": torch.randn(B, 2, 3, generator=g) * 0.1,
            "robot0_eef_quat": torch.nn.functional.normalize(torch.randn(B, 2, 4, generator=g), dim=-1),
            "robot0_gripper_qpos": torch.rand(B, 2, 2, generator=g) * 0.035,
            "action": torch.cat([torch.randn(B, 16, 3, generator=g) * 0.1, torch.randn(B, 16, 6, generator=g),
                                 torch.rand(B, 16, 1, generator=g)], -1),
            "noise": torch.randn(B, 16, 10, generator=g), "noise_times": torch.rand(B, 3, generator=g)}


def make_policy(preset: str, network: dict | None = None):
    from e3flow import E3FlowConfig, E3FlowPolicy
    from e3flow.model.network import NetworkConfig

    # an override of a field the checkout predates is what that checkout's network already is (SAME_NETWORK)
    network = {k: v for k, v in (network or {}).items() if k in NetworkConfig.__dataclass_fields__}
    torch.manual_seed(0)
    return E3FlowPolicy(E3FlowConfig(network=NetworkConfig.preset(preset, **network))).train()


def measure(preset: str, B: int, steps: int, state_in: str | None, grads_out: str | None,
            network: dict | None = None) -> dict:
    """One process's figures (and, with grads_out, its loss and gradients on the batch with the weights state_in);
    ``network``: NetworkConfig overrides."""
    policy = make_policy(preset, network)
    if state_in:
        # every weight of this checkout's policy from the state; buffers it predates (e.g. the normaliser's
        # action_pos_scale, identity here: nothing is fitted) are left out
        own = policy.state_dict()
        policy.load_state_dict({k: v for k, v in torch.load(state_in).items() if k in own})
    data = batch(B)
    with_graph = _supports_graph(policy)
    if with_graph:  # the dataset computes it once per frame at loading, not in the step
        data["point_graph"] = _graph(policy, data)
    loss, _ = policy(data)
    grads = torch.autograd.grad(loss, [p for p in policy.parameters()], allow_unused=True)
    if grads_out:
        torch.save({"loss": loss.detach(), "grads": [None if g is None else g.detach() for g in grads]}, grads_out)
    dt = seconds_per_step(policy, policy, data, steps)
    return {"preset": preset, "batch": B, "s_per_step": dt, "samples_per_s": B / dt, "graph": with_graph}


def seconds_per_step(model, policy, data: dict, steps: int) -> float:
    """Mean wall time of ``steps`` training steps of ``model`` (the policy, or it in DDP) after one warm-up step:
    forward, backward, gradient clipping and the checkout's own optimizer (e3flow.train.make_optimizer; plain AdamW
    for a --baseline that predates it), as e3flow.train.Trainer takes them; not the EMA's update (rank 0's
    bookkeeping, whose signature older checkouts do not share: docs/training.md has its cost)."""
    from e3flow import train  # the checkout's own (a --baseline runs its code)

    make = getattr(train, "make_optimizer", lambda model, cfg: torch.optim.AdamW(model.parameters(), lr=cfg.lr))
    cfg = train.TrainConfig(lr=1e-4)
    opt = make(policy, cfg)
    for i in range(steps + 1):
        if i == 1:
            t0 = time.perf_counter()
        loss, _ = model(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip, foreach=True)
        opt.step()
    return (time.perf_counter() - t0) / steps


def measure_rank(preset: str, B: int, steps: int) -> dict:
    """measure() in one of distributed.launch's processes: its share of the global batch B, DDP's averaged
    gradients; the step time is rank 0's."""
    from e3flow import distributed  # here, not at the top: a --baseline checkout may predate the module

    ranks = distributed.ranks_from_env()
    distributed.start(ranks, torch.device("cpu"))
    policy = make_policy(preset)
    data = batch(B)
    if _supports_graph(policy):
        data["point_graph"] = _graph(policy, data)
    data = {k: v[ranks.rank::ranks.world] for k, v in data.items()}
    model = torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=True)
    dt = seconds_per_step(model, policy, data, steps)
    distributed.stop()
    return {"s_per_step": dt, "samples_per_s": B / dt, "threads": torch.get_num_threads()}


def _supports_graph(policy) -> bool:
    return hasattr(policy.network.points, "graph_size")


def _graph(policy, data) -> torch.Tensor:
    """The dataset's per-frame graph (DemoDataset point_graph) of every cloud of the batch: every level's, or
    only the first level's for a --baseline checkout from before 2026-12-25 (which has first_level_graph)."""
    from e3flow.model import point_encoder

    cfg = policy.network.cfg
    pos = data["point_cloud"][..., :3] - data["robot0_eef_pos"][:, -1:, None]
    if hasattr(point_encoder, "point_graph"):
        graph = point_encoder.point_graph(pos.flatten(0, 1), cfg.encoder_points, cfg.knn_k)
    else:
        graph = point_encoder.first_level_graph(pos.flatten(0, 1), cfg.encoder_points[0], cfg.knn_k)
    return graph.unflatten(0, pos.shape[:2])


def compare(preset: str, B: int, steps: int, baseline: Path) -> None:
    """Both checkouts on the same network: this checkout with the baseline's U-Net norm (see SAME_NETWORK)."""
    with tempfile.TemporaryDirectory() as tmp:
        state, new_g, old_g = (str(Path(tmp) / n) for n in ("state.pt", "new.pt", "old.pt"))
        torch.save(make_policy(preset, SAME_NETWORK).state_dict(), state)
        new = measure(preset, B, steps, state, new_g, SAME_NETWORK)
        env = {**os.environ, "PYTHONPATH": str(baseline)}
        code = (f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); import training; "
                f"print(json.dumps(training.measure({preset!r}, {B}, {steps}, {state!r}, {old_g!r}, {SAME_NETWORK!r})))")
        run = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(baseline), capture_output=True, text=True)
        if run.returncode:
            raise SystemExit(f"the baseline {baseline} failed on the {preset} preset:\n{run.stderr[-3000:]}")
        old = json.loads(run.stdout.strip().splitlines()[-1])
        a, b = torch.load(new_g), torch.load(old_g)
        zero = lambda g, ref: torch.zeros_like(ref) if g is None else g
        pairs = [(zero(x, y if x is None else x), zero(y, x if y is None else y)) for x, y in zip(a["grads"], b["grads"])
                 if x is not None or y is not None]
        grad_err = max(((x - y).abs().max() / y.abs().max().clamp(min=1e-12)).item() for x, y in pairs)
        print(f"{preset:6} batch {B}: this checkout {new['s_per_step']:.3f} s/step = {new['samples_per_s']:.1f} "
              f"samples/s | baseline {old['s_per_step']:.3f} s/step = {old['samples_per_s']:.1f} samples/s | "
              f"speed-up x{old['s_per_step'] / new['s_per_step']:.2f} | loss {a['loss'].item():.6f} vs "
              f"{b['loss'].item():.6f}, largest relative gradient difference {grad_err:.1e}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--presets", nargs="+", default=list(BATCHES), choices=list(BATCHES))
    p.add_argument("--baseline", type=Path, help="another checkout of this project to compare with")
    p.add_argument("--processes", type=int, default=1, help="also split each batch over this many processes")
    args = p.parse_args()
    print(f"CPU, {torch.get_num_threads()} threads; forward, backward, clipping, AdamW, mean of {args.steps} steps")
    for preset in args.presets:
        B = BATCHES[preset]
        if args.baseline:
            compare(preset, B, args.steps, args.baseline.resolve())
        one = measure(preset, B, args.steps, None, None) if not args.baseline or args.processes > 1 else None
        if one and args.processes == 1:
            print(f"{preset:6} batch {B}: {one['s_per_step']:.3f} s/step, {one['samples_per_s']:.1f} samples/s")
        if args.processes > 1:
            from e3flow import distributed

            split = distributed.launch(measure_rank, args.processes, preset, B, args.steps)
            print(f"{preset:6} batch {B}: 1 process x {torch.get_num_threads()} threads {one['s_per_step']:.3f} "
                  f"s/step = {one['samples_per_s']:.1f} samples/s | {args.processes} processes x {split['threads']} "
                  f"threads {split['s_per_step']:.3f} s/step = {split['samples_per_s']:.1f} samples/s | "
                  f"x{one['s_per_step'] / split['s_per_step']:.2f}", flush=True)


if __name__ == "__main__":
    main()
