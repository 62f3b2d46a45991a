"""``omni-server bench zenoh``: tick-to-subscriber latency in another process, delivery, and the
servo's timing with and without publishing, in alternating blocks of one run.

Latency is the subscriber's CLOCK_MONOTONIC when its zenoh callback runs minus the record's tick
start (both processes read the same clock): it includes the wait for the bridge's feeder.

The floor: a plain zenoh publisher in a process of its own, on the CPUs the server's edge has
(all but the servo's), the state's size every period, with the bridge's publisher options, to a
subscriber that runs the same code as the server's, in blocks alternated with the server's. It
runs beside a servo that publishes nothing (the same config, the servo's figures without
publishing), so that both see the same machine and differ only in the path to the subscriber: a
spinning servo alone raised the floor's p99 from 241 to 410 us here. The floor with no servo
beside it is reported too (``floor_alone_latency_us``). ``--load`` repeats the comparison beside
the loads of ``bench servo --load``.

The subscriber runs off the servo's CPU, as every process on a machine set up for the server
does (README, 'Real-time scheduling'): a thread the kernel puts on that CPU waits behind the
servo's spin. The same comparison with a subscriber free to run anywhere is reported apart
(``roaming``). Latency is taken after each block's first second (``STARTUP_S``; the server's
threads are starting then, the floor's is not), and, for the comparison with the floor, outside
the 2 s after the scene swap below (the floor swaps nothing); both are reported apart.

Each publishing block also swaps the scene half-way through (a client's cmd/scene) and counts
the deadlines missed within 500 ticks of it.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..client import Client
from ..config import Config
from ..server import REPO, Server
from ..servo import scheduling
from ..servo.clock import missed_deadlines
from ..servo.loop import CT
from ..transport import wire
from ..transport.bridge import ZenohBridge
from .servo import LOADS, STARTUP_S, load, timing

#: The end of a subscriber script: wait until 3 s pass without a message, once the first has come.
UNTIL_QUIET = textwrap.dedent(
    """
    def until_quiet(got):
        seen = -1
        while True:
            time.sleep(3.0)
            if len(got) == seen and seen > 0:
                return
            seen = len(got)
    """
)

SUBSCRIBER = UNTIL_QUIET + textwrap.dedent(
    """
    import os, struct, sys, time, numpy as np, zenoh
    os.sched_setaffinity(0, {int(c) for c in sys.argv[3].split(",")})  # before zenoh makes its threads
    from omni_server.config import ZenohConfig
    from omni_server.transport.session import keys, session_config
    zc = ZenohConfig(connect=(sys.argv[1],), listen=())
    got, joints = [], []
    def arrival(into):
        def arrived(sample):  # timed on arrival, before any decoding beyond the two integers
            now = time.monotonic_ns()
            into.append((now, *struct.unpack_from("<qq", bytes(sample.payload), 8)))
        return arrived
    with zenoh.open(session_config(zc, listen=False)) as session:
        subs = [session.declare_subscriber(keys(zc)[topic], arrival(into)) for topic, into in (("state", got), ("joint_states", joints))]
        print("ready", flush=True)
        until_quiet(got)
    a, j = (np.array(x, dtype=np.int64).reshape(-1, 3) for x in (got, joints))
    np.savez(sys.argv[2], ticks=a[:, 1], latency_ns=a[:, 0] - a[:, 2], joint_ticks=j[:, 1], joint_latency_ns=j[:, 0] - j[:, 2])
    """
)


FLOOR = textwrap.dedent(
    """
    import os, struct, sys, time, zenoh
    os.sched_setaffinity(0, {int(c) for c in sys.argv[5].split(",")})  # the edge's CPUs
    from omni_server.config import ZenohConfig
    from omni_server.transport.session import keys, session_config
    zc = ZenohConfig(listen=(sys.argv[1],), connect=())
    size, period, seconds = int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    payload = bytearray(size)
    with zenoh.open(session_config(zc, listen=True)) as session:
        pub = session.declare_publisher(keys(zc)["state"], express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        print("ready", flush=True)
        sys.stdin.readline()  # the subscriber is in
        deadline = time.monotonic_ns()
        for tick in range(int(seconds * 1e9 / period)):
            deadline += period
            while (left := deadline - time.monotonic_ns()) > 0:
                time.sleep(left / 1e9)
            struct.pack_into("<qq", payload, 8, tick, time.monotonic_ns())
            pub.put(bytes(payload))
    """
)


SWAP_WINDOW_S = 2.0


def client_cpus(config: Config, roaming: bool) -> str:
    """The CPUs a subscriber or the floor's publisher may run on, as its argument: all of them
    (``roaming``), or all but the servo's."""
    cpus = set(scheduling.PROCESS_CPUS) - (set() if roaming else {scheduling.servo_cpu(config.servo)})
    return ",".join(map(str, sorted(cpus)))


def _subscriber(endpoint: str, out: Path, cpus: str) -> subprocess.Popen:
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(out), cpus], stdout=subprocess.PIPE, text=True)
    sub.stdout.readline()
    return sub


