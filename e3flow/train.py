"""Training on demonstration files, with checkpoints that resume by default.

    e3flow train --task stack_blocks --data data/stack_blocks.hdf5 --preset cpu --out runs/stack_blocks

Run folder: ``train_config.json`` (the resolved run settings), ``log.jsonl`` (one line per logged step/epoch),
``tensorboard/`` (TensorBoard event files: per-step loss, grad norm, lr; per-epoch records),
``checkpoints/last/`` and ``checkpoints/best/`` (``config.json`` + ``model.safetensors`` of the EMA policy, which
``E3FlowPolicy.from_pretrained`` and ``e3flow eval`` load) and ``checkpoints/last/training_state.pt`` (optimizer,
scheduler, raw weights, EMA, RNG states, step, epoch; loaded with ``weights_only=True``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import random
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from e3flow.config import E3FlowConfig
from e3flow.dataset import DemoDataset
from e3flow.policy import E3FlowPolicy

#: task name (CLI, job, envs/collect.py) -> registered ManiSkill env id of the paper's four real-world tasks
TASK_ENVS = {"storing_toys": "StoringToys-v1", "bottle_place": "BottlePlace-v1", "stack_blocks": "StackBlocks-v1",
             "assembly": "Assembly-v1"}


@dataclass
class TrainConfig:
    """Every knob of a training run (saved as train_config.json)."""

    task: str = "stack_blocks"
    """Twin task, for evaluation during training."""
    data: str = ""
    """Demonstration file (envs/collect.py or a converted MimicGen file)."""
    out: str = "runs/run"
    """Run folder."""
    preset: str = "cpu"
    """Network preset: 'cpu' or 'paper'."""
    method: str = "rectified_flow"
    fusion: str = "fem"
    n_demos: int | None = None
    """A seeded subset of the training demos (None: all)."""
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_decay: float = 0.95
    """Per-step EMA decay of the weights that are saved and evaluated (the paper's value)."""
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every: int = 10
    """Epochs between checkpoints (and the last epoch)."""
    eval_every: int = 0
    """Epochs between evaluations in the twin (0: never); the best success rate is kept in checkpoints/best."""
    eval_episodes: int = 10
    augment: bool = True
    max_steps: int | None = None
    """Stop after this many optimizer steps (tests, smoke runs); None: run all epochs."""
    max_minutes: float | None = None
    """Stop (with a checkpoint) once the run has trained this long in all, across resumes; None: no limit."""

    def __post_init__(self):
        if self.task not in TASK_ENVS:
            raise ValueError(f"TrainConfig.task must be one of {sorted(TASK_ENVS)}, got {self.task!r}")
        self.betas = tuple(self.betas)


class EMA:
    """Exponential moving average of parameters and buffers."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for e, p in zip(self.model.parameters(), model.parameters()):
            e.lerp_(p, 1 - self.decay)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)


def cosine_with_warmup(optimizer, warmup: int, total: int):
    def factor(step):
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _rng_state() -> dict:
    """torch, numpy and python RNG states in types that ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy_keys": torch.from_numpy(keys.astype(np.int64)),
            "numpy_rest": [int(pos), int(has_gauss), float(gauss)], "python": list(random.getstate()[1])}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    pos, has_gauss, gauss = state["numpy_rest"]
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate((3, tuple(state["python"]), None))


