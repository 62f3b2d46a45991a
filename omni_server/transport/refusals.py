"""Refused commands, however they came (zenoh's own keys, the ROS 2 graph): each is counted,
noted for the recording and the live view, and logged at most once a second, so a flood of bad
commands neither floods stderr nor blocks on it. Never a traceback."""

from __future__ import annotations

import logging
import time

from ..config import clipped
from ..errors import OmniError, describe
from ..notes import MAX_TEXT, Throttle
from . import wire

log = logging.getLogger("omni_server.transport")


class Refusals:
    """The refusals of one host's commands (its ``note``); ``count`` so far."""

    def __init__(self, host):
        self.host, self.count = host, 0
        self._throttle = Throttle(1.0)

    def refuse(self, what: str, e: Exception) -> str:
        """The reason ``e`` refused a command (``what``), cut short, as its client is told it."""
        if isinstance(e, (wire.WireError, OmniError)):
            reason, level, line = str(e), "warning", f"refused {what}: {e}"
        else:  # a bug in a command: answered and logged, never a traceback
            reason = f"internal error: {type(e).__name__}: {describe(e)}"
            level, line = "error", f"failed {what}: {reason}"
        self.count += 1
        self.host.note("refused", level, line)
        if (shown := self._throttle.text(time.monotonic_ns(), "refused", clipped(line, MAX_TEXT))) is not None:
            getattr(log, level)(shown)
        return clipped(reason, MAX_TEXT)
