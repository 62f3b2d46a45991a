"""``omni-server bench servo``: the servo loop's timing against the machine's own noise floor.

The servo runs the dense 80k-triangle scene with a scripted operator tracing over the rock (a
labyrinth-style path, pressing on the surface) while the edge drains the ring. Alternating with
it in blocks, in the same run, a bare numba loop busy-waits to the same deadlines doing nothing:
what it misses is the shared machine's preemption, which no loop can beat. Figures: period error
(start minus deadline) p50/p99/p99.9/max, missed deadlines (``clock.missed_deadlines``),
compute per tick, scene-thread refresh rate, ring records dropped, and the servo thread's
involuntary context switches per second (from /proc). ``--load`` repeats it beside loads it
starts and stops itself: two busy processes, and a memory- and IO-heavy one.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from numba import njit

from .. import kinematics as kin
from ..config import Config
from ..drivers import scripts
from ..drivers.sim import SimDriver
from ..scene import load_scene
from ..server import REPO, Server
from ..servo import scheduling
from ..servo.params import spin_ns
from ..servo.clock import missed_deadlines, monotonic_ns, next_deadline, wait_until


@njit(cache=True, nogil=True)
def bare_loop(period_ns, ticks, spin_ns, errors):
    """Busy-wait (or sleep then spin) to absolute deadlines, paced as the servo, recording each
    start's lateness."""
    ts = np.zeros(2, dtype=np.int64)
    deadline = monotonic_ns(ts)
    for i in range(ticks):
        now = wait_until(deadline, spin_ns, ts)
        errors[i] = now - deadline
        deadline = next_deadline(deadline, now, period_ns)


def _bare_block(config: Config, period: int, ticks: int, spin: int) -> np.ndarray:
    """The bare loop on a thread placed and scheduled as the servo's would be, with the keeper."""
    errors = np.empty(ticks, dtype=np.int64)
    cpu = scheduling.servo_cpu(config.servo)

    c, placed, go, realtime = config.servo, threading.Event(), threading.Event(), []

    def body():
        if cpu is not None:
            scheduling.pin_thread(cpu)
        realtime.append(c.realtime and scheduling.make_realtime(c.priority) is None)
        scheduling.tight_timer()
        placed.set()
        go.wait()
        bare_loop(period, ticks, spin, errors)

    t = threading.Thread(target=body)
    t.start()
    placed.wait()
    keeper = scheduling.start_keeper(cpu, beside_fifo=realtime[0]) if c.keeper and cpu is not None else None  # as the server's
    try:
        go.set()
        t.join()
    finally:
        if keeper is not None:
            keeper.kill()
            keeper.wait()
    return errors


