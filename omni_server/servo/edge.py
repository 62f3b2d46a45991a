"""The edge thread: drains the tick ring in bursts and hands every batch to the sinks.

Sinks (publishers, recorders, stats) are callables taking a batch of records (TICK_DTYPE array).
The edge also keeps the loop's edge watchdog fed; if a sink raises, the edge stops feeding it,
the loop flags ``EDGE_DEAD`` and zeroes the force, and the error is reported at shutdown.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from .. import faults
from .clock import missed_deadlines, python_monotonic_ns, tight_timer, yield_to_servo
from .loop import CT_EDGE_HEARTBEAT_NS
from .record import TICK_DTYPE
from .shared import Ring

Sink = Callable[[np.ndarray], None]


class Stats:
    """Running figures over every record seen, and over the last status window."""

    def __init__(self):
        self.ticks = 0
        self.missed = 0  # deadlines missed (a tick started over one period late)
        self.flags_seen = 0
        self.period_errors: list[np.ndarray] = []
        self.compute: list[np.ndarray] = []
        self.last: np.ndarray | None = None
        self.first_t_ns: int | None = None
        self.window: list[np.ndarray] = []

    def __call__(self, batch: np.ndarray) -> None:
        if self.first_t_ns is None:
            self.first_t_ns = int(batch["t_ns"][0])
        self.ticks += len(batch)
        self.flags_seen |= int(np.bitwise_or.reduce(batch["flags"]))
        self.period_errors.append(batch["period_error_ns"].copy())
        self.compute.append(batch["compute_ns"].copy())
        self.window.append(batch)
        self.last = batch[-1].copy()

    def take_window(self) -> np.ndarray:
        """The records since the last call (for the status line)."""
        window, self.window = self.window, []
        return np.concatenate(window) if window else np.zeros(0, dtype=TICK_DTYPE)

    def summary(self, period_ns: int) -> dict:
        err = np.concatenate(self.period_errors) if self.period_errors else np.zeros(1)
        comp = np.concatenate(self.compute) if self.compute else np.zeros(1)
        duration = (int(self.last["t_ns"]) - self.first_t_ns) * 1e-9 if self.last is not None else 0.0
        return {
            "ticks": self.ticks,
            "duration_s": duration,
            "rate_hz": (self.ticks - 1) / duration if duration > 0 else 0.0,
            "missed_deadlines": missed_deadlines(err, period_ns),
            "period_error_us": {q: float(np.percentile(err, p)) / 1e3 for q, p in (("p50", 50), ("p99", 99), ("p99.9", 99.9))}
            | {"max": float(err.max()) / 1e3},
            "compute_us": {"p50": float(np.percentile(comp, 50)) / 1e3, "p99": float(np.percentile(comp, 99)) / 1e3},
            "faults_seen": faults.describe(self.flags_seen),
            "last_force_n": [float(v) for v in self.last["force"]] if self.last is not None else None,
        }


class Edge:
    def __init__(self, ring: Ring, control: np.ndarray, sinks: list[Sink], interval_s: float = 0.002):
        self.reader = ring.reader(start=0)
        self.control = control
        self.sinks = list(sinks)
        self.interval = interval_s
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omni-edge", daemon=True)

    def start(self) -> None:
        self.control[CT_EDGE_HEARTBEAT_NS] = python_monotonic_ns()
        self._thread.start()

    def stop(self) -> None:
        """Drain what is left, then stop."""
        self._stop.set()
        self._thread.join(timeout=30.0)
        self.pump()

    def pump(self) -> int:
        batch = self.reader.drain()
        if len(batch) and not self.errors:
            for sink in self.sinks:
                try:
                    sink(batch)
                except Exception as e:  # a dead sink stops the heartbeat: the loop zeroes the force
                    self.errors.append(f"{getattr(sink, '__name__', type(sink).__name__)}: {e!r}")
                    return len(batch)
        if not self.errors:
            self.control[CT_EDGE_HEARTBEAT_NS] = python_monotonic_ns()
        return len(batch)

    def _run(self) -> None:
        yield_to_servo()
        tight_timer()
        while not self._stop.is_set():
            self.pump()
            time.sleep(self.interval)
