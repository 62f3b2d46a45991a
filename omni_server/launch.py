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
    command = first_start.command_of(argv)
    if (stream := first_start.COMPILING.get(command)) is not None:
        out = getattr(sys, stream)
        cold = not first_start.warm()
        if cold:
            print(first_start.announcement(), file=out, flush=True)
        helper = first_start.start_helper() if cold and command == "run" else None
        progress = first_start.Progress(out, announced=cold, started=started, helper=helper)
    try:
        from .cli import main as cli_main

        return cli_main(argv, progress=progress, launched=started)
    finally:
        if progress is not None:
            progress.done()
