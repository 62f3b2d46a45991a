"""``omni-server bench view``: what the live Foxglove view costs, in alternating blocks of one run.

Four kinds of block, each a server with its zenoh bridge and a zenoh subscriber in another
process timing the state (as ``bench zenoh``):
- ``none``: no view;
- ``served``: the view, and nobody watching;
- ``viewer``: the view, with a Foxglove viewer in another process subscribed to every channel;
- ``direct``: the same viewer on the SDK's own port, past the view's front (transport/view_front.py),
  as every viewer was before the front;
- ``stuck``: the same, plus a second viewer that subscribes to everything and never reads.

For each: the servo's timing, the state's latency at the zenoh subscriber, and what the reading
viewer got (messages a second by channel, and the tick channel's latency: its wall clock on
arrival minus the message's log time, which is the tick's time on the same clock).

And ``churn``: with the dense scene (81,920 triangles) and a stuck viewer, what a client that
subscribes to the scene and unsubscribes 150 times, never reading, costs the server's memory.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..config import Config
from ..server import Server
from ..transport.bridge import ZenohBridge
from ..transport.foxglove import FoxgloveView
from .servo import STARTUP_S, timing
from .zenoh import _port, _subscriber, client_cpus, percentiles_us

VIEWER = textwrap.dedent(
    """
    import asyncio, collections, json, os, struct, sys, time, websockets
    port, out, stuck = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "stuck"
    os.sched_setaffinity(0, {int(c) for c in sys.argv[4].split(",")})  # off the servo's CPU
    async def view():
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None,
                                      max_queue=4 if stuck else None) as ws:
            await ws.recv()  # serverInfo
            channels = {}
            while not channels:
                op = json.loads(await ws.recv())
                channels = {c["id"]: c["topic"] for c in op.get("channels", [])}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c, "channelId": c} for c in channels]}))
            print("ready", flush=True)
            if stuck:
                await asyncio.sleep(3600)
            counts, lat, first, last = collections.Counter(), [], None, None
            try:
                async for frame in ws:
                    if isinstance(frame, str):
                        continue
                    now = time.time_ns()
                    sub, log_time = struct.unpack_from("<IQ", frame, 1)
                    topic = channels[sub]
                    counts[topic] += 1
                    if topic.endswith("/ticks"):
                        lat.append(now - log_time)
                    first, last = first or now, now
            except websockets.ConnectionClosed:
                pass
            span = (last - first) / 1e9 if first and last > first else 0.0
            json.dump({"per_s": {t: n / span for t, n in counts.items()} if span else {}, "tick_latency_ns": lat}, open(out, "w"))
    asyncio.run(view())
    """
)

KINDS = ("none", "served", "viewer", "direct", "stuck")

CHURN = textwrap.dedent(
    """
    import asyncio, json, sys, websockets
    async def churn():
        async with websockets.connect(f"ws://127.0.0.1:{sys.argv[1]}", subprotocols=["foxglove.sdk.v1"], max_queue=1) as ws:
            await ws.recv()  # serverInfo
            scene = next(c["id"] for c in json.loads(await ws.recv())["channels"] if c["topic"].endswith("/scene"))
            for i in range(150):  # and never reads again
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": scene}]}))
                await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [i]}))
                await asyncio.sleep(0.01)
            await asyncio.sleep(2.0)
    asyncio.run(churn())
    """
)


def _viewer(port: int, out: Path, cpus: str, stuck: bool) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", VIEWER, str(port), str(out), "stuck" if stuck else "-", cpus], stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()
    return proc


def _block(config: Config, kind: str, seconds: float, tmp: Path) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """One run of ``seconds``: (the servo's period errors ns, the state's latencies ns after the
    first STARTUP_S, what the reading viewer got or None)."""
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = replace(config, zenoh=replace(config.zenoh, listen=(endpoint,)), foxglove=replace(config.foxglove, enabled=True, host="127.0.0.1", port=0))
    errors = []
    server = Server(cfg, sinks=[lambda b: errors.append(b["period_error_ns"].copy())])
    server.attach(ZenohBridge(server, cfg.zenoh))
    cpus = client_cpus(config, roaming=False)
    viewers = []
    if kind != "none":
        view = FoxgloveView(server, cfg.foxglove)
        server.attach(view, interval_s=1.0 / cfg.foxglove.display_hz)
    sub = _subscriber(endpoint, tmp / "state.npz", cpus)
    try:
        server.start(duration_s=seconds)
        if kind in ("viewer", "direct", "stuck"):  # once the view is up (started with the server)
            viewers = [_viewer(view.served.sdk_port if kind == "direct" else view.port, tmp / "viewer.json", cpus, stuck=False)]
            if kind == "stuck":
                viewers.append(_viewer(view.port, tmp / "stuck.json", cpus, stuck=True))
        server.wait(seconds + 30)
        server.stop()
        sub.wait(timeout=60)
        if viewers:
            viewers[0].wait(timeout=60)
    finally:
        for v in viewers:
            v.kill()
    got = np.load(tmp / "state.npz")
    latency = got["latency_ns"][got["ticks"] >= STARTUP_S * config.servo.rate_hz]
    seen = json.loads((tmp / "viewer.json").read_text()) if viewers else None
    return np.concatenate(errors), latency, seen


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def _churn(config: Config, tmp: Path) -> dict:
    """The server's RSS before a churning client, and what it grew by the time the client left."""
    cfg = replace(config, scene=replace(config.scene, path="scenes/dense_mesh.toml"), foxglove=replace(config.foxglove, host="127.0.0.1", port=0))
    server = Server(cfg)
    view = FoxgloveView(server, cfg.foxglove)
    server.attach(view, interval_s=1.0 / cfg.foxglove.display_hz)
    cpus = client_cpus(config, roaming=False)
    server.start(duration_s=30.0)
    stuck = _viewer(view.port, tmp / "stuck.json", cpus, stuck=True)
    try:
        time.sleep(2.0)
        before = _rss_mb()
        subprocess.run([sys.executable, "-c", CHURN, str(view.port)], check=True, timeout=60)
        left = _rss_mb()
    finally:
        stuck.kill()
        server.stop()
    return {"rss_before_mb": before, "grown_by_the_time_it_left_mb": left - before}


