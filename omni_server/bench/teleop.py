"""``omni-server bench teleop``: a master and a slave in two servers, coupled over zenoh through a
router and a delay relay, with the channel's passivity control on and off.

Each run is two real ``omni-server run`` processes on this machine:
- the master: a simulated hand scripted to stand still while the link comes up, sway 15 mm
  sideways (free motion), then push the slave into its wall and hold it there;
- the slave: a simulated arm with no hand on it (script "limp"), moved only by the coupling, in
  front of a wall at the device's maximum stiffness.

Both links are zenoh client sessions of a router (``omni-server router``); the master's goes
through the delay relay (``bench/relay.py``), which holds each direction for half the round
trip. An observer, a third client of the router, takes every sample both sides send (each
carries its tick's tip, forces and energies, and which of the peer's samples it used), and the
figures come from those:

- tracking: the slave's tip against the master's, aligned for the delay (the lag that fits
  best), RMS over the sway;
- contact: the force the master feels against the slave's environment force, over the hold;
- energy: each port's passivity observer, E_in of the peer as used minus E_out; its lowest;
- oscillation: the RMS of the master's felt force above 5 Hz over the hold, and the frequency
  of the strongest component there;
- peak force sent, either side, against the device's limit;
- the link's latency, master tick to the first slave tick that uses it, beside the floor: a
  plain zenoh publisher and subscriber through the same router.

``Pair`` runs one of these and is what the live tests use too.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ..config import load_config
from ..drivers.scripts import start_point
from ..kinematics import base_pose
from ..recording.reader import read
from ..scene import load_scene_text
from ..transport.teleop import MESSAGE, decode

DELAYS_MS = (0, 10, 50, 100, 200)
#: The relay's jitter, each way: this fraction of its delay, order kept.
JITTER = 0.05
#: The master's start (m, its scene's frame), and when its hand does what (s from its first tick).
START = np.array([0.0, -0.03, -0.02])
SWAY = (1.5, 3.5)
SWAY_M = 0.015
PUSH = (4.0, 4.6)
HOLD = (6.0, 8.0)
SECONDS = 8.5
#: How far past the wall's surface the hand goes (m): ~0.8 N held with the default coupling,
#: under the Omni's continuous force.
PAST_WALL_M = 0.007
WALL_TOML = """
[scene]
name = "teleop_wall"
[[object]]
name = "wall"
type = "box"
position = [0.0, {y!r}, -0.02]
size = [0.08, 0.02, 0.08]
[object.material]
stiffness = {k!r}
damping = {b!r}
"""
FAR_TOML = """
[scene]
name = "teleop_far"
[[object]]
name = "floor"
type = "plane"
position = [0.0, -0.3, 0.0]
"""
WALL_TOP = -0.07  # the slave wall's top (m)
#: The wall's damping (N s/m): none. A sampled wall this stiff gives a light arm with no hand on
#: it more than it took, and no channel could be stable with that behind it: the slave runs its
#: own passivity controller (servo.passivity) on its scene, as the channel runs TDPA.
WALL_DAMPING = 0.0
OSCILLATION_HZ = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def omni_server(*args: str) -> list[str]:
    return [sys.executable, "-m", "omni_server", *args]


def slave_start(config_dir: Path) -> np.ndarray:
    """Where the limp slave starts: the sim's start point above the wall scene."""
    config = load_config(None, [])
    scene = load_scene_text((config_dir / "wall.toml").read_text(), "wall.toml", config_dir)
    return start_point(scene, config.device.arm, base_pose((0.0, 0.0, 0.0), 0.0))


def hand(push_m: float, clutch: tuple[float, float] | None = None, clutch_move_m: float = 0.0) -> np.ndarray:
    """Rows (t, x, y, z, buttons) of the master's hand every 10 ms: still, the sway, the push
    down by ``push_m``, held. ``clutch``: (t0, t1), the white button held meanwhile, the hand
    moving ``clutch_move_m`` in z while it is (and staying there)."""
    t = np.arange(0.0, SECONDS + 1.0, 0.01)
    x = np.where((t >= SWAY[0]) & (t < SWAY[1]), SWAY_M * np.sin(np.pi * (t - SWAY[0])), 0.0)
    y = -np.clip((t - PUSH[0]) / (PUSH[1] - PUSH[0]), 0.0, 1.0) * push_m
    z = np.zeros_like(t)
    buttons = np.zeros_like(t)
    if clutch is not None:
        held = (t >= clutch[0]) & (t < clutch[1])
        buttons[held] = 2
        z = np.clip((t - clutch[0]) / (0.6 * (clutch[1] - clutch[0])), 0.0, 1.0) * clutch_move_m
    return np.column_stack([t, START[0] + x, START[1] + y, START[2] + z, buttons])


