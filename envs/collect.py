"""Collect scripted demonstrations on the twin tasks into a robomimic/MimicGen-layout hdf5 file.

    python envs/collect.py --task stack_blocks --num-demos 50 --out data/stack_blocks.hdf5 [--workers 2]
        [--noise-pos 0.006 --noise-rot-deg 3]    # DART: the arm executes the expert's poses plus a drifting offset

Episodes run from seeds S, S+1, ...; only successful ones are kept, the first ``--num-demos`` in seed order, so
the file does not depend on ``--workers``. Each finished episode is saved at once under ``OUT.parts/``; an
interrupted run continues from there when re-run with the same arguments, and OUT itself appears only when
complete (written to a temporary file, then renamed). An existing OUT is never replaced without ``--overwrite``;
``OUT.lock`` (the pid of the run) stops a second run on the same OUT.

Layout (written by e3flow/demo_file.py): ``data`` attrs env_args (JSON), total, num_attempts; ``data/demo_i``
attrs seed, num_samples; ``data/demo_i/actions`` (T, 10) float32; ``data/demo_i/obs/{point_cloud (T, 1024, 6) float32,
robot0_eye_in_hand_image (T, 84, 84, 3) uint8, robot0_eef_pos (T, 3), robot0_eef_quat (T, 4),
robot0_gripper_qpos (T, 2)}``; ``mask/train``, ``mask/valid`` (names of demos).
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import mani_skill
import numpy as np
import torch
from tqdm import tqdm

from contract.observation import OBS_KEYS, OPTIONAL_KEYS  # the policy's keys are the file's obs datasets
# the one demonstration-file writer (re-exported: envs/mimicgen.py and the tests import it from here)
from e3flow.demo_file import atomic_savez, check_output_path, output_lock, write_dataset  # noqa: F401
from e3flow.errors import UserError, add_debug_argument, run_main
from envs import TASK_ENVS as TASKS  # CLI task name -> registered ManiSkill env id (importing envs registers them)
from envs.experts import EXPERTS, run_expert
from envs.experts.noise import TAU_STEPS, ExecutionNoise
from envs.tasks import TASKS_REVISION
from envs.twin import CONTROL_FREQ, HEAD_EYE, HEAD_K, HEAD_SIZE, HEAD_TARGET, SIM_FREQ

#: raised whenever what a file holds changes (2: the head cloud without the robot, cropped in the table's frame,
#: with 32 table points; 3: the head camera's colour image obs/head_image beside them)
FORMAT_VERSION = 3
MAX_ATTEMPTS_PER_DEMO = 20


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="twin task")
    p.add_argument("--num-demos", type=int, required=True, help="successful demonstrations to keep")
    p.add_argument("--out", required=True, type=Path, help="output .hdf5 file (written atomically, resumable)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (default: %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default: %(default)s)")
    p.add_argument("--tilt-deg", type=float, default=0.0, help="tilt the table about y (default: %(default)s)")
    p.add_argument("--noise-pos", type=float, default=0.0,
                   help="execution noise (DART): standard deviation of the drifting tcp offset, m (default: none)")
    p.add_argument("--noise-rot-deg", type=float, default=0.0,
                   help="execution noise: standard deviation of the drifting rotation offset, deg (default: none)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing OUT (the old file stays until the new one is complete)")
    add_debug_argument(p)
    return p


def env_args(task: str, tilt_deg: float, noise: dict | None = None) -> dict:
    """What a reader needs to rebuild the environment (robomimic's ``env_args``), and the demos' execution noise
    when there was any (``execution_noise``: pos_m, rot_deg, tau_steps; the actions are the expert's)."""
    extra = {"execution_noise": noise} if noise else {}
    return {**extra, "env_name": TASKS[task], "task": task, "type": "maniskill_piper_twin", "format_version": FORMAT_VERSION,
            "env_version": mani_skill.__version__, "tasks_revision": TASKS_REVISION,
            "env_kwargs": {"tilt_deg": tilt_deg, "action_mode": "pose", "control_freq": CONTROL_FREQ,
                           "sim_freq": SIM_FREQ, "robot": "piper",
                           "action": "10-D absolute tcp pose: position, rotation column 1, column 2, finger opening (m)",
                           "head_camera": {"size": list(HEAD_SIZE), "K": np.asarray(HEAD_K).tolist(),
                                           "eye": HEAD_EYE, "target": HEAD_TARGET},
                           "hand_camera": {"size": [84, 84], "fov_deg": 58.0}}}


# ---- one episode (runs in worker processes) -------------------------------------------------------------------
_ENV = None
_NOISE: dict | None = None


def _init_worker(env_id: str, tilt_deg: float, noise: dict | None) -> None:
    global _ENV, _NOISE
    torch.set_num_threads(1)
    _ENV, _NOISE = gym.make(env_id, tilt_deg=tilt_deg), noise


def _episode(job: tuple[int, str]) -> tuple[int, bool, int]:
    """Run the expert from ``seed``; save the episode under parts_dir. Returns (seed, success, steps)."""
    seed, parts_dir = job
    frames = {k: [] for k in (*OBS_KEYS, *OPTIONAL_KEYS)}

    def record(obs, action):
        for k in frames:
            frames[k].append(obs[k][0].numpy())

    perturb = ExecutionNoise(seed, _NOISE["pos_m"], _NOISE["rot_deg"], _NOISE["tau_steps"]) if _NOISE else None
    success, actions = run_expert(_ENV, seed, on_step=record, perturb=perturb)
    path = Path(parts_dir) / f"seed_{seed:07d}.npz"
    if success:
        atomic_savez(path, success=True, actions=np.asarray(actions, np.float32),
                      **{k: np.stack(v) for k, v in frames.items()})
    else:
        atomic_savez(path, success=False, steps=len(actions))
    return seed, success, len(actions)


# ---- the run --------------------------------------------------------------------------------------------------
def _parts_dir(args) -> Path:
    parts = args.out.with_name(args.out.name + ".parts")
    settings = {"task": args.task, "seed": args.seed, "tilt_deg": args.tilt_deg, "format_version": FORMAT_VERSION,
                "tasks_revision": TASKS_REVISION, "execution_noise": noise_settings(args)}
    meta = parts / "settings.json"
    if parts.exists() and meta.is_file():
        old = json.loads(meta.read_text())
        if old != settings:
            raise UserError(f"{parts} holds an unfinished run with other settings {old}; remove it or re-run "
                             f"with those settings")
    parts.mkdir(parents=True, exist_ok=True)
    meta.write_text(json.dumps(settings))
    return parts


def noise_settings(args) -> dict | None:
    """The --noise-* flags as env_args' ``execution_noise``, None without noise."""
    if args.noise_pos == 0 and args.noise_rot_deg == 0:
        return None
    return {"pos_m": args.noise_pos, "rot_deg": args.noise_rot_deg, "tau_steps": TAU_STEPS}


def _finished(parts: Path) -> dict[int, bool]:
    done = {}
    for f in parts.glob("seed_*.npz"):
        if f.name.endswith(".tmp.npz"):
            continue
        with np.load(f) as z:
            done[int(f.stem.split("_")[1])] = bool(z["success"])
    return done


def collect(args) -> dict:
    env_id = TASKS[args.task]
    parts = _parts_dir(args)
    done = _finished(parts)
    max_attempts = MAX_ATTEMPTS_PER_DEMO * args.num_demos

    def kept(results):
        return sorted(s for s, ok in results.items() if ok)[: args.num_demos]

    bar = tqdm(total=args.num_demos, desc=f"collect {args.task}", unit="demo")
    bar.update(min(len(kept(done)), args.num_demos))
    seeds = (s for s in itertools.count(args.seed) if s not in done)
    if len(kept(done)) < args.num_demos:
        ctx = mp.get_context("spawn")
        with ctx.Pool(args.workers, initializer=_init_worker,
                         initargs=(env_id, args.tilt_deg, noise_settings(args))) as pool:
            for seed, ok, _ in pool.imap(_episode, ((s, str(parts)) for s in seeds)):
                done[seed] = ok
                bar.update(int(ok))
                n = len(done)
                bar.set_postfix(success=f"{sum(done.values())}/{n} ({100 * sum(done.values()) / n:.0f}%)")
                if len(kept(done)) >= args.num_demos:
                    pool.terminate()
                    break
                if n - sum(done.values()) > max_attempts:
                    raise UserError(f"the {env_id} expert failed {n - sum(done.values())} times; giving up")
    bar.close()
    chosen = kept(done)
    # attempts = every seed up to the last kept one (later seeds may have run in parallel; they do not count)
    attempts = sum(1 for s in done if s <= chosen[-1])
    episodes = [({"seed": s}, parts / f"seed_{s:07d}.npz") for s in chosen]
    write_dataset(args.out, episodes, attempts, env_args(args.task, args.tilt_deg, noise_settings(args)))
    shutil.rmtree(parts)
    summary = {"out": str(args.out), "demos": len(chosen), "attempts": attempts,
               "success_rate": len(chosen) / attempts}
    print(json.dumps(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.num_demos < 1 or args.workers < 1:
        raise UserError(f"--num-demos and --workers must be >= 1, got {args.num_demos} and {args.workers}")
    if args.noise_pos < 0 or args.noise_rot_deg < 0:
        raise UserError(f"--noise-pos {args.noise_pos} and --noise-rot-deg {args.noise_rot_deg} must be >= 0")
    if args.seed < 0:  # numpy's seeds are unsigned
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    check_output_path(args.out)
    if args.out.exists() and not args.overwrite:
        raise UserError(f"--out {args.out} exists; pass --overwrite to replace it, or choose another --out")
    env_id = TASKS[args.task]
    if env_id not in EXPERTS:
        raise UserError(f"--task {args.task}: the {env_id} expert is not built yet "
                        f"(available: {sorted(k for k, v in TASKS.items() if v in EXPERTS)})")
    with output_lock(args.out):
        collect(args)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
