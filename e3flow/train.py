"""Training on demonstration files, with checkpoints that resume by default.

    e3flow train --task stack_blocks --data data/stack_blocks.hdf5 --preset cpu --out runs/stack_blocks

Run folder: ``train_config.json`` (the resolved run settings), ``log.jsonl`` (one line per logged step/epoch),
``tensorboard/`` (TensorBoard event files: per-step loss, grad norm, lr; per-epoch records),
``checkpoints/last/`` and ``checkpoints/best/`` (``config.json`` + ``model.safetensors`` of the EMA policy, which
``E3FlowPolicy.from_pretrained`` and ``e3flow eval`` load) and ``checkpoints/last/training_state.pt`` (optimizer,
raw weights, EMA, RNG states, step, epoch and the batch inside it; loaded with ``weights_only=True``).
An existing run resumes only with the settings it was started with (all but RESUMABLE); ``--new-run`` first moves
it to ``OUT.old-N``.

Under ``torchrun --nproc-per-node N`` (e3flow.distributed) every rank runs this trainer on its share of each global
batch of ``batch_size`` samples (DistributedSampler; DistributedDataParallel averages the gradients); rank 0 alone
keeps the EMA, evaluates and writes the run folder. A sample is the same whichever rank draws it (its randomness is
its own, DemoDataset), so N processes take the steps of one to float tolerance.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
import json
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from contract.actions import action_to_matrix
from e3flow.config import METHODS, E3FlowConfig
from e3flow import distributed
from e3flow.dataset import DemoDataset
from e3flow.devices import PRECISIONS, autocast, check_device_name, resolve_device
from e3flow.errors import DictConfig, UserError
from e3flow.files import atomic_write
from e3flow.model.fusion import FUSION_MODES
from e3flow.model.network import ARCHITECTURES, PRESETS
from e3flow.model.point_encoder import point_graph
from e3flow.policy import E3FlowPolicy
from e3flow.stop_requests import StopRequests, TrainingInterrupted

#: the allowed values of TrainConfig's choice fields (also the CLI's choices; the task names are the task side's,
#: checked by the application that evaluates them)
CHOICES = {"preset": sorted(PRESETS), "architecture": ARCHITECTURES, "method": METHODS, "fusion": FUSION_MODES,
           "precision": PRECISIONS}
#: fields an existing run may change on resume: when to stop, checkpoint and evaluate, and where it computes, never
#: what is trained (the method, sizes, data, batches, schedule or seed of the optimizer steps already taken).
#: ``precision`` is one of them although bf16 rounds the forward pass differently: the weights, gradients and
#: optimizer state stay fp32 in either, so the checkpoint is the same and a run moved between a bf16 GPU and an fp32
#: machine goes on training the same model (only the exact step-for-step replay of a resume needs the same device
#: and precision, as it needs the same hardware).
#: ``max_steps`` and ``max_minutes`` are the schedule's length too (lr_factor): a resume that changes them bends the
#: rest of the schedule (the steps taken keep theirs).
RESUMABLE = ("out", "max_steps", "max_minutes", "checkpoint_every", "eval_every", "eval_episodes", "valid_every",
             "valid_windows", "device", "precision", "num_workers", "in_memory", "n_samples")


@dataclass
class TrainConfig(DictConfig):
    """Every knob of a training run (saved as train_config.json)."""

    task: str = "stack_blocks"
    """Twin task, for evaluation during training."""
    data: str = ""
    """Demonstration file (envs/collect.py or a converted MimicGen file)."""
    out: str = "runs/run"
    """Run folder; an existing run resumes from its last checkpoint, with the same settings."""
    preset: str = "cpu"
    """Network preset: 'cpu' or 'paper'."""
    architecture: str = "e3flow"
    """The policy's network (NetworkConfig.architecture): 'e3flow', or the baselines 'dp' (Diffusion Policy) and
    'dp3' (3D Diffusion Policy), trained here the same way on the same data and augmentation."""
    method: str = "rectified_flow"
    """Generative method of the policy (E3FlowConfig.method)."""
    fusion: str = "fem"
    """Image fusion of the policy (E3FlowConfig.fusion)."""
    landmarks: int | None = None
    """Landmark vectors of E3Flow's point encoder (NetworkConfig.landmarks; None: the preset's, 0: none)."""
    wrist_vectors: int | None = None
    """l=1 vectors E3Flow's wrist image gives in the gripper's frame (NetworkConfig.wrist_vectors; None: the
    preset's, 0: none)."""
    n_obs_steps: int = 2
    """Observation steps To the policy reads (E3FlowConfig.n_obs_steps): the point encoder's cost is per step, so
    To = 1 trains ~1.6x faster on a CPU (docs/training.md)."""
    n_samples: int = 8
    """Chunks the trained policy samples per observation and averages into the executed one
    (E3FlowConfig.n_samples, saved in its config; how it runs, not what it learns): on StackBlocks 8 made 44/50
    of one checkpoint's episodes succeed against 29/50 with 1 (docs/results.md)."""
    n_demos: int | None = None
    """A seeded subset of the training demos (None: all)."""
    epochs: int = 100
    """Passes over the training demos (the length of the cosine schedule when neither max_steps nor max_minutes
    is set)."""
    batch_size: int = 64
    """Samples per optimizer step: the global batch, split evenly over torchrun's processes."""
    lr: float = 1e-4
    """Peak learning rate of AdamW."""
    betas: tuple[float, float] = (0.95, 0.999)
    """AdamW betas."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    warmup_steps: int = 500
    """Optimizer steps of linear learning-rate warm-up (then cosine to 0 over the run's budget, lr_factor)."""
    ema_decay: float = 0.9999
    """Largest per-step EMA decay of the weights that are saved and evaluated (the ceiling of the power-law
    warm-up, Diffusion Policy's max_value; ema_decay_at)."""
    ema_power: float = 2 / 3
    """Power of the EMA warm-up: decay = 1 - (1 + step)^-ema_power, clipped to [0, ema_decay]."""
    grad_clip: float = 1.0
    """Largest gradient norm (clipped above it)."""
    seed: int = 0
    """Seed of the weights, the demo subset, the batches and the noise."""
    checkpoint_every: int = 10
    """Epochs between checkpoints (and the last epoch)."""
    eval_every: int = 0
    """Epochs between evaluations in the twin (0: never); the best success rate is kept in checkpoints/best."""
    eval_episodes: int = 10
    """Twin episodes per evaluation during training."""
    valid_every: int = 1
    """Epochs between open-loop validation errors on the held-out demos (and at the end; 0: never)."""
    valid_windows: int = 32
    """Windows of the held-out demos (a fixed, evenly spaced subset; fixed noise) of the open-loop validation."""
    augment: bool = True
    """Rotation augmentation about the robot base's vertical axis and a random crop of the wrist image (E3Flow).
    The baselines get their papers' augmentation from the same pipeline: DP the wrist-image random crop alone (a
    rotated cloud and actions under unrotated images would contradict its labels), DP3 none (it reads no wrist
    image)."""
    max_steps: int | None = None
    """Stop after this many optimizer steps (tests, smoke runs); None: run all epochs."""
    max_minutes: float | None = None
    """Stop (with a checkpoint) once the run has trained this long in all, across resumes; None: no limit. The
    minutes are those of the training steps (batches, forward, backward, update): the epochs' ends (validation,
    evaluation, checkpoint) are not counted, so methods of unequal sampling cost train equally long."""
    device: str = "auto"
    """Where the policy, EMA, optimizer state and batches live: 'auto' (cuda when present), 'cpu', 'cuda', 'cuda:N'."""
    precision: str = "fp32"
    """Forward pass precision: 'fp32', or 'bf16' autocast (CUDA only; weights and optimizer state stay fp32)."""
    num_workers: int = 0
    """DataLoader worker processes (0: batches made in the training process, best on a 2-core machine)."""
    in_memory: bool | None = None
    """Hold the demos in RAM (None: when they fit, e3flow/dataset.py's rule); else read from the file per sample."""

    def __post_init__(self):
        self.betas = tuple(self.betas)
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"TrainConfig.{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        bounds = {"epochs": 1, "batch_size": 1, "checkpoint_every": 1, "eval_episodes": 1, "n_demos": 1,
                  "max_steps": 1, "n_obs_steps": 1, "n_samples": 1, "eval_every": 0, "warmup_steps": 0, "seed": 0,
                  "num_workers": 0, "valid_every": 0, "valid_windows": 1}  # None: not set
        for name, low in bounds.items():
            if getattr(self, name) is not None and getattr(self, name) < low:
                raise ValueError(f"TrainConfig.{name} must be >= {low}, got {getattr(self, name)!r}")
        for name in ("lr", "grad_clip", "max_minutes"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        # the name only: whether this machine has the device is the Trainer's check, so that a saved
        # train_config.json of a GPU run still loads (and resumes with --device cpu) on a machine without one
        check_device_name(self.device, "TrainConfig.device")
        if self.precision == "bf16" and self.device == "cpu":
            raise ValueError("TrainConfig.precision 'bf16' runs on CUDA only, and TrainConfig.device is 'cpu'")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if not self.ema_power > 0:
            raise ValueError(f"TrainConfig.ema_power must be > 0, got {self.ema_power!r}")
        for name, value in self.network_overrides().items():
            if value < 0 or self.architecture != "e3flow":
                raise ValueError(f"TrainConfig.{name} must be >= 0 and is E3Flow's (architecture 'e3flow'), got "
                                 f"{value!r} with architecture {self.architecture!r}")
        if self.wrist_vectors and self.fusion == "none":
            raise ValueError(f"TrainConfig.wrist_vectors {self.wrist_vectors} needs the wrist image: fusion 'fem' or "
                             f"'cat', not 'none'")

    def network_overrides(self) -> dict:
        """The NetworkConfig fields this config sets (landmarks, wrist_vectors); the preset keeps the others."""
        return {name: getattr(self, name) for name in ("landmarks", "wrist_vectors") if getattr(self, name) is not None}

    @classmethod
    def from_json(cls, path: Path) -> "TrainConfig":
        """A saved train_config.json, every field checked against its type; errors name the file."""
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except ValueError as e:  # json.JSONDecodeError is one too
            raise ValueError(f"{path}: {e}") from e


def ema_decay_at(step: int, power: float = 2 / 3, max_decay: float = 0.9999, min_decay: float = 0.0,
                 inv_gamma: float = 1.0) -> float:
    """Diffusion Policy's EMA warm-up (EMAModel.get_decay): the decay of the update after optimizer step ``step``
    (1, 2, ...), 1 - (1 + (step - 1) / inv_gamma)^-power clipped to [min_decay, max_decay]. The first update copies
    the weights (decay 0); with power 2/3 the average spans ~5 steps at step 10, ~100 at 1,000 and ~460 at 10,000
    (1 / (1 - decay)), so a short run's EMA follows its weights and a long one's averages ever more steps; a fixed
    0.95 is a ~20-step average from the start to the end."""
    value = 1 - (1 + max(0, step - 1) / inv_gamma) ** -power
    return max(min_decay, min(value, max_decay))


class EMA:
    """Exponential moving average of parameters and buffers; ``update(model, decay)`` once per optimizer step."""

    def __init__(self, model: torch.nn.Module):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, decay: float) -> None:
        # one call over all ~370 parameters instead of one lerp_ each
        torch._foreach_lerp_(list(self.model.parameters()), list(model.parameters()), 1 - decay)
        torch._foreach_copy_(list(self.model.buffers()), list(model.buffers()))


def make_optimizer(model: torch.nn.Module, cfg: "TrainConfig") -> torch.optim.Optimizer:
    """The trainer's AdamW over ``model``'s parameters. Fused: one kernel over all ~370 parameters of the cpu
    preset instead of ~10 small ops each (benchmarks/training.py steps with it too)."""
    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
                             fused=True)


