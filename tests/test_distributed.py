"""torchrun with 2 CPU processes (gloo) takes the steps of one process with the same global batch, resumes, and
writes one run folder (rank 0's); distributed.launch starts such processes from Python."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_train import ROOT, make_file, step_losses

from e3flow import distributed
from e3flow.errors import UserError
from e3flow.train import TrainConfig, Trainer

CFG = dict(batch_size=8, warmup_steps=1, epochs=50, fusion="none", augment=True, device="cpu", checkpoint_every=1)


def torchrun(data, out, max_steps: int) -> None:
    """``torchrun --standalone --nproc-per-node 2 -m apps train ...`` (OMP_NUM_THREADS=1 per process)."""
    options = [f"--{k.replace('_', '-')}={v}" for k, v in CFG.items() if not isinstance(v, bool)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "apps", "train", "--task", "stack_blocks", "--data", str(data), "--out", str(out),
           f"--max-steps={max_steps}", "--augment", *options]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]


def test_two_gloo_processes_take_the_steps_of_one_and_resume(tmp_path):
    torch.set_num_threads(1)
    data = make_file(tmp_path / "d.hdf5")  # 40 training samples: 5 global batches of 8 (4 per rank) an epoch
    # the learning-rate schedule spans max_steps, so the one process stops and resumes at the same steps
    Trainer(TrainConfig(**CFG, data=str(data), out=str(tmp_path / "one"), max_steps=3)).train()
    one = Trainer(TrainConfig(**CFG, data=str(data), out=str(tmp_path / "one"), max_steps=7))
    one.train()
    run = tmp_path / "ddp"
    torchrun(data, run, max_steps=3)  # stops inside the first epoch ...
    torchrun(data, run, max_steps=7)  # ... and resumes under DDP into the second
    # the same per-sample draws, the same global batches, the mean over them: the same losses to float tolerance
    np.testing.assert_allclose(step_losses(run), step_losses(tmp_path / "one"), rtol=1e-5)
    # the weights within one learning-rate step (1e-4): gloo sums the gradients in another order, and Adam's first
    # steps are about lr * sign(g), so a parameter whose gradient is near zero may move a little differently
    ema = load_file(str(run / "checkpoints" / "last" / "model.safetensors"))
    for name, x in one.ema.model.state_dict().items():
        torch.testing.assert_close(ema[name], x, rtol=1e-4, atol=1e-4, msg=lambda m: f"{name}: {m}")
    # one writer: one checkpoint folder with nothing left over, each epoch record once
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last"]
    assert sorted(p.name for p in (run / "checkpoints" / "last").iterdir()) == \
        ["config.json", "model.safetensors", "training_state.pt"]
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]
    assert steps == [3, 5, 7]


def test_the_global_batch_must_split_evenly_over_the_processes(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(UserError, match="batch_size 8 is the global batch: it must be divisible by the 3 processes"):
        Trainer(TrainConfig(**CFG, data=str(make_file(tmp_path / "d.hdf5")), out=str(tmp_path / "run")))


def _sum_of_ranks() -> tuple[int, int, int, int]:
    """(world, rank, threads, sum of rank + 1 over the group) in one of launch's processes."""
    ranks = distributed.ranks_from_env()
    distributed.start(ranks, torch.device("cpu"))
    x = torch.tensor([ranks.rank + 1.0])
    torch.distributed.all_reduce(x)
    distributed.stop()
    return ranks.world, ranks.rank, torch.get_num_threads(), int(x)


def _flags_of_one_rank() -> tuple[bool, ...]:
    """any_rank of flags each raised on one rank only (rank 1 runs out of time, rank 0 is asked to stop)."""
    ranks = distributed.ranks_from_env()
    distributed.start(ranks, torch.device("cpu"))
    flags = distributed.any_rank((ranks.rank == 1, False, ranks.rank == 0), torch.device("cpu"))
    distributed.stop()
    return flags


def _refuse_on_rank_1() -> None:
    if distributed.ranks_from_env().rank == 1:
        raise UserError("rank 1 refuses")
    torch.distributed.init_process_group("gloo")  # waits for rank 1, which never comes: launch must stop it
    torch.distributed.barrier()


def test_launch_joins_local_processes_and_raises_a_ranks_error():
    world, rank, threads, total = distributed.launch(_sum_of_ranks, 2)
    assert (world, rank, total) == (2, 0, 1 + 2)  # rank 0's result, after an all-reduce over both
    assert threads == max(1, (os.cpu_count() or 1) // 2)  # the cores shared out
    with pytest.raises(UserError, match="rank 1 refuses"):  # as itself, not as a child-process failure
        distributed.launch(_refuse_on_rank_1, 2)


def test_a_flag_raised_on_one_rank_is_seen_on_every_rank_in_one_reduce():
    assert distributed.launch(_flags_of_one_rank, 2) == (True, False, True)  # rank 0's view of rank 1's flag
    assert distributed.any_rank((True, False), torch.device("cpu")) == (True, False)  # one process: as given
