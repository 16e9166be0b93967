"""The comparison driver: tasks x methods x demos x seeds, each cell trained once and evaluated at each table tilt,
one results table (``table.md`` + ``results.json``).

    e3flow compare --tasks stack_blocks,storing_toys --methods e3flow,sdp,e3flow_pcd,dp,dp3 --demos 10,25,50 \\
        --seeds 0,1,2 --tilt-deg 0,10 --train-minutes 30 --episodes 50 --out results/compare [--workers 2]

Layout under OUT:

- ``data/<task>_<N>demos[_dart].hdf5``: N scripted demos per twin task, with the task's execution noise (``_dart``;
  apps.job.DEMO_NOISE, envs/collect.py) or none, N chosen so that the file's training split (collect keeps ~10% as
  held-out ``mask/valid``) holds max(--demos) demos; a complete file is reused, and a cell that has started keeps
  the file it started on (its train_config.json);
- ``runs/<task>/<method>/<demos>demos_seed<seed>/``: the trainer's run folder (resumes from checkpoints/last),
  ``trained.json`` once its budget is spent (written atomically; the cell is not trained again for the same budget),
  ``eval_tilt<deg>/summary.json`` per tilt (envs/evaluate.py's summary plus the checkpoint step it scored; reused
  when the episode count, the step cut and the step match), ``failed.json`` where a cell stopped with an error;
- ``table.md``, ``results.json``: rebuilt from those files after every cell, so an interrupted run leaves a valid
  partial table, and several invocations (other methods, other demo counts, ``--shard``) on one OUT make one table.

Every method is a set of TrainConfig overrides (:data:`METHODS`); there is one trainer and one runner. Every
twin cell is scored on the same episode seeds EVAL_SEED .. EVAL_SEED + episodes - 1, checked disjoint from the
demo file's collection seeds.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import platform
import os
import re
import time
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np
import torch

from apps.job import (JOB_LR, JOB_OBS_STEPS, add_noise_arguments, collect_demos, collection_seeds, demo_file_path,
                      demo_noise, noise_suffix)
from e3flow import distributed
from e3flow.errors import UserError
from e3flow.files import atomic_write
from e3flow.train import CHOICES, TrainConfig, Trainer
from envs import TASK_ENVS
from envs.evaluate import evaluate, mcnemar_exact_p, wilson_interval
from envs.seeds import EVAL_SEED, VALID_SEED, check_disjoint


class Method(NamedTuple):
    overrides: dict
    """TrainConfig fields that make the method (the rest is the cell's common recipe)."""
    label: str


#: the compared methods: each one TrainConfig overrides on the same trainer, data and runner
METHODS: dict[str, Method] = {
    "e3flow": Method({}, "E3Flow (rectified flow RF-10, FEM)"),
    "sdp": Method({"method": "ddpm"}, "SDP setting: E3Flow's network, DDPM-100"),
    "sdp_ddim": Method({"method": "ddim"}, "SDP setting: E3Flow's network, DDIM-10"),
    "e3flow_pcd": Method({"fusion": "none"}, "E3Flow PCD only (no image, RF-10)"),
    "e3flow_cat": Method({"fusion": "cat"}, "E3Flow, image by concatenation (RF-10)"),
    "e3flow_wrist": Method({"wrist_vectors": 4}, "E3Flow + 4 wrist-image vectors in the gripper frame (RF-10, FEM)"),
    "meanflow": Method({"method": "meanflow"}, "E3Flow's network, MeanFlow-1"),
    "dp": Method({"architecture": "dp", "method": "ddpm"}, "DP (2 cameras' images, CNN U-Net, DDPM-100)"),
    "dp3": Method({"architecture": "dp3", "method": "ddim"}, "DP3 (point MLP, CNN U-Net, DDIM-10)"),
}

#: The paper's success rates (%), for context beside our rows, from ../shared/paper/e3flow-paper.tex. They were
#: measured on other tasks (MimicGen) or on the real arm, with other budgets and hardware: context, not a target.
PAPER_REFERENCE = {
    # table "Success rates of different methods on various tasks" (tab:realsr): the real PIPER arm, 50
    # teleoperated demos per task, 20 rollouts; the SDP variant is not stated there
    "real_robot": {
        "e3flow": {"storing_toys": 70, "bottle_place": 80, "stack_blocks": 95, "assembly": 60},
        "sdp": {"storing_toys": 60, "bottle_place": 65, "stack_blocks": 85, "assembly": 40},
        "dp": {"storing_toys": 0, "bottle_place": 10, "stack_blocks": 35, "assembly": 20},
    },
    # table 1 (label table1): eight MimicGen tasks, 100 demos, 3 seeds, the maximum success reported, one H20 GPU;
    # meanflow from table 5 (table5), the fusion ablations' averages from table 4 (table4: PCD RF 75.88, cat RF 72.36)
    "mimicgen": {
        "tasks": ("Coffee_D2", "Coffee_Preparation_D1", "Hammer_Cleanup_D1", "Mug_Cleanup_D1", "Nut_Assembly_D0",
                  "Square_D2", "Stack_D1", "Stack_Three_D1"),
        "dp3": (34, 8, 56, 22, 12, 6, 58, 8),
        "dp": (44, 64, 48, 46, 54, 10, 82, 32),
        "sdp_ddim": (56, 50, 74, 38, 88, 58, 100, 94),
        "sdp": (63, 56, 74, 60, 92, 64, 100, 98),
        "e3flow": (64, 60, 84, 60, 94, 70, 100, 100),
        "meanflow": (32, 22, 70, 50, 74, 26, 98, 64),
        "average_only": {"e3flow_pcd": 75.88, "e3flow_cat": 72.36},
    },
    # table 3 (table3): trained on the level table, zero-shot at a 10-degree tilt; (0 deg, 10 deg) per task
    "tilt": {
        "tasks": ("Coffee_D2", "Square_D2", "Nut_Assembly_D0", "Hammer_Cleanup_D1"),
        "dp": ((44, 6), (10, 0), (54, 3), (48, 18)),
        "sdp": ((63, 32), (64, 29), (92, 39), (74, 53)),
        "e3flow": ((64, 38), (70, 34), (94, 52), (84, 58)),
    },
}

BUDGET_NOTE = {
    "minutes": "equal training minutes per cell, minutes of training steps (the per-epoch validation and "
               "checkpoints are not counted: a slow sampler costs no training time); on this CPU the baselines' "
               "steps are 6-11x cheaper than E3Flow's (docs/policy.md), so at equal minutes they take 6-11x more "
               "steps; equal minutes is the fair budget on one machine",
    "steps": "equal optimizer steps per cell, NOT equal compute: the baselines' steps are 6-11x cheaper than "
             "E3Flow's on this CPU (docs/policy.md), so they train in a fraction of its time",
}
DP_NO_HEAD_IMAGE = "skipped: the demo file has no head_image (re-collect with a collect.py that records it)"
ROBOSUITE_MISSING = ("skipped: robosuite is not importable here (the mimicgen extra; MimicGen's own task classes "
                     "need its GitHub packages: ../shared/notes/platform-facts.md)")
NO_TILT_IN_ROBOSUITE = "skipped: the robosuite runner has no table tilt"


# ---- input ---------------------------------------------------------------------------------------------------
class Task(NamedTuple):
    name: str
    """As given: a twin task name, or mimicgen:<path>."""
    env_id: str | None
    """The twin's env id (None for a MimicGen file)."""
    mimicgen_file: Path | None

    @property
    def slug(self) -> str:
        """Its folder name under OUT/runs."""
        if self.mimicgen_file is None:
            return self.name
        return "mimicgen_" + re.sub(r"[^A-Za-z0-9_.-]", "_", self.mimicgen_file.stem)


def parse_tasks(text: str) -> list[Task]:
    tasks = []
    for name in _items("--tasks", text):
        if name.startswith("mimicgen:"):
            path = Path(name[len("mimicgen:"):])
            if not path.is_file():
                raise UserError(f"--tasks {name}: no converted MimicGen file at {path} (e3flow mimicgen-convert)")
            tasks.append(Task(name, None, path))
        elif name in TASK_ENVS:
            tasks.append(Task(name, TASK_ENVS[name], None))
        else:
            raise UserError(f"--tasks: unknown task {name!r}; the twin tasks are {', '.join(sorted(TASK_ENVS))}, "
                            f"or mimicgen:<converted .hdf5>")
    if len({t.slug for t in tasks}) != len(tasks):
        raise UserError(f"--tasks {text}: a task is named twice")
    return tasks


def parse_methods(text: str) -> list[str]:
    methods = _items("--methods", text)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise UserError(f"--methods: unknown method(s) {', '.join(unknown)}; the methods are {', '.join(METHODS)}")
    return methods


def parse_numbers(option: str, text: str, kind=int, low: float | None = None) -> list:
    values = []
    for item in _items(option, text):
        try:
            value = kind(item)
        except ValueError:
            raise UserError(f"{option} {text}: {item!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not math.isfinite(value) or (low is not None and value < low):
            raise UserError(f"{option} {text}: {item!r} must be a finite number" + (f" >= {low}" if low is not None
                                                                                      else ""))
        values.append(value)
    return values


def _items(option: str, text: str) -> list[str]:
    items = [s.strip() for s in str(text).split(",")]
    if not all(items):
        raise UserError(f"{option} {text!r}: give a comma-separated list without empty items")
    if len(set(items)) != len(items):
        raise UserError(f"{option} {text}: an item is given twice")
    return items


class Spec(NamedTuple):
    """One invocation's grid and recipe."""
    tasks: list[Task]
    methods: list[str]
    demos: list[int]
    seeds: list[int]
    tilts: list[float]
    train_minutes: float | None
    train_steps: int | None
    episodes: int
    out: Path
    workers: int = 2
    preset: str = "cpu"
    lr: float = JOB_LR
    device: str = "auto"
    max_eval_steps: int | None = None
    record: int = 0
    shard: tuple[int, int] = (0, 1)
    noise_pos: float | None = None  # the demos' execution noise (envs/collect.py --noise-pos, --noise-rot-deg);
    noise_rot_deg: float | None = None  # None: each task's (apps.job.DEMO_NOISE)
    processes: int = 1  # training processes per cell, the batch split over them (distributed.launch)

    @property
    def budget(self) -> str:
        return "steps" if self.train_steps is not None else "minutes"


def spec_from_args(args: argparse.Namespace) -> Spec:
    minutes, steps = args.train_minutes, args.train_steps
    if minutes is None and steps is None:
        minutes = 30.0
    if minutes is not None and not (math.isfinite(minutes) and minutes > 0):
        raise UserError(f"--train-minutes {minutes}: must be > 0")
    if steps is not None and steps < 1:
        raise UserError(f"--train-steps {steps}: must be at least 1")
    for option, value, low in (("--episodes", args.episodes, 1), ("--workers", args.workers, 1),
                               ("--train-processes", args.train_processes, 1),
                               ("--record", args.record, 0), ("--max-eval-steps", args.max_eval_steps, 1)):
        if value is not None and value < low:
            raise UserError(f"{option} {value}: must be at least {low}")
    for option, value in (("--noise-pos", args.noise_pos), ("--noise-rot-deg", args.noise_rot_deg)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise UserError(f"{option} {value}: must be >= 0 (0 and 0: demos without execution noise)")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise UserError(f"--lr {args.lr}: must be > 0")
    if args.preset not in CHOICES["preset"]:
        raise UserError(f"--preset {args.preset}: one of {', '.join(CHOICES['preset'])}")
    match = re.fullmatch(r"(\d+)/(\d+)", args.shard or "0/1")
    if not match or not int(match[1]) < int(match[2]):
        raise UserError(f"--shard {args.shard}: K/N with 0 <= K < N (this process runs cells K, K + N, ...)")
    return Spec(tasks=parse_tasks(args.tasks), methods=parse_methods(args.methods),
                demos=parse_numbers("--demos", args.demos, int, 1), seeds=parse_numbers("--seeds", args.seeds, int, 0),
                tilts=parse_numbers("--tilt-deg", args.tilt_deg, float), train_minutes=minutes, train_steps=steps,
                episodes=args.episodes, out=Path(args.out), workers=args.workers, preset=args.preset, lr=args.lr,
                device=args.device, max_eval_steps=args.max_eval_steps, record=args.record,
                shard=(int(match[1]), int(match[2])), noise_pos=args.noise_pos, noise_rot_deg=args.noise_rot_deg,
                processes=args.train_processes)


# ---- data ----------------------------------------------------------------------------------------------------
def valid_count(n: int) -> int:
    """Held-out demos of a file of n (envs/collect.py's write_dataset: ~10%, at least 1 when n > 1)."""
    return max(1, round(0.1 * n)) if n > 1 else 0


def demos_to_collect(train_demos: int) -> int:
    """The smallest file whose training split holds ``train_demos`` demos."""
    n = train_demos
    while n - valid_count(n) < train_demos:
        n += 1
    return n


def train_split(data: Path) -> list[str]:
    with h5py.File(data, "r") as f:
        if "mask/train" not in f:
            return list(f["data"])
        return [n.decode() if isinstance(n, bytes) else n for n in f["mask/train"][:]]


def has_head_image(data: Path) -> bool:
    with h5py.File(data, "r") as f:
        return all("obs/head_image" in f["data"][name] for name in f["data"])


def twin_files(spec: Spec, task: Task) -> dict[int, Path]:
    """Complete demo files of a twin task under OUT/data with the spec's execution noise (collect writes
    atomically; apps.job.demo_file_path names them): demos in the file -> path."""
    suffix = noise_suffix(*demo_noise(task.name, spec.noise_pos, spec.noise_rot_deg))
    found = {}
    for path in sorted((spec.out / "data").glob(f"{task.name}_*demos{suffix}.hdf5")):
        m = re.fullmatch(rf"{re.escape(task.name)}_(\d+)demos{suffix}\.hdf5", path.name)
        if m:
            found[int(m[1])] = path
    return found


def prepare_data(spec: Spec, task: Task) -> Path:
    """The demo file of a task: a MimicGen task's own file; for a twin task the largest complete file under
    OUT/data whose training split holds max(--demos) demos, else one collected now (envs/collect.py)."""
    if task.mimicgen_file is not None:
        return task.mimicgen_file
    need = max(spec.demos)
    for n, path in sorted(twin_files(spec, task).items(), reverse=True):
        if len(train_split(path)) >= need:
            return path
    n = demos_to_collect(need)
    noise = demo_noise(task.name, spec.noise_pos, spec.noise_rot_deg)
    data = demo_file_path(spec.out / "data", task.name, n, *noise)
    if spec.shard[1] > 1:  # the shards of a job array would race for the same file
        raise UserError(f"--shard {spec.shard[0]}/{spec.shard[1]}: no {task.name} demo file with {need} training demos "
                        f"under {spec.out / 'data'}; collect it first (the same command with --collect-only)")
    data.parent.mkdir(parents=True, exist_ok=True)
    print(f"compare: collecting {n} {task.name} demos ({need} for training, {valid_count(n)} held out) -> {data}",
          flush=True)
    collect_demos(task.name, n, data, spec.workers, *noise)
    return data


# ---- cells ---------------------------------------------------------------------------------------------------
class Cell(NamedTuple):
    task: Task
    method: str
    demos: int
    seed: int

    def folder(self, out: Path) -> Path:
        return out / "runs" / self.task.slug / self.method / f"{self.demos}demos_seed{self.seed}"


def plan(spec: Spec) -> list[Cell]:
    """Every cell, seed first (a run cut short has every method at the first seed), then task, demos, method."""
    return [Cell(task, method, demos, seed) for seed in spec.seeds for task in spec.tasks
            for demos in sorted(spec.demos, reverse=True) for method in spec.methods]


def train_config(spec: Spec, cell: Cell, data: Path) -> TrainConfig:
    """The cell's TrainConfig: the default job's recipe (apps/job.py), its budget, and the method's overrides."""
    return TrainConfig(task=cell.task.name, data=str(data), out=str(cell.folder(spec.out)), preset=spec.preset,
                       seed=cell.seed, n_demos=cell.demos, lr=spec.lr, batch_size=16, warmup_steps=50,
                       n_obs_steps=JOB_OBS_STEPS, checkpoint_every=1, max_minutes=spec.train_minutes,
                       max_steps=spec.train_steps, epochs=10_000, device=spec.device, **METHODS[cell.method].overrides)


def cell_data(spec: Spec, cell: Cell, data: Path) -> Path:
    """A cell that has started keeps its own demo file (the trainer resumes only with its settings)."""
    saved = cell.folder(spec.out) / "train_config.json"
    if saved.is_file():
        started_on = Path(TrainConfig.from_json(saved).data)
        if started_on.is_file():
            return started_on
    return data


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: Path(f).write_text(json.dumps(value, indent=2)))


def trained_marker(folder: Path, spec: Spec) -> dict | None:
    """trained.json when the cell has spent this budget."""
    marker = read_json(folder / "trained.json")
    if marker and marker.get("max_minutes") == spec.train_minutes and marker.get("max_steps") == spec.train_steps:
        return marker
    return None


def train_rank(cfg: TrainConfig) -> dict:
    """One rank's training of a cell to its budget (module level: distributed.launch sends it to its processes);
    the marker's contents."""
    trainer = Trainer(cfg)
    progress = trainer.train()
    return {"step": progress["step"], "epoch": progress["epoch"], "train_seconds": round(trainer.train_seconds, 1),
            "max_minutes": cfg.max_minutes, "max_steps": cfg.max_steps, "train_demos": len(trainer.train_set.names),
            "data": cfg.data, "architecture": cfg.architecture, "method": cfg.method, "fusion": cfg.fusion,
            "preset": cfg.preset, "lr": cfg.lr, "batch_size": cfg.batch_size,
            "finished": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def train_cell(cfg: TrainConfig, processes: int) -> dict:
    """Train (or resume) one cell in ``processes`` processes, the batch split over them (distributed.launch)."""
    t0 = time.monotonic()
    marker = distributed.launch(train_rank, processes, cfg)
    return {**marker, "processes": processes, "wall_seconds_this_call": round(time.monotonic() - t0, 1)}


def tilt_dir(folder: Path, tilt: float) -> Path:
    return folder / f"eval_tilt{tilt:g}"


def reusable_summary(path: Path, spec: Spec, step: int) -> dict | None:
    s = read_json(path)
    if s and s.get("episodes") == spec.episodes and s.get("compare", {}).get("checkpoint_step") == step \
            and s["compare"].get("max_eval_steps") == spec.max_eval_steps:
        return s
    return None


@functools.cache
def robosuite_importable() -> bool:
    try:
        import robosuite  # noqa: F401
    except Exception:  # an ImportError, or a broken mujoco under it
        return False
    return True


def evaluate_cell(spec: Spec, cell: Cell, tilt: float, folder: Path) -> dict:
    """One evaluation of the cell's checkpoints/last -> its summary (written to eval_tilt<deg>/summary.json)."""
    checkpoint = folder / "checkpoints" / "last"
    out_dir = tilt_dir(folder, tilt)
    if cell.task.mimicgen_file is None:
        from e3flow.devices import resolve_device

        return evaluate(None, cell.task.env_id, spec.episodes, out_dir, record=spec.record, tilt_deg=tilt,
                        max_steps=spec.max_eval_steps, workers=spec.workers, checkpoint=checkpoint,
                        device=resolve_device(spec.device))
    from e3flow.policy import E3FlowPolicy
    from envs.mimicgen import evaluate_robosuite

    with h5py.File(cell.task.mimicgen_file, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    policy = E3FlowPolicy.from_pretrained(checkpoint).eval()
    try:
        s = evaluate_robosuite(policy, env_args, spec.episodes, tuple(env_args.get("cameras", ["agentview"])),
                               spec.max_eval_steps or 400, seed0=EVAL_SEED)
    except Exception as e:  # robosuite's own errors (e.g. an env class MimicGen's packages would register)
        raise UserError(f"robosuite evaluation of {env_args.get('env_name')}: {type(e).__name__}: {e}") from e
    wins = sum(bool(e["success"]) for e in s["episodes_detail"])
    summary = {"env_id": env_args.get("env_name"), "tilt_deg": 0.0, **s,
               "success_ci95": wilson_interval(wins, s["episodes"]), "latency_ms_per_chunk": None, "stages": None}
    write_json(out_dir / "summary.json", summary)
    return summary


def eval_skip_reason(cell: Cell, tilt: float) -> str | None:
    if cell.task.mimicgen_file is not None:
        if tilt != 0:
            return NO_TILT_IN_ROBOSUITE
        if not robosuite_importable():
            return ROBOSUITE_MISSING
    return None


def cell_skip_reason(cell: Cell, data: Path) -> str | None:
    if METHODS[cell.method].overrides.get("architecture") == "dp" and not has_head_image(data):
        return DP_NO_HEAD_IMAGE
    return None


def run_cell(spec: Spec, cell: Cell, data: Path) -> None:
    """Train the cell unless trained.json says it has spent this budget, then evaluate each tilt unless its
    summary is reusable. A UserError (a diverged run, changed settings) is kept in failed.json and the run goes on;
    skipped cells write nothing."""
    folder = cell.folder(spec.out)
    data = cell_data(spec, cell, data)
    if cell_skip_reason(cell, data):
        return
    marker = trained_marker(folder, spec)
    try:
        if marker is None:
            print(f"compare: training {cell.task.name} {cell.method} {cell.demos} demos seed {cell.seed}", flush=True)
            marker = train_cell(train_config(spec, cell, data), spec.processes)
            write_json(folder / "trained.json", marker)
        (folder / "failed.json").unlink(missing_ok=True)
        for tilt in spec.tilts:
            if eval_skip_reason(cell, tilt) or reusable_summary(tilt_dir(folder, tilt) / "summary.json", spec,
                                                                 marker["step"]):
                continue
            print(f"compare: evaluating {cell.task.name} {cell.method} {cell.demos} demos seed {cell.seed} at "
                  f"{tilt:g} deg, {spec.episodes} episodes", flush=True)
            t0 = time.monotonic()
            summary = evaluate_cell(spec, cell, tilt, folder)
            summary["compare"] = {"checkpoint_step": marker["step"], "max_eval_steps": spec.max_eval_steps,
                                  "eval_seconds": round(time.monotonic() - t0, 1), "first_seed": EVAL_SEED}
            write_json(tilt_dir(folder, tilt) / "summary.json", summary)
    except UserError as e:
        print(f"compare: {cell.task.name} {cell.method} {cell.demos} demos seed {cell.seed} failed: {e}", flush=True)
        write_json(folder / "failed.json", {"error": str(e)})


# ---- the table -----------------------------------------------------------------------------------------------
def paper_note(task: Task, method: str, tilt: float) -> str:
    """The paper's figures for this method, named by their table (context: other tasks or the real arm)."""
    notes = []
    mimic, tilted = PAPER_REFERENCE["mimicgen"], PAPER_REFERENCE["tilt"]
    env_name = None
    if task.mimicgen_file is not None:
        with h5py.File(task.mimicgen_file, "r") as f:
            env_name = json.loads(f["data"].attrs.get("env_args", "{}")).get("env_name")
    if tilt == 0:
        if task.mimicgen_file is None and task.name in PAPER_REFERENCE["real_robot"].get(method, {}):
            notes.append(f"real arm {PAPER_REFERENCE['real_robot'][method][task.name]}")
        if method in mimic and env_name in mimic["tasks"]:
            notes.append(f"MimicGen {env_name} {mimic[method][mimic['tasks'].index(env_name)]}")
        elif method in mimic:
            notes.append(f"MimicGen avg {np.mean(mimic[method]):.1f}")
        elif method in mimic["average_only"]:
            notes.append(f"MimicGen avg {mimic['average_only'][method]:.1f} (ablation)")
    elif method in tilted:
        pairs = tilted[method]
        if env_name in tilted["tasks"]:
            lo, hi = pairs[tilted["tasks"].index(env_name)]
            notes.append(f"MimicGen {env_name} 0/10 deg: {lo}/{hi}")
        else:
            notes.append(f"MimicGen 10 deg avg {np.mean([p[1] for p in pairs]):.1f} "
                         f"(0 deg {np.mean([p[0] for p in pairs]):.1f})")
    return "; ".join(notes) or "-"


def cell_records(spec: Spec, cells: list[Cell], data: dict[str, Path]) -> list[dict]:
    """One record per (cell, tilt) from the files under OUT: the planned cells, and the other cells found there."""
    planned = {(c.task.slug, c.method, c.demos, c.seed): c for c in cells}
    tasks = {t.slug: t for t in spec.tasks}
    for folder in sorted((spec.out / "runs").glob("*/*/*demos_seed*")):
        m = re.fullmatch(r"(\d+)demos_seed(\d+)", folder.name)
        slug, method = folder.parent.parent.name, folder.parent.name
        key = (slug, method, int(m[1]), int(m[2])) if m else None
        if key and key not in planned and method in METHODS and (folder / "train_config.json").is_file():
            saved = TrainConfig.from_json(folder / "train_config.json")
            task = tasks.get(slug) or (Task(saved.task, TASK_ENVS[saved.task], None) if saved.task in TASK_ENVS
                                       else Task(saved.task, None, Path(saved.data)))
            planned[key] = Cell(task, method, key[2], key[3])
    records = []
    for cell in planned.values():
        folder = cell.folder(spec.out)
        marker = read_json(folder / "trained.json")
        failed = read_json(folder / "failed.json")
        cdata = data.get(cell.task.slug)
        cdata = cell_data(spec, cell, cdata) if cdata is not None else None
        tilts = sorted({*spec.tilts, *(float(p.name[len("eval_tilt"):]) for p in folder.glob("eval_tilt*")
                                       if (p / "summary.json").is_file())})
        for tilt in tilts:
            rec = {"task": cell.task.name, "method": cell.method, "demos": cell.demos, "seed": cell.seed,
                   "tilt_deg": tilt, "folder": str(folder)}
            summary = read_json(tilt_dir(folder, tilt) / "summary.json")
            skip = ((cdata is not None and cdata.is_file() and cell_skip_reason(cell, cdata))
                    or eval_skip_reason(cell, tilt))
            if skip:
                rec.update(status="skipped", reason=skip)
            elif summary and "compare" in summary:
                wins = sum(bool(e["success"]) for e in summary.get("episodes_detail", [])) \
                    if "episodes_detail" in summary else round(summary["success_rate"] * summary["episodes"])
                rec.update(status="done", successes=wins, episodes=summary["episodes"],
                           success_rate=summary["success_rate"], success_ci95=summary["success_ci95"],
                           latency_ms_per_chunk=summary.get("latency_ms_per_chunk"), stages=summary.get("stages"),
                           mean_ik_failures=summary.get("mean_ik_failures"),
                           checkpoint_step=summary["compare"]["checkpoint_step"],
                           max_eval_steps=summary["compare"]["max_eval_steps"])
            elif failed:
                rec.update(status="failed", reason=f"failed: {failed['error']}")
            else:
                rec.update(status="pending")
            if marker:
                rec["train"] = {k: marker[k] for k in ("step", "epoch", "train_seconds", "max_minutes", "max_steps",
                                                       "train_demos")} | {"data": marker.get("data")}  # older: none
            records.append(rec)
    return records


def rows_from(records: list[dict], tasks: dict[str, Task]) -> list[dict]:
    """One row per (task, method, demos, tilt): pooled k/n, the mean rate over seeds and the per-seed values."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["task"], r["method"], r["demos"], r["tilt_deg"]), []).append(r)
    rows = []
    for (task, method, demos, tilt), recs in groups.items():
        recs = sorted(recs, key=lambda r: r["seed"])
        done = [r for r in recs if r["status"] == "done"]
        row = {"task": task, "method": method, "label": METHODS[method].label, "demos": demos, "tilt_deg": tilt,
               "seeds": [r["seed"] for r in recs], "per_seed": [
                   {k: r.get(k) for k in ("seed", "status", "reason", "successes", "episodes", "success_rate",
                                          "success_ci95") if k in r} for r in recs]}
        if done:
            k, n = sum(r["successes"] for r in done), sum(r["episodes"] for r in done)
            stages = {}
            for r in done:
                for name, count in (r["stages"] or {}).items():
                    stages[name] = stages.get(name, 0) + count
            trained = [r["train"] for r in done if "train" in r]
            latencies = [r["latency_ms_per_chunk"] for r in done if r["latency_ms_per_chunk"] is not None]
            row.update(successes=k, episodes=n, success_rate=float(np.mean([r["success_rate"] for r in done])),
                       # one seed: the summary's own interval; several: Wilson on the pooled episodes
                       success_ci95=done[0]["success_ci95"] if len(done) == 1 else wilson_interval(k, n),
                       seeds_done=len(done), stages=stages or None,
                       latency_ms_per_chunk=float(np.mean(latencies)) if latencies else None,
                       train_minutes=float(np.mean([t["train_seconds"] for t in trained])) / 60 if trained else None,
                       train_steps=float(np.mean([t["step"] for t in trained])) if trained else None,
                       train_demos=sorted({t["train_demos"] for t in trained}),
                       data_files=sorted({Path(t["data"]).name for t in trained if t.get("data")}),
                       budget={"max_minutes": trained[0]["max_minutes"], "max_steps": trained[0]["max_steps"]}
                       if trained else None)
        statuses = sorted({r["status"] for r in recs})
        row["status"] = "done" if statuses == ["done"] else ", ".join(statuses)
        reasons = sorted({r["reason"] for r in recs if r.get("reason")})
        if reasons:
            row["reason"] = "; ".join(reasons)
        task_obj = tasks.get(task) or Task(task, TASK_ENVS.get(task), None)
        row["paper"] = paper_note(task_obj, method, tilt) if task_obj.mimicgen_file is None or \
            task_obj.mimicgen_file.is_file() else "-"
        rows.append(row)
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(rows, key=lambda r: (r["task"], r["tilt_deg"], -r["demos"], order[r["method"]]))


PAIRED_REFERENCE = "e3flow"


def paired_rows(records: list[dict]) -> list[dict]:
    """E3Flow against each other method on the same episodes, per (task, demos, tilt): the episodes both scored,
    paired by (training seed, episode seed) (seed s of every method trains on the same demo subset), counted as
    both / only one / neither succeeded, and McNemar's exact p on the discordant pairs. Pairing removes the
    scene-to-scene spread that the unpaired intervals carry."""
    def outcomes(recs: list[dict]) -> dict[tuple[int, int], bool]:
        pairs = {}
        for r in recs:
            summary = read_json(tilt_dir(Path(r["folder"]), r["tilt_deg"]) / "summary.json") or {}
            pairs.update({(r["seed"], e["seed"]): bool(e["success"]) for e in summary.get("episodes_detail", [])})
        return pairs

    done: dict[tuple, list[dict]] = {}
    for r in records:
        if r["status"] == "done":
            done.setdefault((r["task"], r["demos"], r["tilt_deg"], r["method"]), []).append(r)
    scored = {key: outcomes(recs) for key, recs in done.items()}  # each summary read once, the reference's too
    rows = []
    for (task, demos, tilt, method), b in scored.items():
        a = scored.get((task, demos, tilt, PAIRED_REFERENCE))
        if method == PAIRED_REFERENCE or a is None:
            continue
        keys = a.keys() & b.keys()
        if not keys:
            continue
        only_a, only_b = sum(a[k] and not b[k] for k in keys), sum(b[k] and not a[k] for k in keys)
        both = sum(a[k] and b[k] for k in keys)
        rows.append({"task": task, "demos": demos, "tilt_deg": tilt, "reference": PAIRED_REFERENCE, "method": method,
                     "seeds": sorted({k[0] for k in keys}), "pairs": len(keys), "both": both,
                     "only_reference": only_a, "only_method": only_b, "neither": len(keys) - both - only_a - only_b,
                     "p_mcnemar": mcnemar_exact_p(only_a, only_b)})
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(rows, key=lambda r: (r["task"], r["tilt_deg"], -r["demos"], order[r["method"]]))


def paired_table(paired: list[dict]) -> list[str]:
    if not paired:
        return []
    ref = paired[0]["reference"]
    return [f"## Paired on the same episodes: {ref} against each method", "",
            f"Pairs: (training seed, episode seed) that both cells scored. McNemar's exact two-sided test on the pairs "
            f"where only one succeeded; p < 0.05: a difference outside chance at 95% (the pooled intervals above "
            f"ignore that both methods meet the same scenes).", "",
            f"| task | demos | tilt | against | training seeds | pairs | both | only {ref} | only the other | neither "
            f"| McNemar p |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
            *(f"| {r['task']} | {r['demos']} | {r['tilt_deg']:g} | {r['method']} | "
              f"{','.join(map(str, r['seeds']))} | {r['pairs']} | {r['both']} | {r['only_reference']} | "
              f"{r['only_method']} | {r['neither']} | {_p_value(r['p_mcnemar'])} |" for r in paired), ""]


def _p_value(p: float) -> str:
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _interval(row) -> str:
    if "success_ci95" not in row:
        return "-"
    lo, hi = row["success_ci95"]
    return f"{100 * lo:.0f}-{100 * hi:.0f}%"


def _success(row) -> str:
    if "successes" not in row:
        return row.get("reason", row["status"])
    text = f"{row['successes']}/{row['episodes']}"
    return text + (f" ({row['status']})" if row["status"] != "done" else "")


def render_table(spec: Spec, rows: list[dict], paired: list[dict]) -> str:
    budget = (f"{spec.train_steps} optimizer steps" + (f" (or {spec.train_minutes:g} min, whichever first)"
                                                        if spec.train_minutes is not None else "")
              if spec.budget == "steps" else f"{spec.train_minutes:g} training minutes")
    lines = [
        "# E3Flow and baselines on the PIPER twin",
        "",
        f"- budget: {budget} per cell; {BUDGET_NOTE[spec.budget]}",
        f"- recipe: {spec.preset} preset, batch 16 (split over {spec.processes} training process"
        f"{'es' if spec.processes > 1 else ''}), peak lr {spec.lr:g}, warm-up 50 steps then cosine over the "
        f"budget (the default job's); demos = training demos (a seeded subset per training seed; the file's held-out demos "
        f"are not trained on)",
        "- demo files: " + (", ".join(f"`{name}`" for name in sorted({f for r in rows for f in r.get("data_files") or []}))
                            or "-") + " (`_dart`: collected with the task's execution noise, apps.job.DEMO_NOISE)",
        f"- evaluation: {spec.episodes} episodes per cell and tilt from seed {EVAL_SEED} (the same seeds for every "
        f"method; disjoint from the demo files' collection seeds, checked)"
        + (f", cut at {spec.max_eval_steps} steps" if spec.max_eval_steps else "")
        + "; checkpoints/last (EMA weights); 95% Wilson interval (several seeds: over the pooled episodes, "
          "rate = mean over seeds); rows of earlier invocations on this OUT keep their own episode count (k/n)",
        f"- machine: {platform.node()}, {os.cpu_count()} CPUs, torch {torch.__version__}"
        + (f", CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "")
        + f"; written {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        "- paper: its figures (%) from ../shared/paper/e3flow-paper.tex (the real-arm table; MimicGen table 1, "
        "table 3 for the tilt, tables 4 and 5 for the ablations) were measured on other tasks or the real arm, with "
        "other budgets and hardware: context, not a target",
        "",
        "| task | method | demos | tilt | success | rate | 95% interval | per seed | train min | steps | "
        "chunk ms | episodes reaching each stage | paper % (context) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per_seed = ", ".join(f"{p['seed']}: " + (_pct(p["success_rate"]) if "success_rate" in p else p["status"])
                             for p in r["per_seed"]) if len(r["per_seed"]) > 1 else "-"
        stages = " / ".join(f"{k} {v}" for k, v in (r.get("stages") or {}).items() if k != "none") or "-"
        lines.append(
            f"| {r['task']} | {r['method']} | {r['demos']}"
            + (f" ({'/'.join(map(str, r['train_demos']))} in the file)"
               if r.get("train_demos") not in (None, [r["demos"]]) else "")
            + f" | {r['tilt_deg']:g} | {_success(r)} | {_pct(r.get('success_rate'))} | {_interval(r)} | {per_seed} | "
            f"{_num(r.get('train_minutes'), '.1f')} | {_num(r.get('train_steps'), '.0f')} | "
            f"{_num(r.get('latency_ms_per_chunk'), '.0f')} | {stages} | {r['paper']} |")
    lines += ["", "Methods: " + "; ".join(f"`{m}` {METHODS[m].label}" for m in METHODS
                                           if any(r["method"] == m for r in rows)), ""]
    for title, axis, fixed, note in (
            ("Data efficiency: success vs training demos", "demos", "tilt_deg", "at tilt 0"),
            ("Tilted table: success vs tilt (trained at 0 deg)", "tilt_deg", "demos", "at the most demos")):
        view = view_table(rows, axis, fixed)
        if view:
            lines += [f"## {title} ({note})", "", *view, ""]
    return "\n".join(lines + paired_table(paired))


def view_table(rows: list[dict], axis: str, fixed: str) -> list[str] | None:
    """Rows (task, method) x columns ``axis`` values, at tilt 0 (demos view) or at each (task, method)'s largest
    demo count (tilt view); None unless some (task, method) has several values of the axis."""
    values = sorted({r[axis] for r in rows}, reverse=False)
    if len(values) < 2:
        return None
    keep = {}
    for r in rows:
        if fixed == "tilt_deg" and r["tilt_deg"] != 0:
            continue
        keep.setdefault((r["task"], r["method"]), []).append(r)
    out = []
    for (task, method), rs in keep.items():
        if fixed == "demos":
            top = max(r["demos"] for r in rs)
            rs = [r for r in rs if r["demos"] == top]
        cells = {r[axis]: r for r in rs}
        if len(cells) < 2:
            continue
        out.append(f"| {task} | {method}" + (f" ({max(r['demos'] for r in rs)} demos)" if fixed == "demos" else "")
                   + " | " + " | ".join(
                       (f"{_pct(cells[v].get('success_rate'))} ({_interval(cells[v])})" if "successes" in cells[v]
                        else cells[v]["status"]) if v in cells else "-" for v in values) + " |")
    if not out:
        return None
    head = "| task | method | " + " | ".join(f"{v:g} {'demos' if axis == 'demos' else 'deg'}" for v in values) + " |"
    return [head, "|---|---|" + "---|" * len(values), *out]


def write_results(spec: Spec, cells: list[Cell], data: dict[str, Path]) -> dict:
    records = cell_records(spec, cells, data)
    rows = rows_from(records, {t.name: t for t in spec.tasks})
    paired = paired_rows(records)
    results = {"config": {"tasks": [t.name for t in spec.tasks], "methods": spec.methods, "demos": spec.demos,
                          "seeds": spec.seeds, "tilt_deg": spec.tilts, "budget": spec.budget,
                          "train_minutes": spec.train_minutes, "train_steps": spec.train_steps,
                          "budget_note": BUDGET_NOTE[spec.budget], "episodes": spec.episodes,
                          "first_eval_seed": EVAL_SEED, "max_eval_steps": spec.max_eval_steps, "preset": spec.preset,
                          "lr": spec.lr, "data": {k: str(v) for k, v in data.items()}},
               "methods": {m: {"overrides": METHODS[m].overrides, "label": METHODS[m].label} for m in METHODS},
               "paper_reference": PAPER_REFERENCE, "rows": rows, "paired": paired, "cells": records}
    spec.out.mkdir(parents=True, exist_ok=True)
    write_json(spec.out / "results.json", results)
    atomic_write(spec.out / "table.md", lambda f: Path(f).write_text(render_table(spec, rows, paired)))
    return results


# ---- the driver ----------------------------------------------------------------------------------------------
def run_compare(spec: Spec, collect_only: bool = False, table_only: bool = False) -> dict:
    spec.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    data = {}
    for task in spec.tasks:
        if table_only:
            files = twin_files(spec, task)
            if task.mimicgen_file is not None:
                data[task.slug] = task.mimicgen_file
            elif files:
                data[task.slug] = files[max(files)]
            continue
        data[task.slug] = prepare_data(spec, task)
        if task.mimicgen_file is None:
            # no cell is scored on an episode it was trained on (no validation episodes here: checkpoints/last)
            check_disjoint(collection_seeds(data[task.slug]), range(VALID_SEED, VALID_SEED),
                           range(EVAL_SEED, EVAL_SEED + spec.episodes))
        else:
            print(f"compare: {task.name}: MimicGen's demos carry no twin seeds; the robosuite runner draws from "
                  f"numpy seeds {EVAL_SEED}..{EVAL_SEED + spec.episodes - 1}", flush=True)
    cells = plan(spec)
    if not (collect_only or table_only):
        k, n = spec.shard
        for i, cell in enumerate(cells):
            if i % n == k:
                run_cell(spec, cell, data[cell.task.slug])
                write_results(spec, cells, data)
    results = write_results(spec, cells, data)
    count = {s: sum(r["status"] == s for r in results["cells"]) for s in ("done", "skipped", "failed", "pending")}
    print(f"compare: {spec.out / 'table.md'}: of {len(results['cells'])} cell evaluations "
          + ", ".join(f"{v} {k}" for k, v in count.items() if v), flush=True)
    return results


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", default="stack_blocks",
                   help=f"comma-separated: {', '.join(sorted(TASK_ENVS))}, or mimicgen:<converted .hdf5> "
                        "(default: %(default)s)")
    p.add_argument("--methods", default="e3flow,sdp,e3flow_pcd,dp,dp3",
                   help=f"comma-separated, of: {', '.join(METHODS)} (default: %(default)s)")
    p.add_argument("--demos", default="50", help="training demos per cell, comma-separated (default: %(default)s)")
    p.add_argument("--seeds", default="0", help="training seeds (weights, demo subset, batches; default: %(default)s)")
    p.add_argument("--tilt-deg", default="0", help="evaluation table tilts; training is at 0 (default: %(default)s)")
    p.add_argument("--train-minutes", type=float, default=None,
                   help="training minutes per cell, the same for every method (default 30 when --train-steps is not "
                        "given)")
    p.add_argument("--train-steps", type=int, default=None,
                   help="optimizer steps per cell instead (equal steps: the baselines then train in less time)")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per cell and tilt")
    p.add_argument("--out", default="results/compare")
    p.add_argument("--workers", type=int, default=2, help="processes collecting demos and running episodes")
    p.add_argument("--train-processes", type=int, default=1,
                   help="training processes per cell, the batch split over them (as `e3flow job --train-processes`; "
                        "default: %(default)s)")
    p.add_argument("--preset", default="cpu", help="network preset: cpu or paper (default: %(default)s)")
    add_noise_arguments(p)
    p.add_argument("--lr", type=float, default=JOB_LR, help="peak learning rate (default: %(default)s)")
    p.add_argument("--device", default="auto", help="training and evaluation device (auto: CUDA when present)")
    p.add_argument("--max-eval-steps", type=int, default=None, help="cut evaluation episodes (smoke runs)")
    p.add_argument("--record", type=int, default=0, help="episodes recorded as mp4 per evaluation")
    p.add_argument("--shard", default=None,
                   help="K/N: run only cells K, K + N, ... (a job array; collect first with --collect-only)")
    p.add_argument("--collect-only", action="store_true", help="collect the demo files, then stop")
    p.add_argument("--table-only", action="store_true", help="rebuild table.md and results.json from OUT, no work")


def run_from_args(args: argparse.Namespace) -> int:
    results = run_compare(spec_from_args(args), collect_only=args.collect_only, table_only=args.table_only)
    return 1 if any(c["status"] == "failed" for c in results["cells"]) else 0
