"""The default end-to-end job: collect demos on a twin task -> train -> evaluate -> a short markdown report.

    e3flow job [--task stack_blocks] [--demos 50] [--noise-pos M --noise-rot-deg DEG] [--train-minutes 34]
               [--episodes 20] [--out runs/default_job]

Every stage resumes: the demo file is reused when complete, training continues from its last checkpoint.
The report states the success rate it measured, whatever it is.
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import time
from pathlib import Path

import h5py
import matplotlib

matplotlib.use("Agg")  # files only, no display; before pyplot is imported
import matplotlib.pyplot as plt  # noqa: E402

from e3flow import distributed  # noqa: E402
from e3flow.train import TrainConfig, Trainer, checkpoint_folder  # noqa: E402
from envs import TASK_ENVS  # noqa: E402
from envs.evaluate import evaluate  # noqa: E402
from envs.seeds import EVAL_SEED, VALID_SEED, check_disjoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: the job's peak learning rate: with its schedule over the time budget (TrainConfig docs), measured on 8 fixed
#: windows of a StackBlocks file (docs/training.md); 1e-4 leaves a 30-minute run far from fitted
JOB_LR = 3e-3
#: observation steps the job's policy reads (TrainConfig.n_obs_steps): one beat two on StoringToys and StackBlocks
#: (docs/results.md, 2026-12-18)
JOB_OBS_STEPS = 1
#: each twin task's demo execution noise (DART; envs/collect.py --noise-pos m, --noise-rot-deg deg): the policy sees
#: the states its own errors lead to and the expert's way back (StoringToys 9/50 -> 12/50 at equal steps, 44 vs 29
#: of 50 grasped); none for BottlePlace and Assembly, whose experts fail most episodes with it (4 of 9 and 4 of 41
#: attempts succeeded, docs/compare.md)
DEMO_NOISE: dict[str, tuple[float, float]] = {"storing_toys": (0.006, 3.0), "stack_blocks": (0.006, 3.0),
                                              "bottle_place": (0.0, 0.0), "assembly": (0.0, 0.0)}
#: epochs between the twin validations that select checkpoints/best (when valid_episodes > 0)
VALID_EVERY = 2


def collection_seeds(data: Path, names: list[str] | None = None) -> list[int]:
    """The episode seeds of a demonstration file's demos ``names`` (default: all; their data/demo_i ``seed``)."""
    with h5py.File(data, "r") as f:
        return [int(f["data"][name].attrs["seed"]) for name in (names or list(f["data"]))]


def demo_noise(task: str, noise_pos: float | None = None, noise_rot_deg: float | None = None) -> tuple[float, float]:
    """The execution noise (m, deg) of a twin task's demos: each value given, else the task's (:data:`DEMO_NOISE`)."""
    pos, rot = DEMO_NOISE[task]
    return (pos if noise_pos is None else noise_pos), (rot if noise_rot_deg is None else noise_rot_deg)


def add_noise_arguments(p: argparse.ArgumentParser) -> None:
    """``--noise-pos`` / ``--noise-rot-deg``: the demos' execution noise, each None = the task's (:func:`demo_noise`)."""
    tasks = ", ".join(f"{task} {pos:g} m / {rot:g} deg" for task, (pos, rot) in DEMO_NOISE.items())
    p.add_argument("--noise-pos", type=float, default=None,
                   help=f"the demos' execution noise (DART), m, for every task (default: the task's, {tasks}: "
                        "BottlePlace's and Assembly's experts fail most episodes with it)")
    p.add_argument("--noise-rot-deg", type=float, default=None,
                   help="the demos' rotation execution noise, deg (default: the task's)")


def demo_file_path(out: Path, task: str, demos: int, noise_pos: float, noise_rot_deg: float) -> Path:
    """The job's demo file: its name says whether the demos carry execution noise, so a file collected without
    it is never reused for a job with it (or the reverse)."""
    return out / f"{task}_{demos}demos{noise_suffix(noise_pos, noise_rot_deg)}.hdf5"


def noise_suffix(noise_pos: float, noise_rot_deg: float) -> str:
    """What the name of a demo file collected with this execution noise ends with before ``.hdf5``."""
    return "_dart" if noise_pos or noise_rot_deg else ""


def collect_demos(task: str, demos: int, out: Path, workers: int, noise_pos: float, noise_rot_deg: float) -> None:
    """envs/collect.py: ``demos`` scripted demos of ``task`` with this execution noise into the file ``out``."""
    subprocess.run([sys.executable, str(ROOT / "envs" / "collect.py"), "--task", task, "--num-demos", str(demos),
                    "--workers", str(workers), "--noise-pos", str(noise_pos), "--noise-rot-deg", str(noise_rot_deg),
                    "--out", str(out)], check=True)


def train(cfg: TrainConfig, validate=None) -> dict:
    """One rank's training (module level: :func:`distributed.launch` sends it to its processes)."""
    return Trainer(cfg, evaluate=validate).train()


