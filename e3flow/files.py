"""Files that appear whole or not at all: written to a temporary file beside the target, then renamed onto it."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable


def atomic_write(target: str | Path, write: Callable[[str], object], suffix: str = ".tmp") -> None:
    """``write(tmp)`` fills a temporary file (path ``tmp``, in the target's folder, ending in ``suffix``: np.save and
    np.savez want theirs), which then replaces ``target`` with an ordinary file's permissions; nothing is left
    behind if ``write`` fails."""
    target = Path(target)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name, suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; the result is an ordinary file
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