@dataclass
class Side:
    """One side's samples, as the observer took them, in tick order; ``t`` s from the master's
    first tick."""

    t: np.ndarray
    seq: np.ndarray
    flags: np.ndarray
    buttons: np.ndarray
    x: np.ndarray
    v: np.ndarray
    offset: np.ndarray
    f_env: np.ndarray
    f_coupling: np.ndarray
    f_sent: np.ndarray
    e_in: np.ndarray
    e_out: np.ndarray
    e_peer: np.ndarray
    peer_seq: np.ndarray
    t_ns: np.ndarray
    summary: dict = field(default_factory=dict)
    #: The server's own recording of every tick (servo/record.py), when the run asked for one.
    records: np.ndarray | None = None

    @classmethod
    def of(cls, payloads: list[bytes], t0_ns: int) -> "Side":
        samples = sorted({s.seq: s for s in map(decode, payloads)}.values(), key=lambda s: s.seq)
        col = lambda name: np.array([getattr(s, name) for s in samples])  # noqa: E731
        t_ns = col("t_ns").astype(np.int64)
        vec = {n: col(n).reshape(-1, 3) for n in ("x", "v", "offset", "f_env", "f_coupling", "f_sent")}
        return cls((t_ns - t0_ns) * 1e-9, col("seq"), col("flags"), col("buttons"), **vec, e_in=col("e_in"), e_out=col("e_out"), e_peer=col("e_peer"),
                   peer_seq=col("peer_seq"), t_ns=t_ns)  # fmt: skip

    def window(self, t0: float, t1: float) -> np.ndarray:
        return (self.t >= t0) & (self.t < t1)


def observer_w(side: Side) -> np.ndarray:
    """The side's passivity observer at each of its samples: the peer's E_in as it used it,
    minus its own E_out (J)."""
    return side.e_peer - side.e_out


def tracking(master: Side, slave: Side, max_lag_s: float) -> tuple[float, float]:
    """(RMS m, lag s): the slave's tip against the master's plus the pair's offset, over the
    sway, at the lag (0 to ``max_lag_s``) that fits best."""
    offset = master.offset[-1]
    w = slave.window(SWAY[0] + 0.2, SWAY[1])
    best = (np.inf, 0.0)
    for lag in np.arange(0.0, max_lag_s + 1e-9, 0.001):
        target = np.column_stack([np.interp(slave.t[w] - lag, master.t, master.x[:, i]) for i in range(3)]) + offset
        rms = float(np.sqrt(np.mean(np.sum((slave.x[w] - target) ** 2, axis=1))))
        best = min(best, (rms, float(lag)))
    return best