def run(config: Config, args) -> dict:
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"
    rounds, seconds = (1, 3.0) if quick else (3, 10.0)
    period = int(round(1e9 / config.servo.rate_hz))
    acc = {kind: {"errors": [], "latency": [], "seen": []} for kind in KINDS}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            for kind in KINDS:
                err, lat, seen = _block(config, kind, seconds, Path(tmp))
                acc[kind]["errors"].append(err)
                acc[kind]["latency"].append(lat)
                acc[kind]["seen"].append(seen)
                time.sleep(0.5)
    result = {}
    for kind, a in acc.items():
        r = {"servo": timing(np.concatenate(a["errors"]), period), "state_latency_us": percentiles_us(np.concatenate(a["latency"]))}
        if kind in ("viewer", "direct", "stuck"):
            seen = a["seen"]
            topics = sorted({t for s in seen for t in s["per_s"]})
            r["viewer_messages_per_s"] = {t: float(np.median([s["per_s"].get(t, 0.0) for s in seen])) for t in topics}
            r["viewer_tick_latency_ms"] = {q: float(np.percentile(np.concatenate([s["tick_latency_ns"] for s in seen]), p)) / 1e6
                                           for q, p in (("p50", 50), ("p99", 99))}  # fmt: skip
        result[kind] = r
    none = result["none"]
    for kind in ("served", "viewer", "direct", "stuck"):
        result[kind]["ratios_to_none"] = {
            "servo_p99": result[kind]["servo"]["period_error_us"]["p99"] / max(none["servo"]["period_error_us"]["p99"], 1e-3),
            "state_latency_p50": result[kind]["state_latency_us"]["p50"] / none["state_latency_us"]["p50"],
            "state_latency_p99": result[kind]["state_latency_us"]["p99"] / none["state_latency_us"]["p99"],
        }
    front, direct = result["viewer"]["viewer_tick_latency_ms"], result["direct"]["viewer_tick_latency_ms"]
    result["viewer"]["tick_latency_through_the_front_vs_direct"] = {q: front[q] / max(direct[q], 1e-6) for q in front}
    result["blocks"] = {"rounds": rounds, "seconds": seconds, "order": list(KINDS)}
    with tempfile.TemporaryDirectory() as tmp:
        result["churn"] = _churn(config, Path(tmp))
    return result