def timing(errors_ns: np.ndarray, period_ns: int) -> dict:
    e = np.asarray(errors_ns, dtype=float)
    missed = missed_deadlines(errors_ns, period_ns)
    skipped = int(np.sum(np.maximum(np.asarray(errors_ns) // period_ns - 1, 0)))
    return {
        "ticks": int(e.size),
        "period_error_us": {
            "p50": float(np.percentile(e, 50)) / 1e3,
            "p99": float(np.percentile(e, 99)) / 1e3,
            "p99.9": float(np.percentile(e, 99.9)) / 1e3,
            "max": float(e.max()) / 1e3,
        },
        "missed_deadlines": missed,
        "missed_share": missed / (e.size + skipped),  # of all deadlines, ticked or skipped
    }


def rock_tour(scene, start, seconds: float, laps: int) -> np.ndarray:
    """A path over the rock's upper surface, pressed lightly, like the labyrinth trace."""
    lo, hi = scene.bounds
    c = 0.5 * (lo + hi)
    r = 0.35 * (hi[0] - lo[0])
    a = np.linspace(0, 2 * np.pi * laps, 24 * laps)
    pts = np.stack([c[0] + r * np.cos(a) * np.linspace(1, 0.3, a.size), np.full(a.size, hi[1] + 0.01), c[2] + r * np.sin(a)], axis=1)
    surf = np.array([scripts.nearest_surface(scene, p)[0] for p in pts])
    return scripts.trace(surf, start, seconds, 0.004)


class _Blocks:
    """Run the servo for one block at a time on one long script, collecting records."""

    def __init__(self, config: Config, scene, seconds_total: float):
        self.config, self.scene = config, scene
        start = scripts.start_point(scene, config.device.arm)
        self.table = rock_tour(scene, start, seconds_total, laps=max(1, int(seconds_total // 10)))
        self.q0 = kin.inverse(start, config.device.arm)

    def run(self, seconds: float) -> tuple[np.ndarray, dict]:
        driver = SimDriver(self.config.device.arm, self.table, self.q0, hand_stiffness=self.config.driver.sim.hand_stiffness)
        records = []
        server = Server(self.config, scene=self.scene, driver=driver, sinks=[lambda b: records.append(b["period_error_ns"].copy())])
        server.compile()
        t0 = time.monotonic()
        refreshes0 = server.feed.refreshes
        server.start(duration_s=seconds)
        server.wait(seconds + 30)
        summary = server.stop()
        summary["refresh_hz"] = (server.feed.refreshes - refreshes0) / (time.monotonic() - t0)
        return np.concatenate(records), summary


#: Each server block runs this much longer, and its first STARTUP_S are reported apart
#: (``startup_missed``): the other threads are still starting then, and the force is ramping in.
#: A server starts once and runs for hours; the figures are of the hours.
STARTUP_S = 1.0


def compare(config: Config, scene, rate_hz: float, blocks: int, block_s: float) -> dict:
    cfg = replace(config, servo=replace(config.servo, rate_hz=rate_hz))
    period = int(round(1e9 / rate_hz))
    spin = spin_ns(cfg.servo, period, scheduling.servo_cpu(cfg.servo) is not None)  # the servo's own
    runner = _Blocks(cfg, scene, block_s + STARTUP_S)
    servo_err, bare_err, compute50, compute99, refresh, dropped, switches, startup = [], [], [], [], [], 0, [], 0
    for _ in range(blocks):
        err, summary = runner.run(block_s + STARTUP_S)
        skip = int(STARTUP_S * rate_hz)
        startup += missed_deadlines(err[:skip], period)
        servo_err.append(err[skip:])
        switches.append(summary.get("servo_context_switches_per_s", {}).get("involuntary", float("nan")))
        compute50.append(summary["compute_us"]["p50"])
        compute99.append(summary["compute_us"]["p99"])
        refresh.append(summary["refresh_hz"])
        dropped += summary["dropped_records"]
        bare_err.append(_bare_block(cfg, period, int(block_s * rate_hz), spin))
    servo, floor = timing(np.concatenate(servo_err), period), timing(np.concatenate(bare_err), period)
    return {
        "rate_hz": rate_hz,
        "blocks": blocks,
        "block_s": block_s,
        "servo": servo | {"compute_us": {"p50": float(np.median(compute50)), "p99": float(np.median(compute99))}},
        "startup_missed": startup,
        "bare_loop": floor,
        "excess_missed_share": servo["missed_share"] - floor["missed_share"],
        "p99.9_ratio_to_bare": servo["period_error_us"]["p99.9"] / max(floor["period_error_us"]["p99.9"], 1e-3),
        "scene_refresh_hz": float(np.median(refresh)),
        "ring_records_dropped": dropped,
        "servo_involuntary_switches_per_s": float(np.median(switches)),
    }


#: The loads ``--load`` runs beside the servo, as Python programs: what a laptop running a 3D
#: view, a game engine or a build beside the server looks like.
BUSY = "while True: pass"
MEMORY_AND_IO = """
import os, tempfile
buf = bytearray(256 << 20)
fd, path = tempfile.mkstemp(prefix="omni-load-")
os.close(fd)
n = 0
try:
    while True:
        n += 1
        buf[:: 4096] = bytes([n % 256]) * len(range(0, len(buf), 4096))  # dirty every page
        with open(path, "wb") as f:
            f.write(buf[: 64 << 20])
            f.flush()
            os.fsync(f.fileno())
        with open(path, "rb") as f:
            f.read()
finally:
    os.unlink(path)
"""
LOADS = {"idle": (), "two busy processes": (BUSY, BUSY), "memory and IO": (MEMORY_AND_IO,)}


@contextlib.contextmanager
def load(name: str):
    """Run the load ``name`` (LOADS) in processes of its own while the block runs."""
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for code in LOADS[name]]
    try:
        time.sleep(0.5 if procs else 0.0)  # let them get going
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def under_load(config: Config, scene, blocks: int, block_s: float) -> dict:
    """The servo and the bare loop, alternated, at 1 kHz under each load, and at 4 kHz beside
    two busy processes."""
    out = {}
    for name in LOADS:
        with load(name):
            out[f"1kHz, {name}"] = compare(config, scene, 1000.0, blocks, block_s)
    with load("two busy processes"):
        out["4kHz, two busy processes"] = compare(config, scene, 4000.0, blocks, block_s)
    return out


def on_device(config: Config, seconds: float) -> dict:
    """The device's own scheduler as the clock (``--driver openhaptics``): the rate it achieved,
    the jitter of its calls (each against one period after the last) and the tick's cost inside
    its callback, on the configured scene."""
    cfg = replace(config, driver=replace(config.driver, kind="openhaptics"))
    errors = []
    server = Server(cfg, sinks=[lambda b: errors.append(b["period_error_ns"].copy())])
    server.start(duration_s=seconds)
    server.wait(seconds + 60)
    summary = server.stop()
    return {"driver": server.driver.describe(), "rate_hz": summary["rate_hz"], "seconds": seconds,
            **timing(np.concatenate(errors), server.period_ns), "compute_us": summary["compute_us"],
            "driver_error": summary.get("driver_error")}  # fmt: skip


def devices_compared(config: Config, scene, devices: int, blocks: int, block_s: float) -> dict:
    """One device against ``devices`` in one loop (rig.Rig: the real servo thread, placed as a
    run places it), alternated block by block, each device tracing the rock with its own scene
    thread. Per block kind: the compute per tick (the sum of its devices' ``compute_ns``), the
    missed deadlines and period error of the first device (the loop's clock) and of the last (its
    tick starts after the others'), after the first STARTUP_S, and the servo thread's involuntary
    context switches a second."""
    from ..config import DeviceEntry
    from ..rig import Rig

    start = scripts.start_point(scene, config.device.arm)
    table, q0 = rock_tour(scene, start, block_s + STARTUP_S, laps=1), kin.inverse(start, config.device.arm)
    skip = int(STARTUP_S * config.servo.rate_hz)
    got: dict[int, dict[str, list]] = {n: {"compute": [], "first": [], "last": [], "switches": []} for n in (1, devices)}
    # A first block, not counted: a process's first server missed its deadlines by ~9 us
    # throughout (p50), whichever kind it was, and the blocks after it by 0.01 us.
    for i, n in enumerate((1, *[k for _ in range(blocks) for k in (1, devices)])):
        records = [[] for _ in range(n)]
        servers = [Server(config, scene=scene, driver=SimDriver(config.device.arm, table, q0), sinks=[r.append]) for r in records]
        entries = tuple(DeviceEntry(f"d{k}", config.device, config.driver) for k in range(n))
        rig = servers[0] if n == 1 else Rig(replace(config, devices=entries), servers=servers)
        rig.start(duration_s=block_s + STARTUP_S)
        rig.wait(block_s + 60)
        summary = rig.stop()
        if i == 0:
            continue
        leader = summary["devices"]["d0"] if n > 1 else summary
        got[n]["switches"].append(leader.get("servo_context_switches_per_s", {}).get("involuntary", float("nan")))
        ticks = [np.concatenate(r)[skip:] for r in records]
        common = min(len(t) for t in ticks)
        got[n]["compute"].append(np.sum([t["compute_ns"][:common] for t in ticks], axis=0) / 1e3)
        got[n]["first"].append(ticks[0]["period_error_ns"])
        got[n]["last"].append(ticks[-1]["period_error_ns"])
    period = int(round(1e9 / config.servo.rate_hz))
    out = {}
    for n, g in got.items():
        compute = np.concatenate(g["compute"])
        out[str(n)] = {"compute_us_per_tick": {"p50": float(np.median(compute)), "p99": float(np.percentile(compute, 99))},
                       "first_device": timing(np.concatenate(g["first"]), period), "last_device": timing(np.concatenate(g["last"]), period),
                       "servo_involuntary_switches_per_s": float(np.median(g["switches"]))}  # fmt: skip
    one, many = out["1"], out[str(devices)]
    out["compute_ratio"] = {q: many["compute_us_per_tick"][q] / one["compute_us_per_tick"][q] for q in ("p50", "p99")}
    # Each block against the one just before it: the machine's noise moves a block's median by a third.
    out["compute_ratio_p50_by_block"] = [float(np.median(b) / np.median(a)) for a, b in zip(got[1]["compute"], got[devices]["compute"])]
    out["blocks"] = {"each": blocks, "seconds": block_s, "order": [1, devices]}
    return out


#: A subscriber in a process of its own: every tick of one device's state, until told to stop.
DEVICE_SUBSCRIBER = """
import struct, sys, time, numpy as np, zenoh
from omni_server.config import ZenohConfig
from omni_server.transport.session import keys, session_config
zc = ZenohConfig(connect=(sys.argv[1],), listen=(), device=sys.argv[2])
got = []
with zenoh.open(session_config(zc, listen=False)) as session:
    sub = session.declare_subscriber(keys(zc)["state"], lambda sample: got.append(struct.unpack_from("<q", bytes(sample.payload), 8)[0]))
    print("ready", flush=True)
    sys.stdin.readline()
    time.sleep(1.0)  # what is still on its way
np.save(sys.argv[3], np.array(got, dtype=np.int64))
"""


def delivered(config: Config, scene, devices: int, seconds: float) -> dict:
    """``devices`` in one loop (rig.Rig), each published by its zenoh bridge on one shared
    session, each to a subscriber in another process: per device, the ticks run, the states
    delivered and the ticks missing from them."""
    import tempfile

    from ..config import DeviceEntry
    from ..rig import Rig
    from ..transport.bridge import ZenohBridge
    from .zenoh import _port

    endpoint = f"tcp/127.0.0.1:{_port()}"
    names = [f"d{k}" for k in range(devices)]
    start = scripts.start_point(scene, config.device.arm)
    table, q0 = rock_tour(scene, start, seconds, laps=1), kin.inverse(start, config.device.arm)
    configs = [replace(config, zenoh=replace(config.zenoh, listen=(endpoint,), device=name)) for name in names]
    servers = [Server(c, scene=scene, driver=SimDriver(config.device.arm, table, q0)) for c in configs]
    for server, c in zip(servers, configs):
        server.zenoh_session = servers[0].zenoh_session  # the first bridge opens it
        server.attach(ZenohBridge(server, c.zenoh))
    entries = tuple(DeviceEntry(name, config.device, config.driver) for name in names)
    rig = Rig(replace(configs[0], devices=entries), servers=servers)
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"{name}.npy" for name in names]
        subs = [subprocess.Popen([sys.executable, "-c", DEVICE_SUBSCRIBER, endpoint, name, str(out)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True) for name, out in zip(names, outs)]  # fmt: skip
        try:
            for sub in subs:
                sub.stdout.readline()
            rig.start(duration_s=seconds)
            time.sleep(1.0)
            rig.wait(seconds + 60)
            summary = rig.stop()["devices"]
            for sub in subs:
                sub.stdin.write("done\n")
                sub.stdin.flush()
                sub.wait(timeout=60)
        finally:
            for sub in subs:
                sub.kill()
        got = [np.load(out) for out in outs]
    out = {}
    for name, ticks in zip(names, got):
        run = summary[name]["ticks"]
        out[name] = {"ticks": run, "delivered": int(len(ticks)), "missing": int(run - len(np.intersect1d(ticks, np.arange(run))))}
    return out


def run(config: Config, args) -> dict:
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"  # a short smoke run for tests
    if getattr(args, "driver", "sim") == "openhaptics":
        return {"openhaptics": on_device(config, 2.0 if quick else 30.0)}
    scene = load_scene(REPO / "scenes" / "dense_mesh.toml", config.device)
    if getattr(args, "devices", 1) > 1:
        blocks, block_s = (1, 2.0) if quick else (3, 10.0)
        result = {"idle": devices_compared(config, scene, args.devices, blocks, block_s)}
        result["idle"]["state_delivered"] = delivered(config, scene, args.devices, block_s)
        if getattr(args, "load", False):
            with load("two busy processes"):
                result["two busy processes"] = devices_compared(config, scene, args.devices, blocks, block_s)
                result["two busy processes"]["state_delivered"] = delivered(config, scene, args.devices, block_s)
        return {f"devices_{args.devices}": result, "targets": {"compute_ratio_p50_max": 2.2, "missed": "no worse than 1 device, within the noise",
                                                               "state_delivered": "every tick: missing 0"}}  # fmt: skip
    b1, s1, b4, s4 = (1, 2.0, 1, 1.0) if quick else (6, 10.0, 2, 10.0)
    result = {
        "1kHz": compare(config, scene, 1000.0, b1, s1),
        "4kHz": compare(config, scene, 4000.0, b4, s4),
        "targets_1kHz": {"excess_missed_share_max": 1e-4, "period_error_p99_us_max": 20, "p99.9_ratio_to_bare_max": 2,
                         "compute_p99_us_max": 50, "ring_records_dropped": 0},
        "targets_4kHz": {"missed_share_max": 1e-3},
    }  # fmt: skip
    if getattr(args, "load", False):
        result["loaded"] = under_load(config, scene, 1 if quick else 2, 2.0 if quick else 7.5)
        result["targets_loaded"] = {"1kHz idle: excess_missed_share_max": 1e-4, "1kHz two busy: missed_share_max": 5e-3,
                                    "1kHz two busy: period_error_p99_us_max": 50, "4kHz two busy: missed_share_max": 1e-2}  # fmt: skip
    if getattr(args, "scheduling", False):
        result["scheduling_1kHz"] = {
            name: compare(replace(config, servo=replace(config.servo, **kw)), scene, 1000.0, 1 if quick else 2, s1)
            for name, kw in (("pinned (default)", {}), ("not_pinned", {"pin": False}),
                             ("sched_fifo_pinned", {"sched_fifo": True}), ("sched_fifo_not_pinned", {"sched_fifo": True, "pin": False}))
        }  # fmt: skip
    return result
