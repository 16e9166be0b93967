"""The overfit check: train on a few demonstrations, then replay their own episodes closed loop.

    e3flow overfit --data data/stack_blocks.hdf5 [--demos 2] [--train-minutes 10] [--out runs/overfit]

The policy starts from each trained demo's own seed (the same initial scene), so it has seen every state it needs;
a pipeline that cannot succeed there cannot generalise either. It separates "does not fit" from "does not
generalise" before a long run. Writes OUT/run (the training run) and OUT/eval/summary.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py

from apps.job import collection_seeds
from e3flow.errors import UserError
from e3flow.train import TrainConfig, Trainer
from envs import TASK_ENVS
from envs.evaluate import evaluate


def task_of_file(data: str | Path) -> str:
    """The twin task a file was collected on (its env_args ``task``, written by envs/collect.py)."""
    with h5py.File(data, "r") as f:
        task = json.loads(f["data"].attrs.get("env_args", "{}")).get("task")
    if task not in TASK_ENVS:
        raise UserError(f"{data}: env_args names no twin task ({task!r}); pass --task")
    return task


def run_overfit(data: Path, task: str, demos: int, train_minutes: float, out: Path, preset: str = "cpu",
                lr: float = 1e-3, train_steps: int | None = None, max_eval_steps: int | None = None,
                workers: int = 2) -> dict:
    """Train the cpu preset on ``demos`` demos of ``data`` (the trainer's seeded subset) for ``train_minutes``, then
    evaluate the saved (EMA) policy from those demos' seeds, in ``workers`` processes."""
    cfg = TrainConfig(task=task, data=str(data), out=str(out / "run"), preset=preset, n_demos=demos, epochs=10_000,
                      batch_size=16, lr=lr, warmup_steps=50, checkpoint_every=1, max_minutes=train_minutes,
                      max_steps=train_steps)
    trainer = Trainer(cfg)
    trained = trainer.train()
    seeds = collection_seeds(data, trainer.train_set.names)
    summary = evaluate(None, TASK_ENVS[task], len(seeds), out / "eval", record=1, seeds=seeds,
                       max_steps=max_eval_steps, workers=workers, checkpoint=out / "run" / "checkpoints" / "last")
    result = {"demos": trainer.train_set.names, "seeds": seeds, "success_rate": summary["success_rate"],
              "stages": summary["stages"], "mean_ik_failures": summary["mean_ik_failures"],
              "step": trained["step"], "summary": str(out / "eval" / "summary.json")}
    print(json.dumps(result, indent=2))
    return result