def loss_curve(log: Path, png: Path) -> None:
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], marker="o")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("training loss (epoch mean)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def run_job(task: str, demos: int, train_minutes: float, episodes: int, out: Path, workers: int = 2,
            preset: str = "cpu", max_eval_steps: int | None = None, train_steps: int | None = None,
            valid_episodes: int = 0, lr: float = JOB_LR, n_obs_steps: int = JOB_OBS_STEPS,
            noise_pos: float | None = None, noise_rot_deg: float | None = None,
            processes: int = 1) -> dict:
    """``processes``: training processes, the batch split over them (:func:`distributed.launch`; one: no gain
    measured that held on a 2-core CPU, docs/training.md).
    ``valid_episodes`` > 0: every VALID_EVERY epochs and at the end of training, that many twin episodes from
    VALID_SEED select checkpoints/best (which is then evaluated); 0 (the default): checkpoints/last.
    ``noise_pos``/``noise_rot_deg``: the demos' execution noise, each None = the task's (:func:`demo_noise`)."""
    out.mkdir(parents=True, exist_ok=True)
    noise_pos, noise_rot_deg = demo_noise(task, noise_pos, noise_rot_deg)
    timings = {}
    data = demo_file_path(out, task, demos, noise_pos, noise_rot_deg)
    t0 = time.monotonic()
    if not data.is_file():
        collect_demos(task, demos, data, workers, noise_pos, noise_rot_deg)
    timings["collect_s"] = round(time.monotonic() - t0, 1)

    t0 = time.monotonic()
    run = out / "run"
    # the time budget is the run's total: re-running a finished job does not train again; the learning-rate
    # schedule spans that budget (train_steps when set, else the minutes), not the 10,000 epochs
    # no checkpoint is selected on episodes it was trained on, nor on those that score it
    check_disjoint(collection_seeds(data), range(VALID_SEED, VALID_SEED + valid_episodes),
                   range(EVAL_SEED, EVAL_SEED + episodes))
    validate = functools.partial(evaluate, env_id=TASK_ENVS[task], episodes=valid_episodes, record=0,
                                 seed=VALID_SEED, max_steps=max_eval_steps) if valid_episodes else None
    cfg = TrainConfig(task=task, data=str(data), out=str(run), preset=preset, epochs=10_000, batch_size=16, lr=lr,
                      n_obs_steps=n_obs_steps, warmup_steps=50, checkpoint_every=1, max_minutes=train_minutes,
                      max_steps=train_steps,
                      eval_every=VALID_EVERY if valid_episodes else 0, eval_episodes=max(1, valid_episodes))
    trained = distributed.launch(train, processes, cfg, validate)
    timings["train_s"] = round(time.monotonic() - t0, 1)

    t0 = time.monotonic()
    checkpoint = checkpoint_folder(run) if valid_episodes else run / "checkpoints" / "last"  # best, else last
    summary = evaluate(None, TASK_ENVS[task], episodes, out / "eval", record=1, max_steps=max_eval_steps,
                       workers=workers, checkpoint=checkpoint)
    timings["eval_s"] = round(time.monotonic() - t0, 1)

    loss_curve(run / "log.jsonl", out / "loss.png")
    report = out / "report.md"
    noise = f" with execution noise ({noise_pos * 1000:g} mm, {noise_rot_deg:g} deg)" if noise_pos or noise_rot_deg \
        else ""
    report.write_text(
        f"# E3Flow default job: {TASK_ENVS[task]}\n\n"
        f"- demonstrations: {demos} scripted{noise}, `{data.name}`\n"
        f"- training: {preset} preset, {trained['step']} optimizer steps ({trained['epoch']} epochs) in "
        f"{timings['train_s']:.0f} s, {processes} process{'es' if processes > 1 else ''}\n"
        f"- evaluation: {episodes} episodes from fixed seeds; **success rate {summary['success_rate']:.0%}**, "
        f"mean episode length {summary['mean_episode_length']:.0f} steps, median latency "
        f"{summary['latency_ms_per_chunk'] or 0:.0f} ms per chunk; 95% interval "
        f"{summary['success_ci95'][0]:.0%}-{summary['success_ci95'][1]:.0%}\n"
        f"- episodes reaching each stage: {', '.join(f'{k} {v}' for k, v in (summary['stages'] or {}).items())}; "
        f"per episode {summary['mean_ik_failures']:.1f} IK failures, {summary['mean_steps_held']:.1f} steps held, "
        f"{summary['mean_steps_at_joint_limit']:.1f} of them at a joint limit\n"
        f"- wall time: collect {timings['collect_s']:.0f} s, train {timings['train_s']:.0f} s, "
        f"evaluate {timings['eval_s']:.0f} s\n\n"
        "![training loss](loss.png)\n\n"
        "Rollout (head view): [eval/episode_000.mp4](eval/episode_000.mp4)\n")
    result = {"report": str(report), "success_rate": summary["success_rate"], **timings, **trained}
    print(json.dumps(result, indent=2))
    return result