def _floor_block(config: Config, seconds: float, out: Path, roaming: bool = False, beside: list | None = None) -> np.ndarray:
    """The plain publisher for ``seconds``; returns its latencies (ns) as the subscriber saw them,
    after the first STARTUP_S. With ``beside`` (a list), a servo that publishes nothing runs all
    the while, and its period errors (ns) are added to the list."""
    endpoint = f"tcp/127.0.0.1:{_port()}"
    period = int(round(1e9 / config.servo.rate_hz))
    edge_cpus = client_cpus(config, roaming=False)
    server = None
    if beside is not None:
        server = Server(config, sinks=[lambda b: beside.append(b["period_error_ns"].copy())])
        server.start()
    pub = subprocess.Popen([sys.executable, "-c", FLOOR, endpoint, str(wire.STATE.itemsize), str(period), str(seconds), edge_cpus],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        pub.stdout.readline()
        sub = _subscriber(endpoint, out, client_cpus(config, roaming))
        time.sleep(1.0)  # as for the server: let the subscription reach the publisher
        pub.stdin.write("go\n")
        pub.stdin.flush()
        pub.wait(timeout=seconds + 60)
        sub.wait(timeout=60)
    finally:
        pub.kill()
        if server is not None:
            server.stop()
    got = np.load(out)
    return got["latency_ns"][got["ticks"] >= STARTUP_S * config.servo.rate_hz]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _block(config: Config, seconds: float, out: Path, roaming: bool = False) -> tuple[np.ndarray, dict]:
    """One publishing run of ``seconds``: a subscriber process times the ticks and, half-way, a
    client swaps the scene. Returns (period errors ns, delivery figures: the latencies of the
    first STARTUP_S, of the SWAP_WINDOW_S after the swap, and of the rest)."""
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = replace(config, zenoh=replace(config.zenoh, listen=(endpoint,)), control=replace(config.control, allow_remote=True))
    errors, ticks = [], []
    server = Server(cfg, sinks=[lambda b: (errors.append(b["period_error_ns"].copy()), ticks.append(b["tick"].copy()))])
    server.attach(ZenohBridge(server, cfg.zenoh))
    sub = _subscriber(endpoint, out, client_cpus(config, roaming))
    time.sleep(1.0)  # let the subscription reach the server
    server.start(duration_s=seconds)
    time.sleep(seconds / 2)
    with Client(endpoint) as client:
        swap_tick = int(server.control.i8[CT.ticks])
        client.load_scene((REPO / "scenes" / "thin_plate.toml").read_text())
    server.wait(seconds + 30)
    summary = server.stop()
    err, tick = np.concatenate(errors), np.concatenate(ticks)
    sub.wait(timeout=60)
    got = np.load(out)
    rate = config.servo.rate_hz

    def windows(t):  # (in the first STARTUP_S, in the swap's window) for each tick
        return t < STARTUP_S * rate, (t >= swap_tick) & (t < swap_tick + SWAP_WINDOW_S * rate)

    lat, t = got["latency_ns"], got["ticks"]
    starting, swapping = windows(t)
    joint_starting, joint_swapping = windows(got["joint_ticks"])
    return err, {"ticks": summary["ticks"], "received": int(len(t)), "latency_ns": lat[~starting & ~swapping],
                 "joint_states_latency_ns": got["joint_latency_ns"][~joint_starting & ~joint_swapping],
                 "startup_latency_ns": lat[starting], "swap_latency_ns": lat[swapping],
                 "swap_window_missed": missed_deadlines(err[np.abs(tick - swap_tick) <= 500], server.period_ns)}  # fmt: skip


def percentiles_us(latency_ns: np.ndarray) -> dict:
    lat = latency_ns / 1e3
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}


