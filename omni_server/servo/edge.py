"""The edge thread, and feeders: consumers of the tick ring.

Sinks are callables taking a batch of records (TICK_DTYPE array). The edge thread drains the ring
for the statistics and keeps the loop's edge watchdog fed: ``EDGE_DEAD`` means the server's Python
side (its statistics, status line and shutdown) has stopped running for ``edge_timeout_ms``, a hung
or stopped process with nobody in charge, and zeroes the force. If a sink raises, the edge stops
feeding the watchdog and the error is reported.

Telemetry never feeds the watchdog. Each publisher (and the recorder) reads the ring on its own
thread (``Feeder``): a slow or stuck subscriber delays only its own feeder, whose reader drops what
the ring laps and counts it.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Callable

import numpy as np

from .. import faults
from .clock import await_count, missed_deadlines, python_monotonic_ns
from .scheduling import HELPER_NICENESS, tight_timer, yield_to_servo
from .histogram import Histogram
from .loop import CT
from .record import TICK_DTYPE
from .shared import Ring

Sink = Callable[[np.ndarray], None]


class Stats:
    """Running figures over every record seen, in memory that does not grow with the run (a
    server runs for days), and the records of the last status window (at most ``WINDOW``)."""

    WINDOW = 10_000

    def __init__(self, period_ns: int):
        self.period_ns = period_ns
        self.ticks = 0
        self.missed = 0  # deadlines missed (clock.missed_deadlines)
        self.flags_seen = 0
        self.period_errors, self.compute = Histogram(), Histogram()  # ns
        self.last: np.ndarray | None = None
        self.first_t_ns: int | None = None
        self.window: collections.deque = collections.deque()
        self._window_ticks = 0
        self._window_lock = threading.Lock()  # the edge thread appends, the status line takes

    def __call__(self, batch: np.ndarray) -> None:
        if self.first_t_ns is None:
            self.first_t_ns = int(batch["t_ns"][0])
        self.ticks += len(batch)
        self.flags_seen |= int(np.bitwise_or.reduce(batch["flags"]))
        self.missed += missed_deadlines(batch["period_error_ns"], self.period_ns)
        self.period_errors.add(batch["period_error_ns"])
        self.compute.add(batch["compute_ns"])
        with self._window_lock:
            self.window.append(batch)
            self._window_ticks += len(batch)
            while self._window_ticks - len(self.window[0]) >= self.WINDOW:  # nobody is reading it
                self._window_ticks -= len(self.window.popleft())
        self.last = batch[-1].copy()

    def take_window(self) -> np.ndarray:
        """The records since the last call (for the status line), the latest WINDOW at most."""
        with self._window_lock:
            window = list(self.window)
            self.window.clear()
            self._window_ticks = 0
        return np.concatenate(window) if window else np.zeros(0, dtype=TICK_DTYPE)

    def summary(self) -> dict:
        err, comp = self.period_errors, self.compute
        duration = (int(self.last["t_ns"]) - self.first_t_ns) * 1e-9 if self.last is not None else 0.0
        return {
            "ticks": self.ticks,
            "duration_s": duration,
            "rate_hz": (self.ticks - 1) / duration if duration > 0 else 0.0,
            "missed_deadlines": self.missed,
            "period_error_us": {q: err.quantile(p) / 1e3 for q, p in (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999))}
            | {"max": (err.max if err.n else 0.0) / 1e3},
            "compute_us": {"p50": comp.quantile(0.5) / 1e3, "p99": comp.quantile(0.99) / 1e3},
            "faults_seen": faults.describe(self.flags_seen),
            "last_force_n": [float(v) for v in self.last["force"]] if self.last is not None else None,
        }


#: Slack for the next tick's compute time.
FOLLOW_MARGIN_NS = 20_000


def due_ns(last: np.void, period_ns: int) -> int:
    """When the record after ``last`` should be in the ring: a period after ``last`` started,
    plus its compute time, plus FOLLOW_MARGIN_NS."""
    return int(last["t_ns"]) + period_ns + int(last["compute_ns"]) + FOLLOW_MARGIN_NS


class Feeder:
    """Runs ``service`` (a sink with start() and close()) on its own thread with its own reader of
    the ring. Records it falls a whole ring behind on are lost to it alone and counted in
    ``missed``; if it raises, ``error`` says why and it stops.

    It follows the ticks rather than polling: it sleeps until EARLY_NS before the next record is
    due (``due_ns``) and spins, without the GIL, until it lands, at most EARLY_NS past the due
    time; a record later than that is polled for every POLL_S. The sleep's overshoot (tens of
    microseconds, and more on a virtual CPU) is spent before the record is there, not after it,
    and the thread wakes once a tick. A service that needs no tick's latency (a viewer) gives
    ``interval_s`` instead, and is handed what came every interval."""

    EARLY_NS = 120_000
    POLL_S = 100e-6

    def __init__(self, ring: Ring, service, period_ns: int, interval_s: float | None = None):
        self.service, self.period_ns, self.interval_s = service, period_ns, interval_s
        self.reader = ring.reader(start=0)
        self.component = getattr(service, "component", type(service).__name__)
        self.error: Exception | None = None
        service.feeder = self
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"omni-{self.component.replace(' ', '-')}", daemon=True)

    @property
    def missed(self) -> int:
        return self.reader.missed

    def start(self) -> None:
        self.service.start()
        self._thread.start()

    def close(self) -> None:
        """Hand over what is left, then close the service."""
        self._stop.set()
        if self._thread.ident is not None:
            self._thread.join(timeout=10.0)
        if self.error is None and not self._thread.is_alive():
            self._pump()
        self.service.close()

    def _pump(self) -> np.ndarray:
        batch = self.reader.drain()
        if len(batch):
            self.service(batch)
        return batch

    def _run(self) -> None:
        # Niceness 0, as the scene thread's: a subscriber's latency is this thread's deadline. A
        # service fed at intervals has none, and yields the CPU to those that do.
        yield_to_servo(niceness=0 if self.interval_s is None else HELPER_NICENESS)
        tight_timer()
        try:
            head, ts = self.reader.ring.head, np.zeros(2, dtype=np.int64)
            while not self._stop.is_set():
                batch = self._pump()
                if self.interval_s is not None:
                    self._stop.wait(self.interval_s)
                elif len(batch):
                    due = due_ns(batch[-1], self.period_ns)
                    await_count(head, self.reader.cursor, due - self.EARLY_NS, due + self.EARLY_NS, ts)
                else:
                    time.sleep(self.POLL_S)
        except Exception as e:  # the server stops on it and says why
            self.error = e


class Edge:
    """The edge thread: it drains the ring every ``interval_s`` into the in-process sinks (the
    stats first) and writes the heartbeat the loop's watchdog reads (``edge_timeout_ms``). A
    sink that raises stops the heartbeat, so the loop zeroes the force; its error is kept in
    ``errors``. Publishers get their own thread and ring reader instead (``Feeder``)."""

    def __init__(self, ring: Ring, control: np.ndarray, sinks: list[Sink], interval_s: float = 0.005):
        self.reader = ring.reader(start=0)
        self.control = control
        self.sinks = list(sinks)
        self.interval = interval_s
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omni-edge", daemon=True)

    def start(self) -> None:
        self.control.i8[CT.edge_heartbeat_ns] = python_monotonic_ns()
        self._thread.start()

    def stop(self) -> None:
        """Drain what is left, then stop (a no-op if it never started)."""
        self._stop.set()
        if self._thread.ident is None:
            return
        self._thread.join(timeout=30.0)
        self.pump()

    def pump(self) -> np.ndarray:
        """Hand what is new to the sinks and feed the watchdog; returns the batch."""
        batch = self.reader.drain()
        if len(batch) and not self.errors:
            for sink in self.sinks:
                try:
                    sink(batch)
                except Exception as e:  # a dead sink stops the heartbeat: the loop zeroes the force
                    self.errors.append(f"{getattr(sink, '__name__', type(sink).__name__)}: {e!r}")
                    return batch
        if not self.errors:
            self.control.i8[CT.edge_heartbeat_ns] = python_monotonic_ns()
        return batch

    def _run(self) -> None:
        yield_to_servo()
        tight_timer()
        while not self._stop.is_set():
            self.pump()
            time.sleep(self.interval)
