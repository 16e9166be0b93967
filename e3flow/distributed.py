"""torchrun's processes: the same trainer in every rank, talking over one process group.

    torchrun --nproc-per-node 4 -m apps train ...      # RANK, WORLD_SIZE, LOCAL_RANK in the environment
    launch(train_fn, 2, cfg)                           # the same from Python, on one machine's CPU cores

Without those variables (a plain ``e3flow train``) this is one process of world size 1 and every call is a no-op.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.multiprocessing.spawn import ProcessException


@dataclass(frozen=True)
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs, TensorBoard and the progress bar, and evaluates."""
        return self.rank == 0


def ranks_from_env() -> Ranks:
    """torchrun's RANK, WORLD_SIZE and LOCAL_RANK, else one process."""
    env = os.environ
    return Ranks(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))


def start(ranks: Ranks, device: torch.device) -> None:
    """Join the process group (NCCL between GPUs, gloo between CPUs) when there is more than one process."""
    if ranks.world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")


def stop() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank (rank 0 writing what the others then read)."""
    if dist.is_initialized():
        dist.barrier()


def mean(value: float, device: torch.device) -> float:
    """The mean of ``value`` over the ranks (the loss of the global batch: the ranks' batches are equal in size)."""
    if not dist.is_initialized():
        return value
    x = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(x)
    return float(x) / dist.get_world_size()


def any_rank(flags: tuple[bool, ...], device: torch.device) -> tuple[bool, ...]:
    """Each flag True on every rank when it is on one (a time budget runs out at slightly different times on
    each); one all-reduce for all of them."""
    if not dist.is_initialized():
        return tuple(flags)
    x = torch.tensor([float(f) for f in flags], device=device)
    dist.all_reduce(x, op=dist.ReduceOp.MAX)
    return tuple(bool(v) for v in x.tolist())


def launch(fn, processes: int, *args):
    """``fn(*args)`` in ``processes`` local processes joined as torchrun joins them (gloo over 127.0.0.1), the
    machine's cores shared out as threads; returns rank 0's result. One process: fn runs here.

    On a 2-core CPU two 1-thread processes took 1.24x the steps of one 2-thread process once and 1.0x on another
    day (docs/training.md), so the apps default to one. A rank's exception is raised here as itself (a UserError
    stays one line).
    """
    if processes == 1:
        return fn(*args)
    with socket.socket() as s:  # a free port for the rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    results = ctx.SimpleQueue()
    threads = max(1, (os.cpu_count() or 1) // processes)
    try:
        mp.start_processes(_rank_main, (processes, port, threads, results, fn, args), nprocs=processes,
                           start_method="spawn")
    except ProcessException:
        while not results.empty():
            status, value = results.get()
            if status == "error":
                raise value from None
        raise
    return results.get()[1]


def _rank_main(rank: int, world: int, port: int, threads: int, results, fn, args) -> None:
    """One process of :func:`launch`: torchrun's environment, its threads, then fn; rank 0 reports fn's result."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    try:
        value = fn(*args)
    except BaseException as e:
        results.put(("error", e))
        raise
    if rank == 0:
        results.put(("ok", value))
