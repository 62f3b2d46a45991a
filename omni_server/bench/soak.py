"""``omni-server bench soak [--seconds S]``: the live server's resident memory over time.

Runs the default job (the sim, the default scene, the demo operator) in this process with the
statistics, the live Foxglove view and, optionally, zenoh and a recorder (``--set
zenoh.enabled=...``, ``--record``), with the clients a server meets in use, each in a process of
its own: a Foxglove viewer that reads every channel, a zenoh subscriber to every topic (``echo``),
and every 10 s a junk client that opens a session, sends malformed and oversize commands and
leaves. It samples VmRSS once a second and reports the growth after a 60 s warm-up (the allocator
settles): the total, and the slope of a least-squares line in MB per minute. Target: under 5 MB
over 10 minutes.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

WARM_UP_S = 60.0
JUNK_EVERY_S = 10.0

#: One junk client: a fresh session, every command with a malformed, an oversize and an empty
#: payload, a few info queries, then gone.
JUNK = textwrap.dedent(
    """
    import sys, zenoh
    from omni_server.config import ZenohConfig
    from omni_server.transport.session import keys, session_config
    zc = ZenohConfig(connect=(sys.argv[1],), listen=())
    k = keys(zc)
    payloads = [b"", b"\\x00" * 7, b"{" * 5000, b" " * 1_000_000, b'{"version": 2, "max_force": "x"}', bytes(range(256)) * 200]
    with zenoh.open(session_config(zc, listen=False)) as session:
        for name in ("cmd/force", "cmd/params", "cmd/scene"):
            for p in payloads:
                for reply in session.get(k[name], payload=p, timeout=2.0):
                    pass
        for _ in range(3):
            for reply in session.get(k["info"], timeout=2.0):
                pass
    """
)


def rss_mb() -> float:
    """This process's resident set size (MB), from /proc."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def _clients(config, view_port: int | None, tmp: Path) -> list[subprocess.Popen]:
    """The reading viewer and the zenoh subscriber, started and ready."""
    from .view import _viewer
    from .zenoh import client_cpus

    procs = []
    if view_port is not None:
        procs.append(_viewer(view_port, tmp / "viewer.json", client_cpus(config, roaming=False), stuck=False))
    if config.zenoh.enabled:
        echo = [sys.executable, "-m", "omni_server", "echo", "--connect", config.zenoh.listen[0], "--set", f"zenoh.prefix={config.zenoh.prefix}"]
        procs.append(subprocess.Popen(echo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    return procs


def run(config, args) -> dict:
    from ..recording.writer import Recorder
    from ..server import Server
    from ..transport.bridge import open_bridge
    from ..transport.foxglove import FoxgloveView
    from .zenoh import _port

    seconds = float(getattr(args, "seconds", None) or 120.0)
    endpoint = f"tcp/127.0.0.1:{_port()}"
    config = replace(config, zenoh=replace(config.zenoh, listen=(endpoint,)), control=replace(config.control, allow_remote=True),
                     foxglove=replace(config.foxglove, enabled=True, host="127.0.0.1", port=0))  # fmt: skip
    server = Server(config)
    if config.zenoh.enabled:
        server.attach(open_bridge(server, config.zenoh))
    view = FoxgloveView(server, config.foxglove)
    server.attach(view, interval_s=1.0 / config.foxglove.display_hz)
    junk_runs, clients = 0, []
    with tempfile.TemporaryDirectory() as tmp:
        if getattr(args, "record", False):
            server.add_service(Recorder(server, Path(tmp) / "soak.mcap"))
        server.start(duration_s=WARM_UP_S + seconds + 5.0)
        try:
            clients = _clients(config, view.port, Path(tmp))
            t0, samples, next_junk, junk = time.monotonic(), [], 0.0, None
            while time.monotonic() - t0 < WARM_UP_S + seconds:
                time.sleep(1.0)
                server.stats.take_window()  # as the status line does
                samples.append((time.monotonic() - t0, rss_mb()))
                if config.zenoh.enabled and time.monotonic() - t0 >= next_junk and (junk is None or junk.poll() is not None):
                    junk = subprocess.Popen([sys.executable, "-c", JUNK, endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    junk_runs, next_junk = junk_runs + 1, next_junk + JUNK_EVERY_S
            if junk is not None:
                junk.wait(timeout=30)
        finally:
            summary = server.stop()
            for c in clients:
                c.kill()
                c.wait()
    t, mb = np.array(samples).T
    after = t >= WARM_UP_S
    slope = float(np.polyfit(t[after], mb[after], 1)[0]) * 60.0 if after.sum() > 2 else 0.0
    return {
        "seconds_after_warm_up": seconds,
        "zenoh": config.zenoh.enabled,
        "recording": bool(getattr(args, "record", False)),
        "clients": {"foxglove_viewer": True, "zenoh_subscriber": config.zenoh.enabled, "junk_clients": junk_runs},
        "rss_mb_at_warm_up": float(mb[after][0]),
        "rss_mb_at_end": float(mb[-1]),
        "growth_mb": float(mb[after][-1] - mb[after][0]),
        "slope_mb_per_min": slope,
        "rss_mb_every_60_s": [round(float(m), 1) for s, m in zip(t, mb) if int(s) % 60 == 0],
        "ticks": summary["ticks"],
        "target": "growth under 5 MB over 10 minutes",
    }