def oscillation(t: np.ndarray, f: np.ndarray) -> tuple[float, float]:
    """(RMS N above OSCILLATION_HZ, its strongest frequency Hz) of a force (n, 3), resampled
    at 1 kHz."""
    if len(t) < 64:
        return float("nan"), float("nan")
    grid = np.arange(t[0], t[-1], 1e-3)
    total, peak = np.zeros(len(grid) // 2 + 1), 0.0
    for i in range(3):
        y = np.interp(grid, t, f[:, i])
        spectrum = np.abs(np.fft.rfft(y - y.mean())) ** 2
        total += spectrum
    freqs = np.fft.rfftfreq(len(grid), 1e-3)
    high = freqs > OSCILLATION_HZ
    # Parseval: the band's share of the signal's mean square.
    rms = float(np.sqrt(2.0 * total[high].sum() / len(grid) ** 2))
    peak = float(freqs[high][np.argmax(total[high])]) if high.any() else float("nan")
    return rms, peak


def figures(master: Side, slave: Side, delay_ms: float, max_force: float) -> dict:
    """The bench's figures for one run (the module's list)."""
    rms, lag = tracking(master, slave, delay_ms * 1e-3 + 0.05)
    hm, hs = master.window(*HOLD), slave.window(*HOLD)
    felt, env = master.f_coupling[hm].mean(axis=0), slave.f_env[hs].mean(axis=0)
    osc_rms, osc_hz = oscillation(master.t[master.window(PUSH[1] + 0.9, HOLD[1])], master.f_coupling[master.window(PUSH[1] + 0.9, HOLD[1])])
    w_m, w_s = observer_w(master), observer_w(slave)
    first = np.flatnonzero(np.diff(slave.peer_seq, prepend=-1) > 0)
    used = slave.peer_seq[first]
    k = np.searchsorted(master.seq, used)
    ok = (k < len(master.seq)) & (master.seq[np.clip(k, 0, len(master.seq) - 1)] == used)
    latency = (slave.t_ns[first][ok] - master.t_ns[k[ok]]) * 1e-6
    latency = latency[slave.t[first][ok] > 1.0]  # past the link's start
    peak = max(float(np.linalg.norm(side.f_sent, axis=1).max()) for side in (master, slave))
    return {
        "tracking_rms_mm": round(rms * 1e3, 3), "tracking_lag_ms": round(lag * 1e3, 1),
        "felt_N": round(float(np.linalg.norm(felt)), 3), "environment_N": round(float(np.linalg.norm(env)), 3),
        "force_ratio": round(float(np.linalg.norm(felt) / max(np.linalg.norm(env), 1e-9)), 3),
        "observer_min_mJ": {"master": round(float(w_m.min()) * 1e3, 4), "slave": round(float(w_s.min()) * 1e3, 4)},
        "energy_out_mJ": {"master": round(float(master.e_out[-1]) * 1e3, 2), "slave": round(float(slave.e_out[-1]) * 1e3, 2)},
        "hold_oscillation_rms_N": round(osc_rms, 4), "hold_oscillation_hz": round(osc_hz, 1),
        "peak_force_N": round(peak, 3), "force_limit_N": max_force,
        "latency_ms": {"p50": round(float(np.percentile(latency, 50)), 3), "p99": round(float(np.percentile(latency, 99)), 3)} if len(latency) else None,
        "samples": {"master": len(master.seq), "slave": len(slave.seq)},
        "faults_seen": {"master": master.summary.get("faults_seen"), "slave": slave.summary.get("faults_seen")},
    }  # fmt: skip


def client_of(router: str) -> zenoh.Session:
    """A zenoh session that is a client of ``router`` and nothing else."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Observer:
    """A client of the router that keeps every sample of both sides (raw; decoded after)."""

    def __init__(self, router: str):
        self.session = client_of(router)
        self.payloads: dict[str, list[bytes]] = {"master": [], "slave": []}
        self.subs = [self.session.declare_subscriber(f"omni/{name}/teleop", self._keep(name)) for name in self.payloads]

    def _keep(self, name: str):
        out = self.payloads[name]
        return lambda sample: out.append(sample.payload.to_bytes())

    def clear(self) -> None:
        for v in self.payloads.values():
            v.clear()

    def close(self) -> None:
        self.session.close()


class Pair:
    """A router, an observer, and per run a relay and the two servers (the module's setup)."""

    def __init__(self, workdir: Path):
        self.dir = workdir
        self.router_port = free_port()
        self.router = f"tcp/127.0.0.1:{self.router_port}"
        self._router = subprocess.Popen(omni_server("router", "--listen", self.router), stdout=subprocess.PIPE, text=True)
        self._router.stdout.readline()  # it says where it listens once it does
        self.observer = Observer(self.router)
        config = load_config(None, [])
        self.max_force = config.device.max_force
        (workdir / "wall.toml").write_text(WALL_TOML.format(y=WALL_TOP - 0.01, k=config.device.max_stiffness, b=WALL_DAMPING))
        (workdir / "far.toml").write_text(FAR_TOML)
        self.start_gap = float(slave_start(workdir)[1] - WALL_TOP)
        self.relay_port = free_port()
        self.relay: subprocess.Popen | None = None
        self.done_at: list[float] = []  # the last run's events, as they happened (run)

    def start_relay(self, delay_ms: float) -> None:
        one_way = delay_ms / 2.0
        self.relay = subprocess.Popen([sys.executable, "-m", "omni_server.bench.relay", "--listen", str(self.relay_port), "--to",
                                       f"127.0.0.1:{self.router_port}", "--delay-ms", str(one_way), "--jitter-ms", str(JITTER * one_way)])  # fmt: skip
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.relay_port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("the delay relay did not start")

    def kill_relay(self) -> None:
        if self.relay is not None:
            self.relay.kill()
            self.relay.wait()
            self.relay = None

    def _config(self, role: str, tdpa: bool, connect: str, extra: dict) -> Path:
        peer = "slave" if role == "master" else "master"
        body = {
            "zenoh": {"enabled": False, "device": role},
            # Two servos, a router, a relay and the observer share two CPUs: each servo spins
            # 150 us before its deadline, not 600.
            "servo": {"cpu": 1 if role == "master" else 0, "keep_cpu_busy": False, "spin_us": 150.0, "passivity": role == "slave",
                      **extra.get("servo", {})},
            "scene": {"path": "far.toml" if role == "master" else "wall.toml"},
            "driver": {"sim": {"script": "file", "script_file": "hand.csv"} if role == "master" else {"script": "limp"}},
            "teleop": {"role": role, "peer": peer, "mode": "client", "connect": [connect], "tdpa": tdpa, **extra.get("teleop", {})},
        }
        path = self.dir / f"{role}.toml"
        path.write_text(_toml(body))
        return path

    def run(self, delay_ms: float, tdpa: bool, *, rows: np.ndarray | None = None, seconds: float = SECONDS, events=(),
            record: bool = False, **extra) -> tuple[Side, Side]:  # fmt: skip
        """One run: the slave starts first, the master once the slave's samples come; ``events``
        (t s of the master, callable) run as the master's clock passes them, and ``done_at``
        keeps when each had run (t s of the master: later than asked on a loaded machine).
        Returns (master, slave), each with its server's summary, and with ``record`` its
        recording's ticks (what the observer cannot see while the link is down)."""
        rows = hand(self.start_gap + PAST_WALL_M) if rows is None else rows
        np.savetxt(self.dir / "hand.csv", rows, delimiter=",", header="t,x,y,z,buttons", comments="")
        self.start_relay(delay_ms)
        self.observer.clear()
        slave_cfg, master_cfg = self._config("slave", tdpa, self.router, extra), self._config("master", tdpa, f"tcp/127.0.0.1:{self.relay_port}", extra)
        rec = lambda role: ["--record", str(self.dir / f"{role}.mcap")] if record else []  # noqa: E731
        procs = {"slave": subprocess.Popen(omni_server("--config", str(slave_cfg), "run", "--duration", str(seconds + 30.0), *rec("slave")),
                                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)}  # fmt: skip
        try:
            _wait(lambda: self.observer.payloads["slave"], 120.0, "the slave's samples")
            procs["master"] = subprocess.Popen(omni_server("--config", str(master_cfg), "run", "--duration", str(seconds), *rec("master")),
                                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
            _wait(lambda: self.observer.payloads["master"], 120.0, "the master's samples")
            t0 = time.monotonic_ns() - (decode(self.observer.payloads["master"][0]).seq * 1_000_000)
            self.done_at.clear()
            for at, action in sorted(events, key=lambda e: e[0]):
                time.sleep(max(0.0, at - (time.monotonic_ns() - t0) * 1e-9))
                action()
                self.done_at.append((time.monotonic_ns() - t0) * 1e-9)
            out_m, _ = procs["master"].communicate(timeout=seconds + 120.0)
            procs["slave"].send_signal(signal.SIGINT)
            out_s, _ = procs["slave"].communicate(timeout=60.0)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            self.kill_relay()
        time.sleep(0.2)  # the last samples in flight
        t0_ns = decode(self.observer.payloads["master"][0]).t_ns - decode(self.observer.payloads["master"][0]).seq * 1_000_000
        master, slave = Side.of(self.observer.payloads["master"], t0_ns), Side.of(self.observer.payloads["slave"], t0_ns)
        master.summary, slave.summary = _summary(out_m), _summary(out_s)
        if record:
            master.records, slave.records = (read(self.dir / f"{role}.mcap")[0] for role in ("master", "slave"))
        return master, slave

    def close(self) -> None:
        self.kill_relay()
        self.observer.close()
        self._router.send_signal(signal.SIGINT)
        try:
            self._router.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._router.kill()


@contextmanager
def pair():
    with tempfile.TemporaryDirectory(prefix="omni-teleop-") as d:
        p = Pair(Path(d))
        try:
            yield p
        finally:
            p.close()


def _wait(ready, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        if time.monotonic() > deadline:
            raise RuntimeError(f"no sign of {what} in {timeout_s:g} s")
        time.sleep(0.02)


def _summary(out: str) -> dict:
    """A server's run summary, and what else it said (its status lines aside)."""
    m = re.search(r"^loop stats: (.*)$", out or "", re.M)
    said = [line for line in (out or "").splitlines() if not line.startswith(("rate ", "loop stats: "))]
    return (json.loads(m.group(1)) if m else {}) | {"said": said[-40:]}


def _toml(table: dict, prefix: str = "") -> str:
    """A nested dict of plain values as TOML tables."""
    plain = {k: v for k, v in table.items() if not isinstance(v, dict)}
    out = [f"[{prefix}]"] if prefix and plain else []
    out += [f"{k} = {json.dumps(v)}" for k, v in plain.items()]
    for k, v in table.items():
        if isinstance(v, dict):
            out.append(_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out) + "\n"


def floor_latency(router: str, seconds: float = 3.0) -> dict:
    """One-way latency (ms) of a plain zenoh publisher to a subscriber through ``router``, a
    sample of the teleoperation message's size every 1 ms, with the link's publisher options."""
    sessions = [client_of(router), client_of(router)]
    got: list[float] = []
    sub = sessions[1].declare_subscriber("bench/teleop/floor", lambda s: got.append((time.monotonic_ns() - int.from_bytes(s.payload.to_bytes()[:8], "little")) * 1e-6))
    pub = sessions[0].declare_publisher("bench/teleop/floor", congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    time.sleep(0.5)
    pad = bytes(MESSAGE.size - 8)
    next_t = time.monotonic()
    end = next_t + seconds
    while next_t < end:
        pub.put(time.monotonic_ns().to_bytes(8, "little") + pad)
        next_t += 1e-3
        time.sleep(max(0.0, next_t - time.monotonic()))
    time.sleep(0.2)
    sub.undeclare()
    for s in sessions:
        s.close()
    lat = np.array(got[100:])
    return {"p50": round(float(np.percentile(lat, 50)), 3), "p99": round(float(np.percentile(lat, 99)), 3), "samples": len(lat)}


def plot(runs: dict, path: Path, delay_ms: float) -> None:
    """Tip paths, forces of both sides and each port's energy, TDPA on and off, at one delay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for col, tdpa in enumerate((True, False)):
        master, slave = runs[tdpa]
        ax = axes[0, col]
        ax.plot(master.t, (master.x[:, 1] + master.offset[-1, 1]) * 1e3, label="master tip + offset")
        ax.plot(slave.t, slave.x[:, 1] * 1e3, label="slave tip")
        ax.axhline(WALL_TOP * 1e3, color="grey", lw=0.8, ls="--", label="wall")
        ax.set_ylabel("height (mm)")
        ax.set_title(f"{delay_ms:g} ms round trip, TDPA {'on' if tdpa else 'off'}")
        ax.legend(fontsize=7, loc="lower left")
        ax = axes[1, col]
        ax.plot(master.t, master.f_coupling[:, 1], label="master: felt (y)")
        ax.plot(slave.t, slave.f_env[:, 1], label="slave: wall's force (y)")
        ax.set_ylabel("force (N)")
        ax.legend(fontsize=7, loc="upper left")
        ax = axes[2, col]
        ax.plot(master.t, observer_w(master) * 1e3, label="master port")
        ax.plot(slave.t, observer_w(slave) * 1e3, label="slave port")
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set_ylabel("observer W (mJ)")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(config, args) -> dict:
    out: dict = {"setup": {"delays_ms": list(DELAYS_MS), "relay_jitter": f"{JITTER:.0%} of each way, order kept",
                           "coupling": "position-position, 150 N/m, 0.5 N s/m", "wall_N_per_m": config.device.max_stiffness}}  # fmt: skip
    plot_at, kept = 50, {}
    with pair() as p:
        out["floor_latency_ms"] = floor_latency(p.router)
        cells = []
        for delay in DELAYS_MS:
            for tdpa in (True, False):
                master, slave = p.run(delay, tdpa)
                cells.append({"delay_ms": delay, "tdpa": tdpa, **figures(master, slave, delay, p.max_force)})
                print(json.dumps(cells[-1]), file=sys.stderr, flush=True)
                if delay == plot_at:
                    kept[tdpa] = (master, slave)
        out["runs"] = cells
    image = Path(os.environ.get("OMNI_BENCH_PLOT", Path(__file__).resolve().parents[2] / "docs/images/teleop.png"))
    plot(kept, image, plot_at)
    out["plot"] = str(image)
    return out
