"""The ``omni-server`` command's entry point: on a cold cache it says so before anything heavy
is imported (first_start.py), then hands over to the command line (cli.py)."""

from __future__ import annotations

import sys
import time

from . import first_start


def main(argv: list[str] | None = None) -> int:
    started = time.monotonic()
    argv = sys.argv[1:] if argv is None else argv
    progress = None
    if (stream := first_start.COMPILING.get(first_start.command_of(argv))) is not None:
        out = getattr(sys, stream)
        cold = not first_start.warm()
        if cold:
            print(first_start.announcement(), file=out, flush=True)
        progress = first_start.Progress(out, announced=cold, started=started)
    try:
        from .cli import main as cli_main

        return cli_main(argv, progress=progress, launched=started)
    finally:
        if progress is not None:
            progress.done()
