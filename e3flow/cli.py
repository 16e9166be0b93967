"""The ``e3flow`` command: one entry point, a subcommand per job.

Subcommands register themselves in :data:`COMMANDS`; ``e3flow --help`` lists the ones that exist.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from e3flow import __version__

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
    from e3flow.doctor import run_doctor

    return run_doctor(args.out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="e3flow", description="E3Flow policy, PIPER twin and deployment tools.")
    parser.add_argument("--version", action="version", version=f"e3flow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help, add_arguments, _) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help, description=help))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return COMMANDS[args.command][2](args)


if __name__ == "__main__":
    sys.exit(main())