def _atomic_torch_save(obj, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    torch.save(obj, tmp)
    os.replace(tmp, path)


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        self.train_set = DemoDataset(cfg.data, n_demos=cfg.n_demos, seed=cfg.seed, split="train", augment=cfg.augment)
        self.policy = E3FlowPolicy(E3FlowConfig.preset(cfg.preset, method=cfg.method, fusion=cfg.fusion))
        self.policy.normalizer.fit(**self.train_set.normalizer_stats())
        self.steps_per_epoch = math.ceil(len(self.train_set) / cfg.batch_size)
        total = cfg.epochs * self.steps_per_epoch
        self.optimizer = torch.optim.AdamW(self.policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                                           weight_decay=cfg.weight_decay)
        self.scheduler = cosine_with_warmup(self.optimizer, cfg.warmup_steps, total)
        self.ema = EMA(self.policy, cfg.ema_decay)
        self.step, self.epoch, self.best = 0, 0, -1.0
        self.train_seconds = 0.0  # wall time spent training, over every call (the max_minutes budget)
        self._resume()

    # ---- checkpoints -------------------------------------------------------------------------------------
    def _resume(self) -> None:
        state_file = self.out / "checkpoints" / "last" / "training_state.pt"
        if not state_file.is_file():
            return
        state = torch.load(state_file, weights_only=True)
        self.policy.load_state_dict(state["model"])
        self.ema.model.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.epoch, self.best = int(state["step"]), int(state["epoch"]), float(state["best"])
        self.train_seconds = float(state.get("train_seconds", 0.0))
        _set_rng_state(state["rng"])
        print(f"resumed from {state_file} at epoch {self.epoch}, step {self.step}")

    def save(self, name: str = "last") -> None:
        folder = self.out / "checkpoints" / name
        self.ema.model.save_pretrained(folder)
        if name == "last":
            _atomic_torch_save({"model": self.policy.state_dict(), "ema": self.ema.model.state_dict(),
                                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                                "step": self.step, "epoch": self.epoch, "best": self.best, "rng": _rng_state(),
                                "train_seconds": self.train_seconds},
                               folder / "training_state.pt")

    def log(self, record: dict) -> None:
        with open(self.out / "log.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        for key, value in record.items():
            if key not in ("epoch", "step"):
                self.tensorboard.add_scalar(f"epoch/{key}", value, record["step"])
        self.tensorboard.flush()

    @property
    def tensorboard(self):
        """RUN/tensorboard/: per-step loss, grad norm, lr and the per-epoch records (``tensorboard --logdir RUN``)."""
        if getattr(self, "_tensorboard", None) is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tensorboard = SummaryWriter(str(self.out / "tensorboard"), purge_step=self.step or None)
        return self._tensorboard

    # ---- the loop ----------------------------------------------------------------------------------------
    def train(self) -> dict:
        from tqdm import tqdm

        import time

        cfg = self.cfg
        t_start, seconds_before = time.monotonic(), self.train_seconds
        if cfg.max_minutes is not None and seconds_before > 60 * cfg.max_minutes:
            print(f"the run has trained {seconds_before / 60:.1f} min of its {cfg.max_minutes} min budget: done")
            return {"epoch": self.epoch, "step": self.step, "best_success": self.best}
        loader_gen = torch.Generator().manual_seed(cfg.seed + self.epoch)
        bar = tqdm(total=cfg.epochs * self.steps_per_epoch, initial=self.step, desc="train", unit="step")
        done = False
        while self.epoch < cfg.epochs and not done:
            loader = torch.utils.data.DataLoader(self.train_set, batch_size=cfg.batch_size, shuffle=True,
                                                 generator=loader_gen.manual_seed(cfg.seed + self.epoch),
                                                 drop_last=len(self.train_set) > cfg.batch_size)
            self.policy.train()
            losses = []
            for batch in loader:
                loss, info = self.policy(batch)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip))
                self.optimizer.step()
                self.scheduler.step()
                self.ema.update(self.policy)
                self.step += 1
                losses.append(info["loss"])
                self.tensorboard.add_scalar("train/loss", info["loss"], self.step)
                self.tensorboard.add_scalar("train/grad_norm", grad_norm, self.step)
                self.tensorboard.add_scalar("train/lr", self.scheduler.get_last_lr()[0], self.step)
                bar.update(1)
                bar.set_postfix(loss=f"{info['loss']:.4f}", epoch=self.epoch)
                self.train_seconds = seconds_before + time.monotonic() - t_start
                out_of_time = cfg.max_minutes is not None and self.train_seconds > 60 * cfg.max_minutes
                if (cfg.max_steps is not None and self.step >= cfg.max_steps) or out_of_time:
                    done = True
                    break
            self.epoch += 1
            record = {"epoch": self.epoch, "step": self.step, "loss": float(np.mean(losses)),
                      "lr": self.scheduler.get_last_lr()[0]}
            if cfg.eval_every and self.epoch % cfg.eval_every == 0:
                from e3flow.evaluate import evaluate

                summary = evaluate(self.ema.model, TASK_ENVS[cfg.task], cfg.eval_episodes, record=0)
                record["eval_success"] = summary["success_rate"]
                if summary["success_rate"] > self.best:
                    self.best = summary["success_rate"]
                    self.save("best")
            self.log(record)
            if self.epoch % cfg.checkpoint_every == 0 or self.epoch >= cfg.epochs or done:
                self.save("last")
        bar.close()
        self.tensorboard.close()
        self._tensorboard = None
        return {"epoch": self.epoch, "step": self.step, "best_success": self.best}
