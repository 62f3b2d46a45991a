"""The servo thread: it takes its own scheduling (pinned, SCHED_FIFO, a tight timer), then runs
the loop (or hands it to the device's own scheduler) until the loop stops; it keeps what it saw
(its thread id, whether it runs real-time, the ticks, its context switches, an exception)."""

from __future__ import annotations

import threading
import time

from . import scheduling


class ServoThread:
    """Runs ``loop()`` (it returns the ticks run once the loop has stopped), pinned to ``cpu``
    (None: not pinned) and real-time as the ``[servo]`` settings ``servo`` ask."""

    def __init__(self, loop, cpu: int | None, servo):
        self._loop, self.cpu = loop, cpu
        self.priority = servo.priority if servo.realtime else None  # None: SCHED_OTHER
        self.tid: int | None = None
        self.realtime = False  # it runs SCHED_FIFO
        self.ticks = 0
        self.error: BaseException | None = None
        self.switches: dict[str, float] = {}  # context switches per second
        self.warnings: list[str] = []
        self.policy_applied = threading.Event()  # it is pinned and scheduled (or failed)
        self._thread = threading.Thread(target=self._run, name="omni-servo", daemon=True)

    def start(self) -> None:
        """Start it and wait until its scheduling is in place."""
        self._thread.start()
        self.policy_applied.wait(10.0)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        if self._thread.ident is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        try:
            self.tid = scheduling.current_tid()
            scheduling.name_thread()
            if self.cpu is not None and (warning := scheduling.pin_thread(self.cpu)):
                self.warnings.append(warning)
            warning = scheduling.make_realtime(self.priority) if self.priority is not None else None
            self.realtime = self.priority is not None and warning is None
            if warning:
                self.warnings.append(warning)
            scheduling.tight_timer()
            self.policy_applied.set()
            before, t0 = scheduling.status(self.tid), time.monotonic()
            self.ticks = self._loop()
            after, seconds = scheduling.status(self.tid), time.monotonic() - t0
            self.switches = {key: (after[key] - before[key]) / max(seconds, 1e-9) for key in ("voluntary", "involuntary")}
        except BaseException as e:
            self.error = e
        finally:
            self.policy_applied.set()
