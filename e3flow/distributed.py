"""torchrun's processes: the same trainer in every rank, talking over one process group.

    torchrun --nproc-per-node 4 -m apps train ...      # RANK, WORLD_SIZE, LOCAL_RANK in the environment

Without those variables (a plain ``e3flow train``) this is one process of world size 1 and every call is a no-op.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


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


def any_rank(flag: bool, device: torch.device) -> bool:
    """True on every rank when it is on one (a time budget runs out at slightly different times on each)."""
    if not dist.is_initialized():
        return flag
    x = torch.tensor([float(flag)], device=device)
    dist.all_reduce(x, op=dist.ReduceOp.MAX)
    return bool(x)
