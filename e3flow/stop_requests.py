"""Ctrl-C or SIGTERM asks a long loop to stop at its next safe point instead of dying mid-step.

    with StopRequests() as stop:
        for batch in loader:
            ...one step...
            if stop.requested:
                save a checkpoint; raise TrainingInterrupted(...)

The first SIGINT or SIGTERM sets ``requested`` (the signal's name); a second one raises KeyboardInterrupt at once.
Signal handlers can only be set in the main thread: elsewhere (a test's thread) nothing is installed and the
signals keep their handlers.
"""

from __future__ import annotations

import signal
import sys
import threading


class TrainingInterrupted(KeyboardInterrupt):
    """A run stopped on request after writing its checkpoint: the same command resumes it. A KeyboardInterrupt, so
    drivers that go on past a failed cell (``e3flow compare``) stop too."""


class StopRequests:
    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested: str | None = None
        self._previous: dict = {}

    def __enter__(self) -> "StopRequests":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"{signal.Signals(signum).name} again: stopped at once")
        self.requested = signal.Signals(signum).name
        print(f"\n{self.requested}: stopping after this step with a checkpoint (again to stop at once, without one)",
              file=sys.stderr, flush=True)
