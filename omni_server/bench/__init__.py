"""Benchmarks behind ``omni-server bench NAME``; each prints one JSON object.

The machine is shared and noisy, so every figure is a median over repeats, and every comparison
is measured side by side in the same run.
"""

from __future__ import annotations

import importlib
import time
from typing import Callable

import numpy as np

#: name -> module with ``run(config, args) -> dict``, imported only when asked for.
BENCHMARKS = {
    "kinematics": "omni_server.bench.kinematics",
    "recording": "omni_server.bench.recording",
    "rendering": "omni_server.bench.rendering",
    "ros2": "omni_server.bench.ros2",
    "servo": "omni_server.bench.servo",
    "soak": "omni_server.bench.soak",
    "startup": "omni_server.bench.startup",
    "teleop": "omni_server.bench.teleop",
    "view": "omni_server.bench.view",
    "zenoh": "omni_server.bench.zenoh",
}


def load(name: str):
    return importlib.import_module(BENCHMARKS[name])


def per_call_ns(fn: Callable[[], object], calls: int, repeats: int = 15) -> dict:
    """Median and p90 over ``repeats`` of the mean cost of ``calls`` back-to-back calls, in ns."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter_ns() - t0) / calls)
    return {"median_ns": float(np.median(samples)), "p90_ns": float(np.percentile(samples, 90))}


def median_s(fn: Callable[[], object], repeats: int = 7) -> float:
    """Median wall time of ``fn()`` in seconds."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))
