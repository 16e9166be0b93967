"""One error style for users: an expected error is one line naming the file and the problem, exit code 2
(Ctrl-C: one line, 130).

    sys.exit(run_main(main))        # main(argv) -> exit code; ``--debug`` anywhere in argv shows the traceback

Expected errors are :class:`UserError` and the library's input checks (``OSError``, ``KeyError``,
``ValueError``: missing or unreadable files, bad keys, shapes, values, settings); anything else is a bug and
keeps its traceback.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from typing import Callable

EXPECTED = (OSError, KeyError, ValueError)
DEBUG_HELP = "show the full traceback of an error (expected errors are one line without it)"


class UserError(Exception):
    """An expected failure the user can act on: bad input, a changed run setting, a run that diverged."""


def add_debug_argument(parser) -> None:
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)


def run_main(main: Callable[[list[str]], int], argv: list[str] | None = None) -> int:
    """Run ``main(argv)``; an expected error prints one line on stderr and returns 2 (``--debug``: re-raised)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return main(argv)
    except (UserError, *EXPECTED) as e:
        if "--debug" in argv:
            raise
        # str(KeyError) is the repr of its message; the message itself is what the user needs
        message = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"error: {message} (--debug for the traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C; a training run stopped with its checkpoint says so
        if "--debug" in argv:
            raise
        print(f"interrupted{': ' + str(e) if str(e) else ''}", file=sys.stderr)
        return 130


def _matches(value, hint) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin is tuple:
        if not isinstance(value, (list, tuple)):  # JSON has no tuples
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(map(_matches, value, args))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, (dict, hint))
    if isinstance(value, bool):  # bool is an int subclass, and JSON's true is no count
        return hint is bool
    if hint is float:
        return isinstance(value, (int, float))
    return isinstance(value, hint)


def checked_fields(cls, d: dict) -> dict:
    """``d`` (from JSON) after checking every key is a field of the dataclass ``cls`` with a value of its type;
    a ValueError names the field, the type and the value."""
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__} must be a JSON object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {unknown}")
    for name, value in d.items():
        if not _matches(value, hints[name]):
            hint = getattr(hints[name], "__name__", None) or str(hints[name])
            raise ValueError(f"{cls.__name__}.{name} must be {hint}, got {value!r}")
    return d


class DictConfig:
    """``to_dict`` / ``from_dict`` of a config dataclass: a JSON-ready dict, and back with every field checked
    (:func:`checked_fields`)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        return cls(**checked_fields(cls, d))