def _pair(config: Config, seconds: float, tmp: Path, roaming: bool, acc: dict, quiet: list) -> np.ndarray:
    """One server block and one floor block beside a servo that publishes nothing (whose period
    errors go to ``quiet``), added to ``acc``; returns the publishing server's period errors."""
    n = len(acc.setdefault("latency_ns", []))
    err, d = _block(config, seconds, tmp / f"served{n}.npz", roaming)
    for key in ("latency_ns", "joint_states_latency_ns", "startup_latency_ns", "swap_latency_ns"):
        acc.setdefault(key, []).append(d[key])
    acc.setdefault("swap_window_missed", []).append(d["swap_window_missed"])
    acc["sent"], acc["received"] = acc.get("sent", 0) + d["ticks"], acc.get("received", 0) + d["received"]
    acc.setdefault("floor", []).append(_floor_block(config, seconds, tmp / f"floor{n}.npz", roaming, beside=quiet))
    return err


def _against_floor(acc: dict) -> dict:
    ours, plain = (percentiles_us(np.concatenate(acc[key])) for key in ("latency_ns", "floor"))
    # Block by block too: one stall of the shared machine's in a block moves its p99 a long way.
    pairs = [(percentiles_us(a), percentiles_us(b)) for a, b in zip(acc["latency_ns"], acc["floor"])]
    ratios = {q: [round(o[q] / f[q], 3) for o, f in pairs] for q in ("p50", "p99")}
    return {"latency_us": ours, "floor_latency_us": plain, "p50_ratio_to_floor": ours["p50"] / plain["p50"],
            "p99_ratio_to_floor": ours["p99"] / plain["p99"], "block_ratios_to_floor": ratios,
            "median_block_p99_ratio_to_floor": float(np.median(ratios["p99"])),
            "delivered_share": acc["received"] / acc["sent"], "ticks_sent": acc["sent"],
            "joint_states_latency_us": percentiles_us(np.concatenate(acc["joint_states_latency_ns"])),
            "startup_latency_us": percentiles_us(np.concatenate(acc["startup_latency_ns"])),
            "swap_latency_us": percentiles_us(np.concatenate(acc["swap_latency_ns"])),
            "swap_window_missed": acc["swap_window_missed"]} | (
            {"floor_alone_latency_us": percentiles_us(np.concatenate(acc["floor_alone"]))} if "floor_alone" in acc else {})  # fmt: skip


def latency_against_floor(config: Config, blocks: int, seconds: float, tmp: Path) -> dict:
    """The server's state latency and the plain publisher's, alternated block by block."""
    acc = {}
    for _ in range(blocks):
        _pair(config, seconds, tmp, False, acc, [])
    return _against_floor(acc)


def run(config: Config, args) -> dict:
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"
    blocks, seconds = (1, 2.5) if quick else (3, 10.0)
    period = int(round(1e9 / config.servo.rate_hz))
    kept_off, roaming, with_pub, without = {}, {}, [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(blocks):
            with_pub.append(_pair(config, seconds, Path(tmp), False, kept_off, without))
            _pair(config, seconds, Path(tmp), True, roaming, without)
            kept_off.setdefault("floor_alone", []).append(_floor_block(config, seconds, Path(tmp) / "alone.npz"))
        result = _against_floor(kept_off) | {
            "roaming": _against_floor(roaming),
            "servo_with_publishing": timing(np.concatenate(with_pub), period),
            "servo_without_publishing": timing(np.concatenate(without), period),
            "targets": {"p50_ratio_to_floor_max": 1.5, "p99_ratio_to_floor_max (idle)": 2.0, "delivered_share": 1.0},
        }  # fmt: skip
        if getattr(args, "load", False):
            result["loaded"] = {}
            for name in LOADS:
                with load(name):
                    result["loaded"][name] = latency_against_floor(config, 1 if quick else 2, 2.5 if quick else 7.5, Path(tmp))
    return result
