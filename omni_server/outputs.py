"""The files a command writes (a recording, a recovered file, figures): checked before anything
starts, and a write error said in one line naming the argument."""

from __future__ import annotations

import contextlib
import stat
from pathlib import Path

from .errors import UsageError, describe


def output_file(argument: str, path) -> Path:
    """``path`` as a file to write: refused if it is a folder, a FIFO (opening one to write blocks
    until somebody reads it) or a socket. A character device (/dev/null, /dev/full) writes as a
    file does; a path that cannot be looked up is left for the writer to say why."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError:
        return path
    if not (stat.S_ISREG(mode) or stat.S_ISCHR(mode)):
        raise UsageError(argument, path, "is a folder, FIFO or socket, not a file to write")
    return path


@contextlib.contextmanager
def writing(argument: str, path):
    """An OSError while writing the output ``path`` (given as ``argument``) as one line."""
    try:
        yield
    except OSError as e:
        raise UsageError(argument, path, f"cannot be written: {e.strerror or describe(e)}") from None
