"""Notes: what a run says beside its ticks (a command taken or refused, a scene loaded), for each
part that logs them, a recording or a live view.

Every reader has its own bounded queue, so one that falls behind loses its oldest notes and
takes none from another; with no reader, a note costs nothing.
"""

from __future__ import annotations

import collections

import numpy as np

from .config import clipped
from .servo.clock import python_monotonic_ns

#: A reader keeps at most this many notes it has not taken.
QUEUE = 4096
#: A note kind (e.g. a stream of remote forces) is logged at most this often (s), by default.
INTERVAL = 0.25
#: The longest note's text (characters): a note quotes what a client sent, and a recording's log,
#: a view and stderr each took a 900 kB refusal whole.
MAX_TEXT = 600


class Notes:
    """``post`` a note; each ``reader()`` queue gets it as (t_ns, kind, level, text, data)."""

    def __init__(self):
        self._readers: tuple[collections.deque, ...] = ()

    def reader(self) -> collections.deque:
        queue = collections.deque(maxlen=QUEUE)
        self._readers = (*self._readers, queue)
        return queue

    def leave(self, queue: collections.deque) -> None:
        self._readers = tuple(q for q in self._readers if q is not queue)

    def post(self, kind: str, level: str, text: str, data: dict | None = None) -> None:
        """``level``: info, warning or error. ``data``: what a reader needs beyond the text (a
        scene note holds its scene)."""
        note = (python_monotonic_ns(), kind, level, clipped(text, MAX_TEXT), data)
        for queue in self._readers:
            queue.append(note)


class Throttle:
    """Passes one line of a kind per ``interval_s`` and counts the ones it holds back."""

    def __init__(self, interval_s: float = INTERVAL):
        self.interval_s = interval_s
        self._last: dict[str, tuple[float, int]] = {}  # kind -> (last passed, held back since)

    def text(self, t_ns: int, kind: str, text: str) -> str | None:
        """The line to log for this note, or None to hold it back."""
        last, held = self._last.get(kind, (-np.inf, 0))
        if (t_ns - last) * 1e-9 < self.interval_s:
            self._last[kind] = (last, held + 1)
            return None
        self._last[kind] = (t_ns, 0)
        return text + (f" (and {held} more since the last)" if held else "")
