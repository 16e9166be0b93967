"""Run a trained E3Flow policy on the AgileX PIPER, or on its twin through the same code path.

    python deploy/run_piper.py --checkpoint runs/stack_blocks --can can0        # the real arm
    python deploy/run_piper.py --checkpoint runs/stack_blocks --sim StackBlocks-v1
    python deploy/run_piper.py --checkpoint runs/stack_blocks --dry-run         # virtual CAN bus
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="run folder with config.json + model.safetensors")
    p.add_argument("--can", default="can0", help="SocketCAN interface of the arm (default: %(default)s)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--sim", metavar="TASK", help="drive the ManiSkill twin of TASK instead of the arm")
    mode.add_argument("--dry-run", action="store_true", help="python-can virtual bus with a simulated arm")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.checkpoint / "config.json").is_file():
        raise SystemExit(f"--checkpoint {args.checkpoint}: no config.json there")
    print("deploy/run_piper.py: the control loop is not built yet (issue 9)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
