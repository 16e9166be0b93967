"""Scripted-expert success per task over fixed seeds (the README's expert table), in parallel workers.

    .venv/bin/python benchmarks/expert_success.py [--seeds 100 150] [--workers 2] [--tasks stack_blocks ...]

Each worker runs one env with one torch thread, as envs/collect.py's workers do (episode outcomes depend on it).
Prints per task: successes, failing seeds (with the slope angle where the task has one) and seconds per episode.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import time

from envs import TASK_ENVS, collect
from envs.experts import run_expert


def _run(seed: int) -> tuple[int, bool, int, float | None]:
    success, actions = run_expert(collect._ENV, seed)
    slope = getattr(collect._ENV.unwrapped, "slope_angle", None)
    return seed, success, len(actions), None if slope is None else math.degrees(slope)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", nargs=2, type=int, default=[100, 150], metavar=("FIRST", "END"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tasks", nargs="+", default=list(TASK_ENVS), choices=list(TASK_ENVS))
    args = p.parse_args()
    seeds = list(range(*args.seeds))
    for task in args.tasks:
        t0 = time.perf_counter()
        with mp.get_context("spawn").Pool(args.workers, initializer=collect._init_worker,
                                          initargs=(TASK_ENVS[task], 0.0)) as pool:
            results = pool.map(_run, seeds, chunksize=1)
        wall = time.perf_counter() - t0
        ok = sum(r[1] for r in results)
        failed = [f"{s}" + ("" if a is None else f" ({a:.0f} deg)") for s, good, _, a in results if not good]
        print(f"{task:13} {ok}/{len(seeds)} = {100 * ok / len(seeds):.0f}%  {wall / len(seeds):.1f} s/episode "
              f"(wall, {args.workers} workers)  failed: {', '.join(failed) or '-'}", flush=True)


if __name__ == "__main__":
    main()
