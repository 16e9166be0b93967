"""The ``e3flow`` command: one entry point, a subcommand per job.

Subcommands register themselves in :data:`COMMANDS`; ``e3flow --help`` lists the ones that exist.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import sys
import textwrap
import types
import typing
from pathlib import Path
from typing import Callable

import torch

from apps import compare
from apps.doctor import run_doctor
from apps.job import DEMO_NOISE, JOB_LR, JOB_OBS_STEPS, add_noise_arguments, collection_seeds, run_job
from apps.overfit import run_overfit, task_of_file
from e3flow import __version__
from e3flow.dataset import DemoDataset, read_hdf5
from e3flow.devices import DEVICE_HELP, resolve_device
from e3flow.errors import UserError, add_debug_argument, run_main
from e3flow.policy import E3FlowPolicy
from e3flow.train import CHOICES, TrainConfig, Trainer, checkpoint_folder
from envs import TASK_ENVS
from envs.evaluate import evaluate
from envs.seeds import VALID_SEED
from envs.mimicgen import convert, evaluate_robosuite

#: name -> (help line, function that adds its arguments, function that runs it and returns an exit code)
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {}


def command(name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None] = lambda p: None):
    def register(run: Callable[[argparse.Namespace], int]):
        COMMANDS[name] = (help, add_arguments, run)
        return run

    return register


def _doctor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="outputs/doctor", help="folder for the rendered frame (default: %(default)s)")


@command("doctor", "check this machine: torch, the Vulkan driver, one ManiSkill frame rendered to PNG", _doctor_arguments)
def _doctor(args: argparse.Namespace) -> int:
    return run_doctor(args.out)


def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls`` (its one definition of the field's meaning)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: b.value.value for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)}


def add_dataclass_arguments(p: argparse.ArgumentParser, cls, required=(), choices: dict | None = None) -> None:
    """One ``--field-name`` option per field of ``cls``: its type, default and docstring as help."""
    hints, docs, choices = typing.get_type_hints(cls), field_docs(cls), choices or {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None: an X, or left out
            hint = next(t for t in typing.get_args(hint) if t is not type(None))
        kw = {"help": docs.get(f.name, "").replace("%", "%%")}
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is tuple:
            item_types = typing.get_args(hint)
            kw.update(type=item_types[0], nargs="+" if item_types[-1] is Ellipsis else len(item_types))
        else:
            kw["type"] = hint
        if f.name in choices:
            kw["choices"] = choices[f.name]
        if f.name in required:
            kw["required"] = True
        else:
            kw.update(default=f.default, help=kw["help"] + " (default: %(default)s)")
        p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, **kw)


def _train_arguments(p: argparse.ArgumentParser) -> None:
    choices = {**CHOICES, "task": sorted(TASK_ENVS)}  # the task names are the task side's
    add_dataclass_arguments(p, TrainConfig, required=("task", "data", "out"), choices=choices)
    p.add_argument("--new-run", action="store_true",
                   help="start afresh where --out holds a run with other settings (the old run is moved to OUT.old-N)")


@command("train", "train E3Flow on a demonstration file (resumes an interrupted run with the same settings)",
         _train_arguments)
def _train(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    # evaluation during training (every eval_every epochs) runs in the twin of the run's task, on the validation
    # seeds: checkpoints/best is never selected on the final evaluation's (envs/seeds.py)
    twin = functools.partial(evaluate, env_id=TASK_ENVS[cfg.task], episodes=cfg.eval_episodes, record=0,
                             seed=VALID_SEED)
    print(Trainer(cfg, new_run=args.new_run, evaluate=twin if cfg.eval_every else None).train())
    return 0


def training_seeds(run: Path, episodes: int) -> list[int]:
    """The collection seeds of the first ``episodes`` demos the run at ``run`` trained on (train_config.json)."""
    cfg_file = run / "train_config.json"
    if not cfg_file.is_file():
        raise UserError(f"--training-seeds: {run} has no train_config.json (it needs the run folder)")
    cfg = TrainConfig.from_json(cfg_file)
    return collection_seeds(Path(cfg.data), DemoDataset.names_in(cfg.data, "train", cfg.n_demos, cfg.seed)[:episodes])


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="run folder (uses checkpoints/best, else checkpoints/last) "
                                                       "or a folder with config.json + model.safetensors")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--tilt-deg", type=float, default=0.0)
    p.add_argument("--record", type=int, default=1, help="episodes recorded as mp4")
    p.add_argument("--task", default=None, help="twin task (default: the run's train_config.json)")
    p.add_argument("--out", default=None, help="folder for summary.json and videos (default: RUN/eval)")
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes at this many steps (default: the task's)")
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--workers", type=int, default=1,
                   help="processes running the episodes, each loading the checkpoint (the same results as one)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="executed steps per predicted chunk (default: the checkpoint's config)")
    p.add_argument("--inference-steps", type=int, default=None,
                   help="sampling steps per chunk (default: the checkpoint's config, e.g. RF 10)")
    p.add_argument("--noise-scale", type=float, default=None,
                   help="scale of the initial noise, 0-1 (a temperature; default: the checkpoint's config, 1)")
    p.add_argument("--n-samples", type=int, default=None,
                   help="chunks sampled per observation and averaged into the executed one (default: the checkpoint's "
                        "config: 8 for runs trained since 2026-12-23, 1 before)")
    p.add_argument("--release-settle-mm", type=float, default=None,
                   help="a release (the gripper command turning to open) waits (its pose sent, the fingers closed, "
                        "at most 10 steps) until the measured TCP is within this many mm of it (default: no wait)")
    p.add_argument("--training-seeds", action="store_true",
                   help="a fit check, not a success rate: the episodes of the run's first EPISODES training demos, "
                        "from their own collection seeds (default out: RUN/eval_training)")


@command("eval", "evaluate a checkpoint on its twin task; prints and writes a JSON summary", _eval_arguments)
def _eval(args: argparse.Namespace) -> int:
    if args.release_settle_mm is not None and not args.release_settle_mm >= 0:  # NaN too
        raise UserError(f"--release-settle-mm {args.release_settle_mm}: must be a distance >= 0 (mm)")
    if args.n_samples is not None and args.n_samples < 1:
        raise UserError(f"--n-samples {args.n_samples}: must be at least 1")
    run = Path(args.checkpoint)
    folder = checkpoint_folder(run)
    task = args.task
    if task is None:
        cfg_file = run / "train_config.json"
        if not cfg_file.is_file():
            raise UserError(f"--checkpoint {run}: no train_config.json, so pass --task")
        task = TrainConfig.from_json(cfg_file).task
    if args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    seeds = training_seeds(run, args.episodes) if args.training_seeds else None
    out = Path(args.out) if args.out else run / ("eval_training" if seeds else "eval")
    summary = evaluate(None, TASK_ENVS[task], args.episodes, out, record=args.record, tilt_deg=args.tilt_deg,
                       max_steps=args.max_steps, workers=args.workers, checkpoint=folder,
                       device=resolve_device(args.device), seeds=seeds,
                       execution=dict(n_action_steps=args.n_action_steps, num_inference_steps=args.inference_steps,
                                      noise_scale=args.noise_scale, n_samples=args.n_samples),
                       release_settle_mm=args.release_settle_mm)
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes_detail"}, indent=2))
    return 0


def _job_arguments(p: argparse.ArgumentParser) -> None:
    # StackBlocks: at equal steps its policy succeeds more often than StoringToys' (docs/results.md). 34 minutes
    # of training steps keep the whole job, collection included, inside its hour (docs/results.md).
    p.add_argument("--task", default="stack_blocks", choices=sorted(DEMO_NOISE))
    p.add_argument("--demos", type=int, default=50)
    add_noise_arguments(p)
    p.add_argument("--train-minutes", type=float, default=34.0)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2, help="collection and evaluation processes")
    p.add_argument("--train-processes", type=int, default=1,
                   help="training processes, the batch split over them (DDP, gloo on a CPU; default: %(default)s: on "
                        "a 2-core CPU two took 1.24x and 1.0x the steps of one on two days, docs/training.md)")
    p.add_argument("--out", default="runs/default_job")
    p.add_argument("--max-eval-steps", type=int, default=None, help="cut evaluation episodes (smoke runs)")
    p.add_argument("--train-steps", type=int, default=None, help="stop training after this many steps (smoke runs)")
    p.add_argument("--valid-episodes", type=int, default=0,
                   help="twin episodes from the validation seeds that select checkpoints/best (0: use the last)")
    p.add_argument("--lr", type=float, default=JOB_LR, help="peak learning rate (default: %(default)s)")
    p.add_argument("--n-obs-steps", type=int, default=JOB_OBS_STEPS,
                   help="observation steps To the policy reads (default: %(default)s)")


@command("job", "the default end-to-end job: collect demos -> train -> evaluate -> report.md", _job_arguments)
def _job(args: argparse.Namespace) -> int:
    run_job(args.task, args.demos, args.train_minutes, args.episodes, Path(args.out), args.workers,
            max_eval_steps=args.max_eval_steps, train_steps=args.train_steps, valid_episodes=args.valid_episodes,
            lr=args.lr, n_obs_steps=args.n_obs_steps, noise_pos=args.noise_pos, noise_rot_deg=args.noise_rot_deg,
            processes=args.train_processes)
    return 0


@command("compare", "tasks x methods x demos x seeds, each cell trained and evaluated at each tilt -> "
                    "OUT/table.md + results.json (resumes cell by cell)", compare.add_arguments)
def _compare(args: argparse.Namespace) -> int:
    return compare.run_from_args(args)


def _overfit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="demonstration file (envs/collect.py)")
    p.add_argument("--task", default=None, choices=sorted(TASK_ENVS), help="twin task (default: the file's)")
    p.add_argument("--demos", type=int, default=2)
    p.add_argument("--train-minutes", type=float, default=10.0)
    p.add_argument("--train-steps", type=int, default=None, help="stop training after this many steps (smoke runs)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="evaluation processes")
    p.add_argument("--max-eval-steps", type=int, default=None, help="cut evaluation episodes (smoke runs)")
    p.add_argument("--out", default="runs/overfit")


@command("overfit", "train on a few demos, then replay their own episodes closed loop (a diagnostic)",
         _overfit_arguments)
def _overfit(args: argparse.Namespace) -> int:
    run_overfit(Path(args.data), args.task or task_of_file(args.data), args.demos, args.train_minutes, Path(args.out),
                lr=args.lr, train_steps=args.train_steps, max_eval_steps=args.max_eval_steps, workers=args.workers)
    return 0


def _mimicgen_convert_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inp", metavar="IN.hdf5", help="MimicGen/robomimic file (delta OSC actions, states, model_file)")
    p.add_argument("out", metavar="OUT.hdf5", help="training file (written atomically; resumes from OUT.parts/)")
    p.add_argument("--cameras", nargs="+", default=["agentview"], help="cameras fused into the point cloud")
    p.add_argument("--n-demos", type=int, default=None, help="convert only the first N demos")


@command("mimicgen-convert", "MimicGen/robomimic hdf5 -> point clouds, wrist images, absolute actions",
         _mimicgen_convert_arguments)
def _mimicgen_convert(args: argparse.Namespace) -> int:
    print(json.dumps(convert(Path(args.inp), Path(args.out), tuple(args.cameras), args.n_demos)))
    return 0


def _mimicgen_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="run folder (checkpoints/best, else checkpoints/last)")
    p.add_argument("--data", required=True, help="a converted file: its env_args build the robosuite env")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=400)


@command("mimicgen-eval", "evaluate a checkpoint in robosuite with absolute OSC control (fixed seeds)",
         _mimicgen_eval_arguments)
def _mimicgen_eval(args: argparse.Namespace) -> int:
    with read_hdf5(args.data) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    policy = E3FlowPolicy.from_pretrained(checkpoint_folder(args.checkpoint)).eval()
    summary = evaluate_robosuite(policy, env_args, args.episodes, tuple(env_args.get("cameras", ["agentview"])),
                                 args.max_steps)
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes_detail"}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="e3flow", description="E3Flow policy, PIPER twin and deployment tools.")
    parser.add_argument("--version", action="version", version=f"e3flow {__version__}")
    add_debug_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help, add_arguments, _) in COMMANDS.items():
        sub_parser = sub.add_parser(name, help=help, description=help)
        add_arguments(sub_parser)
        add_debug_argument(sub_parser)
    return parser


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return COMMANDS[args.command][2](args)


def main(argv: list[str] | None = None) -> int:
    """The ``e3flow`` command: expected errors are one line (``--debug``: the traceback)."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
