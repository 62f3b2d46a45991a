"""``omni-server bench zenoh``: tick-to-subscriber latency in another process, delivery, and the
servo's timing with and without publishing, in alternating blocks of one run.

Latency is the subscriber's CLOCK_MONOTONIC when its zenoh callback runs minus the record's tick
start (both processes read the same clock): it includes the wait for the bridge's feeder.

The floor: a plain zenoh publisher in a process of its own, the state's size every period, with
the bridge's publisher options, to a subscriber that runs the same code as the server's, in
blocks alternated with the server's. ``--load`` repeats the comparison beside the loads of
``bench servo --load``.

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
from ..servo.clock import missed_deadlines
from ..servo.loop import CT
from ..transport import wire
from ..transport.bridge import ZenohBridge
from .servo import LOADS, load, timing

SUBSCRIBER = textwrap.dedent(
    """
    import struct, sys, time, numpy as np, zenoh
    from omni_server.config import ZenohConfig
    from omni_server.transport.bridge import keys, session_config
    zc = ZenohConfig(connect=(sys.argv[1],), listen=())
    got = []
    def arrived(sample):  # timed on arrival, before any decoding beyond the two integers
        now = time.monotonic_ns()
        got.append((now, *struct.unpack_from("<qq", bytes(sample.payload), 8)))
    with zenoh.open(session_config(zc, listen=False)) as session:
        sub = session.declare_subscriber(keys(zc)["state"], arrived)
        print("ready", flush=True)
        seen = -1
        while True:  # until 3 s without a message after the first
            time.sleep(3.0)
            if len(got) == seen and seen > 0:
                break
            seen = len(got)
    a = np.array(got, dtype=np.int64).reshape(-1, 3)
    np.savez(sys.argv[2], ticks=a[:, 1], latency_ns=a[:, 0] - a[:, 2])
    """
)


FLOOR = textwrap.dedent(
    """
    import struct, sys, time, zenoh
    from omni_server.config import ZenohConfig
    from omni_server.transport.bridge import keys, session_config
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


def _subscriber(endpoint: str, out: Path) -> subprocess.Popen:
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(out)], stdout=subprocess.PIPE, text=True)
    sub.stdout.readline()
    return sub


def _floor_block(config: Config, seconds: float, out: Path) -> np.ndarray:
    """The plain publisher for ``seconds``; returns its latencies (ns) as the subscriber saw them."""
    endpoint = f"tcp/127.0.0.1:{_port()}"
    period = int(round(1e9 / config.servo.rate_hz))
    pub = subprocess.Popen([sys.executable, "-c", FLOOR, endpoint, str(wire.STATE.itemsize), str(period), str(seconds)], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        pub.stdout.readline()
        sub = _subscriber(endpoint, out)
        time.sleep(1.0)  # as for the server: let the subscription reach the publisher
        pub.stdin.write("go\n")
        pub.stdin.flush()
        pub.wait(timeout=seconds + 60)
        sub.wait(timeout=60)
    finally:
        pub.kill()
    return np.load(out)["latency_ns"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _block(config: Config, seconds: float, publish: bool, out: Path) -> tuple[np.ndarray, dict | None]:
    """One run of ``seconds``; when publishing, a subscriber process times the ticks and, half-way,
    a client swaps the scene. Returns (period errors ns, delivery figures)."""
    port = _port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = replace(config, zenoh=replace(config.zenoh, listen=(endpoint,)), control=replace(config.control, allow_remote=True))
    errors, ticks = [], []
    server = Server(cfg, sinks=[lambda b: (errors.append(b["period_error_ns"].copy()), ticks.append(b["tick"].copy()))])
    sub = None
    if publish:
        server.attach(ZenohBridge(server, cfg.zenoh))
        sub = _subscriber(endpoint, out)
        time.sleep(1.0)  # let the subscription reach the server
    server.start(duration_s=seconds)
    swap_tick = None
    if publish:
        time.sleep(seconds / 2)
        with Client(endpoint) as client:
            swap_tick = int(server.control.i8[CT.ticks])
            client.load_scene((REPO / "scenes" / "thin_plate.toml").read_text())
    server.wait(seconds + 30)
    summary = server.stop()
    err, tick = np.concatenate(errors), np.concatenate(ticks)
    delivered = None
    if sub is not None:
        sub.wait(timeout=60)
        got = np.load(out)
        near_swap = np.abs(tick - swap_tick) <= 500
        delivered = {"ticks": summary["ticks"], "received": int(len(got["ticks"])), "latency_ns": got["latency_ns"],
                     "swap_window_missed": missed_deadlines(err[near_swap], server.period_ns)}  # fmt: skip
    return err, delivered


def percentiles_us(latency_ns: np.ndarray) -> dict:
    lat = latency_ns / 1e3
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}


def latency_against_floor(config: Config, blocks: int, seconds: float, tmp: Path) -> dict:
    """The server's state latency and the plain publisher's, alternated block by block."""
    served, floor, sent, received = [], [], 0, 0
    for b in range(blocks):
        d = _block(config, seconds, True, tmp / f"served{b}.npz")[1]
        served.append(d["latency_ns"])
        sent, received = sent + d["ticks"], received + d["received"]
        floor.append(_floor_block(config, seconds, tmp / f"floor{b}.npz"))
    ours, plain = percentiles_us(np.concatenate(served)), percentiles_us(np.concatenate(floor))
    return {"latency_us": ours, "floor_latency_us": plain, "delivered_share": received / sent,
            "p50_ratio_to_floor": ours["p50"] / plain["p50"], "p99_ratio_to_floor": ours["p99"] / plain["p99"]}  # fmt: skip


def run(config: Config, args) -> dict:
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"
    blocks, seconds = (1, 2.0) if quick else (3, 10.0)
    period = int(round(1e9 / config.servo.rate_hz))
    with_pub, without, latency, floor, sent, received, swap_missed = [], [], [], [], 0, 0, []
    with tempfile.TemporaryDirectory() as tmp:
        for b in range(blocks):
            err, d = _block(config, seconds, True, Path(tmp) / f"sub{b}.npz")
            with_pub.append(err)
            latency.append(d["latency_ns"])
            sent, received = sent + d["ticks"], received + d["received"]
            swap_missed.append(d["swap_window_missed"])
            floor.append(_floor_block(config, seconds, Path(tmp) / f"floor{b}.npz"))
            without.append(_block(config, seconds, False, Path(tmp) / "none.npz")[0])
        ours, plain = percentiles_us(np.concatenate(latency)), percentiles_us(np.concatenate(floor))
        result = {
            "latency_us": ours,
            "floor_latency_us": plain,
            "p50_ratio_to_floor": ours["p50"] / plain["p50"],
            "p99_ratio_to_floor": ours["p99"] / plain["p99"],
            "delivered_share": received / sent,
            "ticks_sent": sent,
            "servo_with_publishing": timing(np.concatenate(with_pub), period),
            "servo_without_publishing": timing(np.concatenate(without), period),
            "scene_swaps": {"count": len(swap_missed), "missed_deadlines_within_500_ticks": swap_missed},
            "targets": {"p50_ratio_to_floor_max": 1.5, "p99_ratio_to_floor_max (idle)": 2.0, "delivered_share": 1.0},
        }
        if getattr(args, "load", False):
            result["loaded"] = {}
            for name in LOADS:
                with load(name):
                    result["loaded"][name] = latency_against_floor(config, 1 if quick else 2, 2.0 if quick else 7.5, Path(tmp))
    return result
