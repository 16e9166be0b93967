"""Collect scripted demonstrations on the twin tasks into a robomimic/MimicGen-layout hdf5 file.

    python envs/collect.py --task stack_blocks --num-demos 50 --out data/stack_blocks.hdf5
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

#: CLI task name -> registered ManiSkill env id (the paper's four real-world tasks).
TASKS = {
    "storing_toys": "StoringToys-v1",
    "bottle_place": "BottlePlace-v1",
    "stack_blocks": "StackBlocks-v1",
    "assembly": "Assembly-v1",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="twin task")
    p.add_argument("--num-demos", type=int, required=True, help="successful demonstrations to keep")
    p.add_argument("--out", required=True, type=Path, help="output .hdf5 file (written atomically, resumable)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (default: %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default: %(default)s)")
    p.add_argument("--tilt-deg", type=float, default=0.0, help="tilt the table about y (default: %(default)s)")
    return p


def check_output_path(path: Path) -> None:
    """Fail before any work when the output cannot be written."""
    parent = path.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise SystemExit(f"--out {path}: cannot create folder {parent}: a file is in the way")
    if not parent.exists():
        try:
            parent.mkdir(parents=True)
        except OSError as e:
            raise SystemExit(f"--out {path}: cannot create folder {parent}: {e.strerror}")
    if not os.access(parent, os.W_OK):
        raise SystemExit(f"--out {path}: folder {parent} is not writable")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.num_demos < 1 or args.workers < 1:
        raise SystemExit("--num-demos and --workers must be >= 1")
    check_output_path(args.out)
    import envs  # noqa: F401  (Vulkan driver, BRDF table)

    print(f"envs/collect.py: the {TASKS[args.task]} expert is not built yet (issues 6-7)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