def checkpoint_folder(run: str | Path) -> Path:
    """A run folder -> its checkpoints/best, else checkpoints/last, else the folder itself (with config.json)."""
    run = Path(run)
    folder = next((f for f in (run / "checkpoints" / "best", run / "checkpoints" / "last", run)
                   if (f / "config.json").is_file()), None)
    if folder is None:
        raise UserError(f"--checkpoint {run}: no config.json in it or in its checkpoints/best or checkpoints/last")
    return folder


def lr_factor(step: int, warmup: int, total_steps: int | None = None, time_fraction: float | None = None) -> float:
    """The learning rate of optimizer step ``step`` (0, 1, ...) over the peak: linear warm-up over ``warmup`` steps,
    then a cosine to 0 at the end of the run's budget.

    - ``total_steps`` (max_steps, else epochs x steps per epoch): the cosine spans steps warmup .. total_steps, so
      the last step's rate is ~0;
    - ``time_fraction`` (a max_minutes budget alone): the fraction of the budget trained before this step, elapsed
      training time / (60 max_minutes), across resumes (Trainer.train_seconds, kept in training_state.pt); the rate
      is warm-up(step) x 0.5 (1 + cos(pi fraction)), so it reaches ~0 when the time runs out however fast the steps
      are."""
    warm = min(1.0, (step + 1) / warmup) if warmup else 1.0
    if time_fraction is not None:
        return warm * 0.5 * (1 + math.cos(math.pi * min(1.0, max(0.0, time_fraction))))
    if step < warmup:
        return warm
    progress = (step - warmup) / max(1, total_steps - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


@torch.no_grad()
def sampled_actions(policy: E3FlowPolicy, obs: dict, noise: torch.Tensor) -> torch.Tensor:
    """The executed actions the policy samples from ``obs`` with fixed initial noise, in eval mode, seeded, and
    leaving the caller's random stream and the policy's mode as they were (DDPM's step noise is seeded)."""
    device = next(policy.parameters()).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(0)
        was_training = policy.training
        policy.eval()
        pred = policy.predict_action(obs, noise=noise)["action"]
        policy.train(was_training)
    return pred


def validation_errors(policy: E3FlowPolicy, batch: dict, noise: torch.Tensor, at: torch.Tensor | None = None,
                      prefix: str = "valid_") -> dict:
    """Open-loop errors of the policy's sampled chunks on a fixed batch of windows (obs + "action"), with fixed
    initial noise (B, horizon, 10): over the executed n_action_steps (or only at executed step ``at[b]`` of window
    b, (B,) integers), the mean position error (mm), rotation error (deg, the geodesic angle between the
    Gram-Schmidt frames of contract.actions.action_to_matrix) and gripper error (finger opening, mm), named
    ``prefix`` + pos_mm, rot_deg, gripper_mm. The caller's random stream is left as it was (DDPM's step noise is
    seeded)."""
    pred = sampled_actions(policy, {k: v for k, v in batch.items() if k != "action"}, noise)
    start = policy.config.n_obs_steps - 1
    target = batch["action"][:, start: start + pred.shape[1]].to(pred)
    if at is not None:
        rows = torch.arange(len(at))
        pred, target = pred[rows, at.to(pred.device)], target[rows, at.to(pred.device)]
    R_pred, R_true = action_to_matrix(pred.cpu())[..., :3, :3], action_to_matrix(target.cpu())[..., :3, :3]
    cos = ((R_pred.transpose(-1, -2) @ R_true).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return {f"{prefix}pos_mm": 1e3 * float((pred[..., :3] - target[..., :3]).norm(dim=-1).mean()),
            f"{prefix}rot_deg": float(torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).mean()),
            f"{prefix}gripper_mm": 1e3 * float((pred[..., 9] - target[..., 9]).abs().mean())}


def image_effect(policy: E3FlowPolicy, batch: dict, noise: torch.Tensor, prefix: str = "valid_") -> dict:
    """How much the wrist image moves the policy's sampled chunks: the mean change of the executed positions (mm)
    when each window of the batch gets the next window's wrist image (rolled by one; the same noise), named
    ``prefix`` + image_effect_mm. 0 says the policy ignores its wrist image; {} for a policy that reads none."""
    if getattr(policy.network, "image", None) is None or len(noise) < 2:
        return {}
    obs = {k: v for k, v in batch.items() if k != "action"}
    swapped = dict(obs, robot0_eye_in_hand_image=obs["robot0_eye_in_hand_image"].roll(1, dims=0))
    own, other = (sampled_actions(policy, o, noise)[..., :3] for o in (obs, swapped))
    return {f"{prefix}image_effect_mm": 1e3 * float((own - other).norm(dim=-1).mean())}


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


def timed(batches):
    """(batch, seconds spent waiting for it) for each batch of the iterable."""
    batches = iter(batches)
    while True:
        t0 = time.monotonic()
        batch = next(batches, None)
        if batch is None:
            return
        yield batch, time.monotonic() - t0


class Trainer:
    """``Trainer(cfg).train()``. An existing run folder resumes, and only if ``cfg`` keeps its settings (all but
    RESUMABLE); ``new_run=True`` moves an existing run aside (to OUT.old-1, OUT.old-2, ...) and starts afresh.
    Nothing is written before the settings and the data have been checked.

    ``evaluate(policy) -> {"success_rate": ...}`` runs every ``cfg.eval_every`` epochs and at the end of the run, on
    the EMA policy, before the checkpoint is written (the application passes the twin's runner on its validation
    seeds); the checkpoint with the best success rate so far is kept in checkpoints/best (a tie: the later one).

    The open-loop validation errors (:func:`validation_errors`) of the EMA policy on the held-out demos (the file's
    ``mask/valid``) are logged every ``cfg.valid_every`` epochs and at the end, and the same errors at the demos'
    grasps and releases (valid_event_*, train_event_*: :meth:`_event_batches`); a file without held-out demos logs
    none of the valid_ ones. ``clock`` (seconds, monotonic) times the max_minutes budget and its schedule (tests
    pass a fake one)."""

    def __init__(self, cfg: TrainConfig, new_run: bool = False, evaluate: Callable[[E3FlowPolicy], dict] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if cfg.eval_every and evaluate is None:
            raise ValueError(f"TrainConfig.eval_every = {cfg.eval_every} needs an evaluate callback (Trainer(evaluate=...))")
        self.cfg = cfg
        self.evaluate = evaluate
        self.clock = clock
        self.out = Path(cfg.out)
        self.ranks = distributed.ranks_from_env()
        if cfg.batch_size % self.ranks.world:
            raise UserError(f"TrainConfig.batch_size {cfg.batch_size} is the global batch: it must be divisible by "
                            f"the {self.ranks.world} processes of torchrun")
        self.device = resolve_device(cfg.device, self.ranks.local_rank)
        autocast(self.device, cfg.precision)  # refuses bf16 off CUDA before anything is loaded
        if not new_run:
            self._check_settings()
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        policy_cfg = E3FlowConfig.preset(cfg.preset, architecture=cfg.architecture, method=cfg.method, fusion=cfg.fusion,
                                         n_obs_steps=cfg.n_obs_steps, n_samples=cfg.n_samples,
                                         network=cfg.network_overrides())
        self.windows = dict(horizon=policy_cfg.horizon, n_obs_steps=policy_cfg.n_obs_steps)  # the datasets' windows
        # the datasets load and serve the head camera's image only for a policy that reads it (DP)
        self.reads_head_image = policy_cfg.network.architecture == "dp" and policy_cfg.network.head_image
        # every encoder level's graph, once per frame at loading instead of in every step (DemoDataset); E3Flow's
        # point encoder alone reads it
        graph = (functools.partial(point_graph, points=policy_cfg.network.encoder_points, k=policy_cfg.network.knn_k)
                 if cfg.architecture == "e3flow" else None)
        self.train_set = DemoDataset(cfg.data, **self.windows, n_demos=cfg.n_demos, seed=cfg.seed, split="train",
                                     augment=cfg.augment, in_memory=cfg.in_memory, sample_noise=True, point_graph=graph,
                                     head_image=self.reads_head_image,
                                     **({} if cfg.architecture == "e3flow" else {"max_yaw_deg": 0.0}))  # see augment
        self.policy = E3FlowPolicy(policy_cfg)
        self.policy.normalizer.fit(**self.train_set.normalizer_stats())
        self.policy.to(self.device)  # before the optimizer and the EMA copy: their state is made on the device
        distributed.start(self.ranks, self.device)
        if self.ranks.is_main:
            if new_run:
                self._move_old_run_aside()
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write(self.out / "train_config.json",
                         lambda f: Path(f).write_text(json.dumps(cfg.to_dict(), indent=2)))
        distributed.barrier()  # the others resume from what rank 0 has (re)arranged
        # one permutation per epoch seeded by (seed, epoch), the same on every rank; rank r takes its share of each
        # global batch (positions r, r + N, ...: together the batch one process takes)
        self.sampler = torch.utils.data.DistributedSampler(self.train_set, num_replicas=self.ranks.world,
                                                           rank=self.ranks.rank, shuffle=True, seed=cfg.seed)
        self.steps_per_epoch = math.ceil(len(self.train_set) / cfg.batch_size)
        self.optimizer = make_optimizer(self.policy, cfg)
        self.ema = EMA(self.policy) if self.ranks.is_main else None
        validates = self.ranks.is_main and cfg.valid_every
        self.valid_batch = self._valid_batch() if validates else None
        self.event_batches = self._event_batches(policy_cfg.n_action_steps) if validates else {}
        self.step, self.epoch, self.best = 0, 0, -1.0
        self.epoch_step = 0  # batches done in the current epoch: a run stopped inside an epoch resumes there
        self.train_seconds = 0.0  # wall time of the training steps, over every call (the max_minutes budget)
        self._resume()
        # the training step's module: the policy itself, or under torchrun the policy in DistributedDataParallel
        # (whole: its forward is the training step), which averages the gradients over the ranks; some parameters
        # get no gradient in a configuration (the colourless cloud's, the image pooling that fem does not use)
        self.model = self.policy if self.ranks.world == 1 else torch.nn.parallel.DistributedDataParallel(
            self.policy, device_ids=[self.device.index] if self.device.type == "cuda" else None,
            find_unused_parameters=True)

    # ---- checkpoints -------------------------------------------------------------------------------------
    def _check_settings(self) -> None:
        """An existing run resumes only with its own settings: a changed one is an error naming it."""
        saved_file = self.out / "train_config.json"
        if not saved_file.is_file():
            return
        saved = TrainConfig.from_json(saved_file)
        changed = [f"{f.name} {getattr(saved, f.name)!r} -> {getattr(self.cfg, f.name)!r}"
                   for f in dataclasses.fields(TrainConfig)
                   if f.name not in RESUMABLE and getattr(saved, f.name) != getattr(self.cfg, f.name)]
        if changed:
            raise UserError(f"{saved_file}: the run was started with other settings ({', '.join(changed)}); "
                            f"re-run with its settings to resume, or start a new run (e3flow train --new-run)")

    def _move_old_run_aside(self) -> None:
        if not (self.out / "train_config.json").is_file():
            return
        aside = next(p for p in (self.out.with_name(f"{self.out.name}.old-{i}") for i in itertools.count(1))
                     if not p.exists())
        self.out.rename(aside)
        print(f"new run: the previous run in {self.out} was moved to {aside}")

    def _resume(self) -> None:
        state_file = self.out / "checkpoints" / "last" / "training_state.pt"
        if not state_file.is_file():
            return
        state = torch.load(state_file, map_location=self.device, weights_only=True)  # saved on any device
        self.policy.load_state_dict(state["model"])
        if self.ema is not None:
            self.ema.model.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.epoch, self.best = int(state["step"]), int(state["epoch"]), float(state["best"])
        self.epoch_step = int(state.get("epoch_step", 0))
        self.train_seconds = float(state.get("train_seconds", 0.0))
        _set_rng_state({k: v.cpu() if torch.is_tensor(v) else v for k, v in state["rng"].items()})
        if self.ranks.is_main:
            print(f"resumed from {state_file} at epoch {self.epoch}, step {self.step}")

    def save(self, name: str = "last") -> None:
        folder = self.out / "checkpoints" / name
        self.ema.model.save_pretrained(folder)
        if name == "last":
            state = {"model": self.policy.state_dict(), "ema": self.ema.model.state_dict(),
                     "optimizer": self.optimizer.state_dict(),
                     "step": self.step, "epoch": self.epoch, "epoch_step": self.epoch_step, "best": self.best,
                     "rng": _rng_state(), "train_seconds": self.train_seconds}
            atomic_write(folder / "training_state.pt", lambda f: torch.save(state, f))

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
            self._tensorboard = SummaryWriter(str(self.out / "tensorboard"), purge_step=self.step or None)
        return self._tensorboard

    def _valid_batch(self) -> tuple[dict, torch.Tensor] | None:
        """``valid_windows`` evenly spaced windows of the held-out demos, one batch, and their fixed initial noise."""
        cfg = self.cfg
        held_out = DemoDataset(cfg.data, **self.windows, split="valid", augment=False, in_memory=cfg.in_memory,
                               head_image=self.reads_head_image)
        if not len(held_out):
            print(f"{cfg.data}: no held-out demos (mask/valid): no open-loop validation errors")
            return None
        pick = np.unique(np.linspace(0, len(held_out) - 1, min(cfg.valid_windows, len(held_out))).round().astype(int))
        return self._fixed_batch([held_out[int(i)] for i in pick])

    def _fixed_batch(self, samples: list[dict]) -> tuple[dict, torch.Tensor]:
        """Dataset samples -> one batch and its initial noise (B, horizon, 10), or (B, n_samples, horizon, 10) for a
        policy that averages n_samples chunks, fixed by the run's seed."""
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
        seeded = torch.Generator().manual_seed(self.cfg.seed)
        K = self.policy.config.n_samples
        noise = torch.randn(len(samples), *([K] if K > 1 else []), *batch["action"].shape[1:], generator=seeded)
        return batch, noise

    def _event_batches(self, n_action_steps: int) -> dict[str, tuple[dict, torch.Tensor, torch.Tensor]]:
        """The windows at the demos' gripper changes (DemoDataset.event_windows, ``n_action_steps // 2`` steps
        ahead): "valid_event_" all of the held-out demos', "train_event_" up to valid_windows of the training demos'
        (unaugmented: how closely the policy fits its own demos where a pick or a place is decided). Each is one
        batch with its fixed initial noise and the executed step to measure; a split without changes is left out."""
        cfg, out = self.cfg, {}
        for prefix, split, n_demos in (("valid_event_", "valid", None), ("train_event_", "train", cfg.n_demos)):
            demos = DemoDataset(cfg.data, **self.windows, split=split, n_demos=n_demos, seed=cfg.seed, in_memory=False,
                                head_image=self.reads_head_image)
            events = demos.event_windows(lead=max(1, n_action_steps // 2))[: cfg.valid_windows] if len(demos) else []
            if events:
                out[prefix] = *self._fixed_batch([demos[i] for i, _ in events]), torch.tensor([s for _, s in events])
        return out

    def lr_at(self, step: int, train_seconds: float) -> float:
        """The learning rate of optimizer step ``step`` taken after ``train_seconds`` of training (lr_factor): over
        max_steps when set, else over the max_minutes budget's time fraction, else over all epochs."""
        cfg = self.cfg
        if cfg.max_steps is None and cfg.max_minutes is not None:
            return cfg.lr * lr_factor(step, cfg.warmup_steps, time_fraction=train_seconds / (60 * cfg.max_minutes))
        total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * self.steps_per_epoch
        return cfg.lr * lr_factor(step, cfg.warmup_steps, total_steps=total)

    def _progress_bar(self) -> tqdm:
        """The budget that stops the run: its steps, else its minutes (of training time), else all epochs."""
        cfg, main = self.cfg, self.ranks.is_main
        if cfg.max_steps is None and cfg.max_minutes is not None:
            return tqdm(total=cfg.max_minutes, initial=min(self.train_seconds / 60, cfg.max_minutes), desc="train",
                        unit="min", bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} min{postfix}", disable=not main)
        total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * self.steps_per_epoch
        return tqdm(total=total, initial=self.step, desc="train", unit="step", disable=not main)

    # ---- the loop ----------------------------------------------------------------------------------------
    def _loader(self) -> torch.utils.data.DataLoader:
        """The current epoch's batches of this rank (batch_size / world samples each), after its done ones."""
        cfg = self.cfg
        self.sampler.set_epoch(self.epoch)
        self.train_set.set_epoch(self.epoch)  # before the workers start: they copy the dataset
        return torch.utils.data.DataLoader(self.train_set, batch_size=cfg.batch_size // self.ranks.world,
                                           sampler=self.sampler, num_workers=cfg.num_workers,
                                           pin_memory=self.device.type == "cuda",
                                           drop_last=len(self.train_set) > cfg.batch_size)

    def train(self) -> dict:
        """Train to the end of the budget. The first Ctrl-C or SIGTERM ends the run after the step in progress,
        with a checkpoint, by raising TrainingInterrupted (the same command resumes); a second one at once."""
        try:
            with StopRequests() as stop:
                progress = self._train(stop)
            distributed.barrier()  # no rank leaves while rank 0 still writes
            return progress
        finally:
            distributed.stop()

    def _train(self, stop: StopRequests) -> dict:
        cfg = self.cfg
        if cfg.max_minutes is not None and self.train_seconds > 60 * cfg.max_minutes:
            print(f"the run has trained {self.train_seconds / 60:.1f} min of its {cfg.max_minutes} min budget: done")
            return self.progress()
        if cfg.max_steps is not None and self.step >= cfg.max_steps:
            print(f"the run has taken {self.step} of its max_steps = {cfg.max_steps} steps: done")
            return self.progress()
        main = self.ranks.is_main
        bar = self._progress_bar()
        by_minutes = cfg.max_steps is None and cfg.max_minutes is not None
        lr, done, stopped = self.lr_at(self.step, self.train_seconds), False, False
        while self.epoch < cfg.epochs and not done and not stopped:
            # the budget's clock runs from here to the epoch's last step: its end (validation, evaluation,
            # checkpoint) is not counted
            t_start, seconds_before = self.clock(), self.train_seconds
            # the epoch's batches depend on the seed and the epoch only, so a resumed epoch skips the ones done
            loader = self._loader()
            self.policy.train()
            losses, waited, t_epoch = [], 0.0, time.monotonic()
            for batch, wait in timed(itertools.islice(loader, self.epoch_step, None)):
                waited += wait
                with autocast(self.device, cfg.precision):
                    loss, info = self.model(batch)  # the policy moves the batch to its device
                step_loss = distributed.mean(info["loss"], self.device)  # the global batch's
                self._check_finite("loss", step_loss)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip, foreach=True))
                self._check_finite("gradient norm", grad_norm)
                # by time: the ranks' clocks differ slightly, their mean rate is every rank's
                lr = distributed.mean(self.lr_at(self.step, self.train_seconds), self.device) \
                    if by_minutes and self.ranks.world > 1 else self.lr_at(self.step, self.train_seconds)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                self.optimizer.step()
                self.step += 1
                self.epoch_step += 1
                losses.append(step_loss)
                if main:
                    decay = ema_decay_at(self.step, cfg.ema_power, cfg.ema_decay)
                    self.ema.update(self.policy, decay)
                    self.tensorboard.add_scalar("train/loss", step_loss, self.step)
                    self.tensorboard.add_scalar("train/grad_norm", grad_norm, self.step)
                    self.tensorboard.add_scalar("train/lr", lr, self.step)  # the rate this step took
                    self.tensorboard.add_scalar("train/ema_decay", decay, self.step)
                self.train_seconds = seconds_before + self.clock() - t_start
                if main:
                    if by_minutes:
                        bar.update(min(self.train_seconds / 60, cfg.max_minutes) - bar.n)
                    else:
                        bar.update(1)
                    bar.set_postfix(loss=f"{step_loss:.4f}", lr=f"{lr:.2e}", step=self.step, epoch=self.epoch)
                out_of_time, stopped = distributed.any_rank((  # every rank stops at the same step
                    cfg.max_minutes is not None and self.train_seconds > 60 * cfg.max_minutes,
                    stop.requested is not None), self.device)
                if stopped:
                    break
                if (cfg.max_steps is not None and self.step >= cfg.max_steps) or out_of_time:
                    done = True
                    break
            finished = self.epoch_step >= len(loader)  # else stopped inside the epoch
            if finished:
                self.epoch, self.epoch_step = self.epoch + 1, 0
            done = done or self.epoch >= cfg.epochs  # the end of the run, whichever budget ends it
            record = {"epoch": self.epoch, "step": self.step, "loss": float(np.mean(losses)),
                      "lr": lr,  # the rate the epoch's last step took
                      # of this rank's epoch (rank 0's in the log): the time spent waiting for batches
                      "data_wait_fraction": waited / max(time.monotonic() - t_epoch, 1e-9)}
            if main:
                self._end_of_epoch(record, finished, done, stopped)
            distributed.barrier()  # the others wait for rank 0's evaluation and checkpoint
        bar.close()
        if main:
            self.tensorboard.close()
            self._tensorboard = None
        if stopped:
            raise TrainingInterrupted(f"{self.out}: training stopped by {stop.requested or 'another rank'} at step "
                                      f"{self.step} (epoch {self.epoch}) with a checkpoint; the same command resumes")
        return self.progress()

    def _end_of_epoch(self, record: dict, finished: bool, done: bool, stopped: bool = False) -> None:
        """Rank 0: validation errors (every valid_every epochs and at the end), evaluate (every eval_every epochs and
        at the end; checkpoints/best by its success, a tie to the later), log, checkpoint (every checkpoint_every, at
        the end, and when stopped on request)."""
        cfg = self.cfg
        record["train_seconds"] = round(self.train_seconds, 1)  # the budget's time so far
        if cfg.valid_every and (done or (finished and self.epoch % cfg.valid_every == 0)):
            t0 = time.monotonic()
            if self.valid_batch is not None:
                record.update(validation_errors(self.ema.model, *self.valid_batch))
                record.update(image_effect(self.ema.model, *self.valid_batch))
            for prefix, (batch, noise, at) in self.event_batches.items():
                record.update(validation_errors(self.ema.model, batch, noise, at, prefix))
            record["valid_seconds"] = round(time.monotonic() - t0, 1)
        if cfg.eval_every and (done or (finished and self.epoch % cfg.eval_every == 0)):
            t0 = time.monotonic()
            summary = self.evaluate(self.ema.model)
            record["eval_seconds"] = round(time.monotonic() - t0, 1)
            record["eval_success"] = summary["success_rate"]
            if summary["success_rate"] >= self.best:
                self.best = summary["success_rate"]
                self.save("best")
        self.log(record)
        if done or stopped or (finished and (self.epoch % cfg.checkpoint_every == 0 or self.epoch >= cfg.epochs)):
            self.save("last")

    def progress(self) -> dict:
        return {"epoch": self.epoch, "step": self.step, "best_success": self.best}

    def _check_finite(self, what: str, value: float) -> None:
        """Stop before a non-finite value reaches the weights: no optimizer step, no checkpoint from this state."""
        if not math.isfinite(value):
            if self.ranks.is_main:
                self.tensorboard.close()
            raise UserError(f"{self.out}: non-finite {what} ({value}) at step {self.step + 1} (epoch {self.epoch}); "
                            f"training stopped, no checkpoint written from this state (lower --lr, check the data)")
