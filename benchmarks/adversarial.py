"""The outside trial of issue 22: every case the issue lists, tried on the real server from outside.

    .venv/bin/python benchmarks/adversarial.py                  # every case, about 13 min here
    .venv/bin/python benchmarks/adversarial.py --quick          # shorter runs, fewer repeats
    .venv/bin/python benchmarks/adversarial.py --only reload,sigint-loads [--keep]
    .venv/bin/python benchmarks/adversarial.py --list

The server is the CLI (``omni-server run ...``) in a process of its own, each on a free loopback
port; clients are the CLI's own commands, zenoh sessions in this script, raw TCP and WebSocket
sockets on 127.0.0.1, and the project's Foxglove viewer (tests/foxglove_viewer.py) in another
process. Nothing is sent anywhere else. Every process a case starts is ended when the case ends.

It prints one table:
- stale ticks: ticks with a zeroing flag (``faults.ZEROING``: geometry_stale, overrun, ...) once
  the press has reached 0.5 N, shutdown ticks left out; from the run's recording (``--record``),
  or, for a run without one, from every state a zenoh subscriber here received;
- tracebacks: processes of the CLI that wrote 'Traceback' on stderr or exited 1;
- unanswered: queries that got no reply within their timeout;
- other figure: what the case measures (RSS, descriptors, exit codes, seconds);
- verdict: ok, or FAIL with the reasons.

Exit status 0 when every case is ok, 1 otherwise. ``--keep`` keeps each case's folder (its
servers' stdout and stderr, recordings, generated files) and prints where.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import json
import os
import pickle
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # the tests' helpers

import numpy as np  # noqa: E402

from omni_server import faults  # noqa: E402
from omni_server.config import clipped  # noqa: E402
from omni_server.client import Client  # noqa: E402
from omni_server.recording.reader import read  # noqa: E402
from omni_server.transport import wire  # noqa: E402
from tests.conftest import cli_command, descendants  # noqa: E402
from tests.test_hardening import rss_mb  # noqa: E402
from tests.test_zenoh import endpoint, free_port  # noqa: E402

#: The first tick may take minutes when the numba cache is cold (a kernel changed).
START_S = 600.0
#: The press has reached the surface: ticks from here on count; its force is held from SETTLE_S later.
PRESSING_N = 0.5
SETTLE_S = 1.0
#: Exit codes the README documents (0, 2-10; 130 and 128 + N after signals).
DOCUMENTED = {0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 130}
VIEWER = ROOT / "tests" / "foxglove_viewer.py"
DEFAULT_SCENE = (ROOT / "scenes" / "default.toml").read_text()
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
VERBOSE = False
T0 = time.monotonic()


def log(text: str) -> None:
    if VERBOSE:
        print(f"  {time.monotonic() - T0:7.1f} s  {text}", file=sys.stderr, flush=True)


class CaseAbort(Exception):
    """A case cannot go on (its server did not start); the reason is already in its problems."""


def nonempty(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


#: A line of stderr that is not the project's: a C++ library's note, a Python warning (its
#: ``file.py:N: SomeWarning:`` line and the source line under it), a traceback's.
STRAY = re.compile(r"^(\s|eigen:|Traceback|\S+\.py:\d+: \w*Warning)")


def stray_lines(text: str) -> list[str]:
    return [line for line in nonempty(text) if STRAY.match(line)]


def parsed(text: str) -> dict:
    """The JSON object a command printed, or {}."""
    try:
        got = json.loads(text)
    except ValueError:
        return {}
    return got if isinstance(got, dict) else {}


def cmdline(pid: int) -> str:
    """A live process's command line ('' once it has gone, or for a zombie)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def tree_rss_mb(pid: int) -> float:
    """The largest RSS among the processes below ``pid`` (MB), 0 if none."""
    sizes = []
    for kid in descendants(pid):
        try:
            sizes.append(rss_mb(kid))
        except (OSError, StopIteration):
            pass
    return max(sizes, default=0.0)


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


class Sampler:
    """``fn()`` every ``period`` s on a thread, keeping the largest value (errors skipped)."""

    def __init__(self, fn, period: float = 0.05):
        self.fn, self.period, self.peak = fn, period, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.peak = max(self.peak, float(self.fn()))
            except Exception:
                pass
            self._stop.wait(self.period)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak


# --- processes ------------------------------------------------------------------------------------


class Proc:
    """A process with its stdout and stderr in files of the case's folder."""

    def __init__(self, trial: "Trial", argv: list[str], name: str, counted: bool = True):
        self.trial, self.name, self.counted = trial, name, counted
        self.out_path, self.err_path = trial.tmp / f"{name}.out", trial.tmp / f"{name}.err"
        log(f"{trial.name}/{name}: {' '.join(map(str, argv))[:150]}")
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.popen = subprocess.Popen([str(a) for a in argv], stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=ENV)
        self.pid = self.popen.pid
        self.started = time.monotonic()
        self.seconds: float | None = None
        self.maxrss_mb: float | None = None  # of the process and every child it waited for
        self.hung = False
        trial.procs.append(self)  # ended by trial.close, whatever happens next

    @property
    def rc(self) -> int | None:
        return self.popen.returncode

    def out(self) -> str:
        return self.out_path.read_text(errors="replace")

    def err(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int | None:
        """The exit code, or None if still running after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while self.rc is None:
            try:
                pid, status, usage = os.wait4(self.pid, os.WNOHANG)
            except ChildProcessError:
                break
            if pid:
                self.popen.returncode = os.waitstatus_to_exitcode(status)
                self.maxrss_mb = usage.ru_maxrss / 1024
                self.seconds = time.monotonic() - self.started
                log(f"{self.trial.name}/{self.name}: exit {self.rc} after {self.seconds:.1f} s")
                break
            if time.monotonic() > deadline:
                return None
            time.sleep(0.02)
        return self.rc

    def finish(self, timeout: float) -> int | None:
        """Wait ``timeout`` s for it to end by itself; past that it hung, and is killed."""
        if self.wait(timeout) is None:
            self.hung = True
            self.kill()
        return self.rc

    def interrupt(self, timeout: float = 60.0) -> int | None:
        """SIGINT, as Ctrl-C; killed if it has not ended ``timeout`` s later."""
        if self.rc is None:
            self.popen.send_signal(signal.SIGINT)
        return self.finish(timeout)

    def kill(self) -> None:
        if self.rc is None:
            below = descendants(self.pid)
            self.popen.kill()
            self.wait(10.0)
            for pid in below:  # a keeper or a scene loader it left
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass

    def wait_line(self, pattern: str, timeout: float) -> re.Match | None:
        """The first match of ``pattern`` in its stdout (multiline), or None once it has ended or
        ``timeout`` s have passed."""
        deadline = time.monotonic() + timeout
        while True:
            m = re.search(pattern, self.out(), re.MULTILINE)
            if m or self.rc is not None or self.wait(0) is not None or time.monotonic() > deadline:
                return m
            time.sleep(0.05)

    def traceback(self) -> bool:
        return "Traceback" in self.err() or self.rc == 1

    def one_line(self) -> bool:
        return len(nonempty(self.err())) <= 1

    def loop_stats(self) -> dict:
        m = re.search(r"^loop stats: (\{.*\})$", self.out(), re.MULTILINE)
        return json.loads(m.group(1)) if m else {}


class Served(Proc):
    """``omni-server run`` with the case's options, started: its first tick has come."""

    def __init__(self, trial, args, name, endpoint_, record, foxglove):
        super().__init__(trial, cli_command("run", *args), name)
        self.endpoint, self.record, self.view_port = endpoint_, record, None
        self._client: Client | None = None
        if not self.wait_line(r"^first tick", START_S):
            log(f"{trial.name}/{name}: no first tick")
            trial.fail(f"{name} did not start: " + clipped((nonempty(self.err()) or [f"exit {self.rc}"])[-1]))
            raise CaseAbort
        log(f"{trial.name}/{name}: first tick")
        if foxglove:
            self.view_port = int(re.search(r"foxglove view on ws://127\.0\.0\.1:(\d+)", self.out()).group(1))

    def client(self) -> Client:
        if self._client is None:
            self._client = Client(self.endpoint)
        return self._client

    def close_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def stop(self, timeout: float = 60.0) -> int | None:
        """SIGINT; the run must end 0 within ``timeout`` s."""
        self.close_client()
        rc = self.interrupt(timeout)
        if self.hung:
            self.trial.fail(f"{self.name} did not stop within {timeout:g} s of SIGINT")
        elif rc != 0:
            self.trial.fail(f"{self.name} exited {rc}")
        return rc


class Trial:
    """One case: its folder, its processes (all ended by ``close``), and its row of the table."""

    def __init__(self, name: str, tmp: Path, quick: bool):
        self.name, self.tmp, self.quick = name, tmp, quick
        self.procs: list[Proc] = []
        self.helpers: list[subprocess.Popen] = []
        self.done = ""
        self.stale: int | None = None
        self.unanswered: int | None = None
        self.traceback_count = 0
        self.figures: list[str] = []
        self.problems: list[str] = []
        self._names = collections.Counter()
        self._lock = threading.Lock()

    # -- the row --
    def fail(self, why: str) -> None:
        with self._lock:
            self.problems.append(why)

    def check(self, ok: bool, why: str) -> bool:
        if not ok:
            self.fail(why)
        return ok

    def figure(self, text: str) -> None:
        self.figures.append(text)

    def tracebacks(self) -> int:
        return sum(p.traceback() for p in self.procs if p.counted)

    # -- processes --
    def _name(self, base: str) -> str:
        with self._lock:
            self._names[base] += 1
            return base if self._names[base] == 1 else f"{base}{self._names[base]}"

    def cli(self, *args, timeout: float = 180.0, label: str = "", quiet: bool = False) -> Proc:
        """``omni-server ARGS`` to its end; past ``timeout`` s it hung (a problem unless ``quiet``)
        and is killed."""
        p = Proc(self, cli_command(*args), self._name(label or str(args[0])))
        p.finish(timeout)
        if p.hung and not quiet:
            self.fail(f"{label or args[0]}: still running after {timeout:g} s")
        return p

    def helper(self, *argv) -> Proc:
        """``python ARGV``: a helper of this script in another process (its tracebacks are not the server's)."""
        return Proc(self, [sys.executable, *argv], self._name("helper"), counted=False)

    def busy(self) -> None:
        self.helpers.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))

    def server(self, *args, press: bool = True, record: bool = True, zenoh: bool = True, remote: bool = False,
               scene_dir: Path | None = None, foxglove: bool = False, duration: float = 1800.0) -> Served:  # fmt: skip
        """A server: the press script (pushing into the box with 1 N) unless ``press`` is False,
        recording to the case's folder, on a free port; remote commands allowed if ``remote``."""
        name = self._name("server")
        opts = ["--duration", duration, *args]
        if press:
            opts += ["--script", "press"]
        path = self.tmp / f"{name}.mcap" if record else None
        if path:
            opts += ["--record", path]
        ep = endpoint(free_port()) if zenoh else None
        opts += ["--set", f'zenoh.listen=["{ep}"]'] if zenoh else ["--set", "zenoh.enabled=false"]
        if remote:
            opts += ["--set", "control.allow_remote=true"]
        if scene_dir is not None:
            opts += ["--set", f"control.scene_dir={json.dumps(str(scene_dir))}"]
        if foxglove:
            opts += ["--foxglove", "127.0.0.1:0"]
        return Served(self, opts, name, ep, path, foxglove)

    def close(self) -> None:
        for p in self.procs:
            if isinstance(p, Served):
                p.close_client()
            p.kill()
        for h in self.helpers:
            h.kill()
            h.wait()

    # -- queries --
    def ask(self, client: Client, name: str, payload: bytes | None = None, timeout: float = 10.0, counted: bool = True,
            params: str = "") -> tuple[str | None, bytes]:  # fmt: skip
        """A zenoh get on the server's key ``name``: ("ok" | "err" | None, the reply's bytes). A
        get with no reply within ``timeout`` counts as unanswered unless ``counted`` is False."""
        kind, body = None, b""
        for reply in client.session.get(client.key[name] + (f"?{params}" if params else ""), payload=payload, timeout=timeout):
            kind, body = ("ok", bytes(reply.ok.payload)) if reply.ok is not None else ("err", bytes(reply.err.payload))
            break
        if counted:
            with self._lock:
                self.unanswered = (self.unanswered or 0) + (kind is None)
        return kind, body

    # -- ticks --
    def wait_pressing(self, server: Served, timeout: float = 30.0) -> None:
        """Until the press pushes with more than PRESSING_N (over zenoh; without it, 3 s)."""
        if server.endpoint is None:
            time.sleep(3.0)
            return
        with Client(server.endpoint) as c:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                got = c.latest(timeout=1.0)
                if got is not None and np.linalg.norm(got[0]["force"]) > PRESSING_N:
                    log(f"{self.name}/{server.name}: pressing")
                    return
                time.sleep(0.1)
        self.fail(f"never pressed with more than {PRESSING_N} N")

    def pressing(self, records: np.ndarray, source: str) -> dict:
        """The ticks since the press reached PRESSING_N, shutdown left out: the zeroed ones are this
        case's stale ticks; returns the least force once settled, the objects touched, the gaps."""
        force = np.linalg.norm(records["force"], axis=1)
        on = np.flatnonzero(force > PRESSING_N)
        if not len(on):
            self.fail(f"no tick pressed with more than {PRESSING_N} N ({source})")
            return {}
        t_ns, flags = records["t_ns"], records["flags"]
        keep = (t_ns >= t_ns[on[0]]) & (flags & faults.SHUTDOWN == 0)
        zeroed = flags[keep & (flags & faults.ZEROING != 0)]
        self.stale = (self.stale or 0) + len(zeroed)
        why = collections.Counter(name for f in zeroed for name in faults.describe(int(f) & faults.ZEROING))
        if why:
            self.figure("zeroed: " + ", ".join(f"{name} x{n}" for name, n in why.items()))
        settled = keep & (t_ns >= t_ns[on[0]] + SETTLE_S * 1e9)  # past the ramp-in
        return {"min_force": float(force[settled].min()) if settled.any() else 0.0,
                "objects": set(records["object"][keep].tolist()), "gaps": int(np.count_nonzero(np.diff(records["tick"]) != 1))}

    def recorded(self, server: Served) -> dict:
        log(f"{self.name}: reading {server.record.name}")
        try:
            records, _, _ = read(server.record)
        except Exception as e:
            self.fail(f"recording unreadable: {clipped(str(e), 60)}")
            return {}
        return self.pressing(records, "recording")


class StateTap:
    """Every state the server publishes from now on, as a zenoh subscriber of this script."""

    def __init__(self, client: Client):
        self.payloads: list[bytes] = []
        self.sub = client.session.declare_subscriber(client.key["state"], lambda s: self.payloads.append(bytes(s.payload)))

    def records(self) -> np.ndarray:
        self.sub.undeclare()
        return np.array([wire.decode_state(p)[0] for p in self.payloads])


# --- what the cases send --------------------------------------------------------------------------


def scene_with_default(name: str, extra: str = "") -> str:
    """The default scene (the floor and the box the press script pushes into) named ``name``, and ``extra``."""
    return DEFAULT_SCENE.replace('name = "default"', f'name = "{name}"') + extra


def mesh_object(name: str, mesh: str, position=(0.045, -0.05, -0.02)) -> str:
    return f'\n[[object]]\nname = "{name}"\ntype = "mesh"\nmesh = "{mesh}"\nposition = {list(position)}\n'


def grid_mesh(nx: int, ny: int, size: float = 0.03):
    """A wavy sheet of 2 nx ny triangles, ``size`` m square, made with trimesh."""
    import trimesh

    xs, zs = np.linspace(-size / 2, size / 2, nx + 1), np.linspace(-size / 2, size / 2, ny + 1)
    x, z = np.meshgrid(xs, zs, indexing="ij")
    y = 0.001 * np.sin(400 * x) * np.cos(400 * z)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces, process=False)


LARGEST = 441  # 2 x 441^2 = 388,962 triangles, with the floor and the box 388,976 (scene.max_triangles = 400,000)


def large_scenes(folder: Path) -> dict[str, Path]:
    """The largest legal scene (388,976 triangles) and a refused one (409,600 in its mesh), in
    ``folder`` (made once)."""
    folder.mkdir(exist_ok=True)
    scenes = {"largest": folder / "largest.toml", "oversize": folder / "oversize.toml"}
    if not scenes["oversize"].exists():
        grid_mesh(LARGEST, LARGEST).export(folder / "largest.stl")
        grid_mesh(640, 320).export(folder / "oversize.stl")
        scenes["largest"].write_text(scene_with_default("largest_legal", mesh_object("sheet", "largest.stl")))
        scenes["oversize"].write_text(scene_with_default("oversize", mesh_object("sheet", "oversize.stl")))
    return scenes


def edited_recording(src: Path, dst: Path, metadata=lambda name, data: data, extra_field: bool = False) -> Path:
    """A copy of the recording ``src``: each metadata record through ``metadata(name, data)``
    (None drops it), and with ``extra_field`` a tick message of one more field, as from a later version."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as o:
        reader = make_reader(f)
        summary = reader.get_summary()
        writer = Writer(o, compression=CompressionType.ZSTD)
        writer.start(profile=reader.get_header().profile, library="adversarial.py")
        schemas, channels, ticks = {}, {}, set()
        for sid, s in summary.schemas.items():
            data = s.data
            if extra_field and s.name == "omni_server/msg/Tick":
                data += b"float64 from_a_later_version  # a field this version does not know\n"
            schemas[sid] = writer.register_schema(s.name, s.encoding, data)
        for cid, c in summary.channels.items():
            channels[cid] = writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata))
            if summary.schemas.get(c.schema_id) and summary.schemas[c.schema_id].name == "omni_server/msg/Tick":
                ticks.add(cid)
        for _, c, m in reader.iter_messages(log_time_order=False):
            data = m.data + bytes(8) if extra_field and c.id in ticks else m.data
            writer.add_message(channels[c.id], m.log_time, data, m.publish_time, m.sequence)
        for m in reader.iter_metadata():
            if (data := metadata(m.name, dict(m.metadata))) is not None:
                writer.add_metadata(m.name, data)
        writer.finish()
    return dst


UPGRADE = (b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
           b"Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n")  # fmt: skip


class RawViewer:
    """A WebSocket client on a plain socket, that reads only what it is told to."""

    def __init__(self, port: int, rcvbuf: int | None = None):
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10.0)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall(UPGRADE)
        head = b""
        while not head.endswith(b"\r\n\r\n"):
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            head += chunk
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(head.split(b"\r\n")[0].decode(errors="replace"))

    def _exactly(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("the server ended the connection")
            data += chunk
        return data

    def frame(self) -> tuple[int, bytes]:
        op, n = self._exactly(2)
        n &= 0x7F
        if n >= 126:
            (n,) = struct.unpack(">H" if n == 126 else ">Q", self._exactly(2 if n == 126 else 8))
        return op & 0x0F, self._exactly(n)

    def channels(self) -> dict[str, int]:
        """topic -> channel id, from the advertisements after serverInfo (read, then no more)."""
        found = {}
        while "/omni0/scene" not in found:
            op, data = self.frame()
            if op == 1 and (msg := json.loads(data)).get("op") == "advertise":
                found |= {c["topic"]: c["id"] for c in msg["channels"]}
        return found

    def send(self, op: dict) -> None:
        """A masked text frame (a zero mask leaves the bytes as they are)."""
        data = json.dumps(op).encode()
        size = bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + struct.pack(">H", len(data))
        self.sock.sendall(b"\x81" + size + bytes(4) + data)

    def close(self) -> None:
        self.sock.close()


def idle_connections(port: int, n: int, send: bytes = b"", every: int = 1, within: float = 90.0) -> tuple[list, int]:
    """``n`` TCP connections to ``port`` that never read (every ``every``-th sends ``send`` first);
    returns them and how many could not be opened."""
    socks, failed, deadline = [], 0, time.monotonic() + within
    for i in range(n):
        if time.monotonic() > deadline:
            failed += n - i
            break
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
            if send and i % every == 0:
                s.sendall(send)
            socks.append(s)
        except OSError:
            failed += 1
    return socks, failed


CONNECTS = """
import json, sys, time
from omni_server.client import Client
t0, last = time.monotonic(), ""
while time.monotonic() - t0 < float(sys.argv[2]):
    try:
        with Client(sys.argv[1]) as c:
            info = c.info(timeout=2.0)
            print(json.dumps({"seconds": time.monotonic() - t0, "scene": info["scene"]["name"]}), flush=True)
            sys.exit(0)
    except Exception as e:
        last = type(e).__name__ + ": " + str(e)
        time.sleep(0.5)
print(json.dumps({"error": last[:200]}), flush=True)
"""


def base_recording(trial: Trial) -> Path:
    """A 1.5 s recording of the press (made once, in the run's shared folder)."""
    path = ASSETS / "base.mcap"
    if not path.exists():
        p = trial.cli("run", "--script", "press", "--duration", "1.5", "--record", path, "--set", "zenoh.enabled=false",
                      timeout=START_S)  # fmt: skip
        if p.rc != 0:
            trial.fail(f"could not make a recording: exit {p.rc}")
            raise CaseAbort
    return path


# --- the cases: defects 1-12 ----------------------------------------------------------------------


def case_reload(t: Trial) -> None:
    s = t.server(remote=True)
    t.wait_pressing(s)
    p = t.cli("load-scene", ROOT / "scenes" / "default.toml", "--connect", s.endpoint)
    t.check(p.rc == 0, f"load-scene exit {p.rc}")
    time.sleep(3.0)
    s.stop()
    f = t.recorded(s)
    t.done = "press; load-scene scenes/default.toml; 3 s more"
    if f:
        names = {-1: "-", 0: "floor", 1: "box"}
        t.figure(f"min force {f['min_force']:.2f} N, contact {'/'.join(names.get(o, str(o)) for o in sorted(f['objects']))}")
        t.check(f["min_force"] > PRESSING_N, f"the force fell to {f['min_force']:.2f} N")
        t.check(f["objects"] == {1}, "the contact left the box")


def case_params(t: Trial) -> None:
    n = 6 if t.quick else 18
    s = t.server(remote=True)
    t.wait_pressing(s)
    junk = b" " * (1 << 20) + b'{"version":2}'
    kinds, slowest = collections.Counter(), 0.0
    for _ in range(n):
        t0 = time.monotonic()
        kind, _ = t.ask(s.client(), "cmd/params", junk, timeout=10.0)
        kinds[kind] += 1
        slowest = max(slowest, time.monotonic() - t0)
    time.sleep(1.0)
    s.stop()
    t.recorded(s)
    t.done = f"press; {n} x cmd/params: 1 MB of spaces, then {{\"version\":2}}"
    t.figure(f"replies {dict(kinds)}, slowest {slowest:.2f} s")


def large_scene(t: Trial, record: bool) -> None:
    scenes = large_scenes(ASSETS / "large")
    s = t.server(remote=True, record=record, scene_dir=ASSETS / "large")
    tap = None if record else StateTap(s.client())
    t.wait_pressing(s)
    p = t.cli("load-scene", scenes["largest"], "--connect", s.endpoint, timeout=120)
    loaded = p.rc == 0 and parsed(p.out()).get("scene", {}).get("triangles")
    t.check(bool(loaded), f"load-scene exit {p.rc}: {clipped(p.err(), 60)}")
    time.sleep(4.0)  # pressing with it active
    active = s.client().info(timeout=5.0)["scene"]["name"]
    t.check(active == "largest_legal", f"scene {active!r} active, not the loaded one")
    records = tap.records() if tap else None
    s.stop()
    f = t.recorded(s) if record else t.pressing(records, "zenoh states")
    stats = s.loop_stats()
    t.done = f"press; load-scene of {loaded or '?'} triangles (a 388,962-triangle mesh), 4 s active"
    t.done += ", --record" if record else ""
    t.figure(f"load {p.seconds or 0:.1f} s, missed deadlines {stats.get('missed_deadlines', '?')}"
             + (f", {f['gaps']} gaps in the states seen" if f and not record else ""))  # fmt: skip


def case_large_scene(t: Trial) -> None:
    large_scene(t, record=False)


def case_large_scene_record(t: Trial) -> None:
    large_scene(t, record=True)


def case_oversize_scene(t: Trial) -> None:
    scenes = large_scenes(ASSETS / "large")
    s = t.server(remote=True, scene_dir=ASSETS / "large")
    t.wait_pressing(s)
    p = t.cli("load-scene", scenes["oversize"], "--connect", s.endpoint, timeout=120)
    t.check(p.rc == 6, f"load-scene exit {p.rc} (a refusal is 6)")
    t.check(p.one_line(), "more than one line")
    active = s.client().info(timeout=5.0)["scene"]["name"]
    t.check(active == "default", f"scene {active!r} active after the refusal")
    time.sleep(2.0)
    s.stop()
    t.recorded(s)
    t.done = "press; load-scene of 409,614 triangles (limit 400,000)"
    t.figure(f"refused in {p.seconds or 0:.1f} s: {clipped(p.err(), 70)}")


def case_busy(t: Trial) -> None:
    s = t.server()
    t.wait_pressing(s)
    t.busy()
    t.busy()
    time.sleep(4.0 if t.quick else 8.0)
    s.stop()
    t.recorded(s)
    stats = s.loop_stats()
    t.done = "press; two `while True: pass` processes beside it"
    t.figure(f"missed deadlines {stats.get('missed_deadlines', '?')} of {stats.get('ticks', '?')}")


def case_foxglove_churn(t: Trial) -> None:
    n = 50 if t.quick else 150
    rock = ROOT / "scenes" / "dense_mesh.toml"
    s = t.server("--scene", rock, "--script", "idle", press=False, record=False, zenoh=False, foxglove=True)
    time.sleep(2.0)
    before = rss_mb(s.pid)
    churner = RawViewer(s.view_port, rcvbuf=4096)  # never reads past the advertisements
    scene = churner.channels()["/omni0/scene"]
    cycles, closed = 0, ""
    try:
        for i in range(n):
            churner.send({"op": "subscribe", "subscriptions": [{"id": i, "channelId": scene}]})
            churner.send({"op": "unsubscribe", "subscriptionIds": [i]})
            cycles += 1
            time.sleep(0.01)
    except OSError:
        closed = ", then the server closed it"
    time.sleep(2.0)
    after = rss_mb(s.pid)
    churner.close()
    time.sleep(3.0)
    left = rss_mb(s.pid)
    s.stop()
    t.done = f"view of the 81,920-triangle rock; {n} subscribe/unsubscribe of /omni0/scene by a viewer that never reads"
    t.figure(f"RSS {before:.0f} -> {after:.0f} -> {left:.0f} MB after it left ({cycles} cycles{closed})")
    t.check(after - before < 30 and left - before < 30, f"grew {max(after, left) - before:.0f} MB")


VIEW_S = 3.0  # how long the new viewer watches


def case_foxglove_idle(t: Trial) -> None:
    n = 1000 if t.quick else 3000
    s = t.server("--script", "idle", press=False, record=False, zenoh=False, foxglove=True)
    time.sleep(1.0)
    base = fds(s.pid)
    peak = Sampler(lambda: fds(s.pid), 0.2)
    socks, failed = idle_connections(s.view_port, n, UPGRADE, every=2)  # half of them in a handshake never read
    time.sleep(7.0)  # past the view's handshake timeout (5 s) and its sweeps
    held = fds(s.pid)
    out = t.tmp / "viewer.pkl"
    viewer = t.helper(VIEWER, s.view_port, VIEW_S, out)
    viewer.finish(60.0)
    stamps = [m[1] for m in pickle.loads(out.read_bytes())["messages"]] if viewer.rc == 0 and out.exists() else []
    served = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0  # how long it got data, of VIEW_S
    peaked = peak.stop()
    for sock in socks:
        sock.close()
    s.stop()
    t.done = f"view; {n} idle connections (half raw TCP, half an unread WebSocket handshake), then a new viewer"
    t.figure(f"{len(socks)} opened ({failed} not), server fds {base} -> {held} 7 s later (peak {peaked:.0f}); "
             f"the new viewer got {len(stamps)} messages over {served:.1f} s of {VIEW_S:g}")
    t.check(held - base <= 64, f"held {held - base} descriptors more, 7 s after")
    said = re.findall(r"closed a connection: ([^(]+)", s.err())  # the view's reasons
    t.check(served > VIEW_S - 1, f"the new viewer was served {served:.1f} s of {VIEW_S:g}"
            + (f" (the view: {said[-1].strip()})" if said else f" (exit {viewer.rc})"))


class Ask(threading.Thread):
    """A get in a thread of its own: ``kind`` ("ok", "err" or None) once it has ended."""

    def __init__(self, trial: Trial, client: Client, name: str, payload: bytes, timeout: float, **kw):
        super().__init__(daemon=True)
        self.args_ = (client, name, payload, timeout)
        self.trial, self.kw, self.kind, self.body, self.ended = trial, kw, None, b"", False
        self.start()

    def run(self):
        self.kind, self.body = self.trial.ask(*self.args_, counted=False, **self.kw)
        self.ended = True


def case_sigint_loads(t: Trial) -> None:
    # A load whose client gives up after 1 s, queued behind the 81,920-triangle rock: it must not be carried out.
    s = t.server(remote=True, scene_dir=ROOT / "scenes")
    c = s.client()
    t.wait_pressing(s)
    first = Ask(t, c, "cmd/scene", (ROOT / "scenes" / "dense_mesh.toml").read_bytes(), 60.0)
    time.sleep(0.5)
    t.ask(c, "cmd/scene", scene_with_default("late").encode(), timeout=1.0, counted=False, params="timeout=1")
    first.join(95.0)
    time.sleep(2.0)
    s.stop()
    try:
        loaded = [m["name"] for k, m in sorted(read(s.record)[2].items()) if k.startswith("scene.")]  # every scene swapped in
    except Exception as e:
        loaded = [f"(unreadable: {clipped(str(e), 40)})"]
    # Eight loads of the largest scene queued, then SIGINT.
    big = large_scenes(ASSETS / "large")["largest"].read_bytes()
    s = t.server(remote=True, record=False, scene_dir=ASSETS / "large")
    loads = [Ask(t, s.client(), "cmd/scene", big, 120.0) for _ in range(8)]
    time.sleep(1.5)
    below = descendants(s.pid)
    t0 = time.monotonic()
    rc = s.interrupt(60.0)
    exit_s = time.monotonic() - t0
    for load in loads:
        load.join(5.0)
    left = [pid for pid in below if "omni" in cmdline(pid)] if rc is not None else []  # a loader it started, still running
    gone_at = time.monotonic() + 30.0
    while left and time.monotonic() < gone_at and any(cmdline(pid) for pid in left):
        time.sleep(0.2)
    ran_on = time.monotonic() - t0 - exit_s
    s.close_client()
    t.unanswered = sum(load.kind is None for load in loads + [first])
    t.done = "press; a load whose client gives up after 1 s, behind the rock's; 8 largest-scene loads queued, then SIGINT"
    t.figure(f"the rock's load {first.kind}, scenes swapped in: {', '.join(loaded) or 'none'}; exit {rc} {exit_s:.1f} s after "
             f"SIGINT; the 8 got {dict(collections.Counter(load.kind for load in loads))}"
             + (f"; {len(left)} scene loader(s) ran on {ran_on:.0f} s after it had exited" if left else ""))  # fmt: skip
    t.check("late" not in loaded, "the load whose client had timed out was carried out")
    t.check(exit_s < 10.0, f"exited {exit_s:.0f} s after SIGINT")
    t.check(rc == 0, f"exit {rc}")
    t.check(not left, f"a scene loader ran on {ran_on:.0f} s after the server had exited")
    for pid in left:
        os.kill(pid, signal.SIGKILL)


def case_glb_sparse(t: Trial) -> None:
    folder = t.tmp / "glb"
    folder.mkdir()
    gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
            "buffers": [{"uri": "huge.bin", "byteLength": 3 << 30}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 12}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0] * 3, "max": [1] * 3},
                          {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}]}  # fmt: skip
    body = json.dumps(gltf).encode()
    body += b" " * (-len(body) % 4)
    head = struct.pack("<4sII", b"glTF", 2, 20 + len(body)) + struct.pack("<I4s", len(body), b"JSON")
    (folder / "model.glb").write_bytes(head + body)
    with open(folder / "huge.bin", "wb") as f:
        f.truncate(3 << 30)  # 3 GB that take no disk
    scene = folder / "glb.toml"
    scene.write_text(scene_with_default("glb", mesh_object("model", "model.glb")))
    s = t.server(remote=True, scene_dir=folder)
    t.wait_pressing(s)
    loader = Sampler(lambda: tree_rss_mb(s.pid))
    p = t.cli("load-scene", scene, "--connect", s.endpoint, timeout=120)
    loader_mb = loader.stop()
    t.check(p.rc == 6, f"remote: load-scene exit {p.rc} (a refusal is 6)")
    time.sleep(1.0)
    s.stop()
    t.recorded(s)
    local = t.cli("run", "--scene", scene, "--duration", "1", "--set", "zenoh.enabled=false", timeout=120, label="run-glb")
    t.check(local.rc == 5 and local.one_line(), f"--scene: exit {local.rc}, {len(nonempty(local.err()))} lines")
    t.done = "press; a GLB whose buffer uri names a 3 GB sparse file beside it: load-scene, and run --scene"
    t.figure(f"remote {p.seconds or 0:.1f} s, loader peak {loader_mb:.0f} MB; --scene exit {local.rc}, "
             f"peak {local.maxrss_mb or 0:.0f} MB")
    t.check(loader_mb < 500, f"the loader reached {loader_mb:.0f} MB")
    t.check((local.maxrss_mb or 0) < 1500, f"run --scene reached {local.maxrss_mb:.0f} MB")


TOML_BYPASSES = {  # name -> (a value, a top-level line): each beyond the bounds, in a form the old checks missed
    "0x+300f": ("0x" + "f" * 300, None),
    "1_000x1200": ("1_000" * 1200, None),
    "dotted-3000": (None, "a" + ".a" * 2999 + " = 1"),
    "[x2000-after-string": ('["""\\\n""", ' + "[" * 2000 + "]" * 2000 + ', "y"]', None),
}


def parallel(fn, items, workers: int = 2) -> list:
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def judged(t: Trial, label: str, p: Proc, expected: int | set | None = None) -> int | None:
    """Bad input's rule for one command: it ends with a documented exit code (``expected``, one or
    a set, if given), no traceback, no 'internal error', and a refusal says why in one line (a
    command that succeeds may say more, a progress bar, but no stray line); the first rule broken is
    a problem."""
    lines = nonempty(p.err())
    expected = {expected} if isinstance(expected, int) else expected
    why = ("hung" if p.hung else "Traceback" if "Traceback" in p.err() else "exit 1" if p.rc == 1
           else f"exit {p.rc}, not {'/'.join(map(str, sorted(expected)))}" if expected and p.rc not in expected
           else f"exit {p.rc}" if p.rc not in DOCUMENTED else f"{len(lines)} stderr lines" if len(lines) > 1 and p.rc != 0
           else f"{len(stray_lines(p.err()))} stray stderr lines" if stray_lines(p.err())
           else "internal error" if "internal error" in p.out() + p.err() else None)  # fmt: skip
    if why:
        t.fail(f"{label}: {why}")
    return p.rc


def case_toml_bypass(t: Trial) -> None:
    s = t.server(press=False, record=False, remote=True)
    tries = []  # (label, argv, expected exit code)
    for name, (value, line) in TOML_BYPASSES.items():
        scene, config = t.tmp / f"scene-{len(tries)}.toml", t.tmp / f"config-{len(tries)}.toml"
        if value:  # as the floor's stiffness, the device's max_force
            scene.write_text(DEFAULT_SCENE.replace("stiffness = 500.0", f"stiffness = {value}", 1))
            config.write_text(f"[device]\nmax_force = {value}\n")
        else:  # a line of its own
            scene.write_text(line + "\n" + DEFAULT_SCENE)
            config.write_text(line + "\n")
        setting = f"device.max_force={value}" if value else "device" + ".a" * 2999 + "=1"
        tries += [(f"--scene {name}", ["run", "--scene", scene, "--duration", "1", "--set", "zenoh.enabled=false"], 5),
                  (f"--config {name}", ["info", "--config", config, t.tmp / "nothing.mcap"], 3),
                  (f"--set {name}", ["info", "--set", setting, t.tmp / "nothing.mcap"], 3),
                  (f"remote {name}", ["load-scene", scene, "--connect", s.endpoint], 6)]  # fmt: skip

    def attempt(item):
        label, argv, code = item
        return judged(t, label, t.cli(*argv, timeout=180, label=label.split()[0].strip("-"), quiet=True), code)

    codes = parallel(attempt, tries)
    s.stop()
    t.done = ("0x+300 f, 1_000 x1200, a dotted key 3,000 deep, 2,000 [ after a line-continued string; "
              "through --scene, --config, --set, remote")
    t.figure(f"{len(tries)} tries, exit codes {dict(collections.Counter(codes))} (expected 5, 3, 3, 6)")
    t.check(not s.traceback(), "the server wrote a traceback")


def case_cli(t: Trial) -> None:
    base = base_recording(t)
    s = t.server(press=False, record=False, remote=True)
    tmp = t.tmp
    (tmp / "eight").write_bytes(b"\x89MCAP0\r\n")
    (tmp / "folder.mcap").mkdir()
    (tmp / "non-utf8.toml").write_bytes(b'[scene]\nname = "\xff\xfe"\n')
    (tmp / "long-name.toml").write_text(scene_with_default("long", mesh_object("m", "m" * 5000 + ".stl")))

    def replay(path):  # each replay on a port of its own: they run a few at once
        return ["replay", path, "--set", f'zenoh.listen=["{endpoint(free_port())}"]']

    edits = {
        "no omni_server keys": lambda name, d: {} if name == "omni_server" else d,
        "rate_hz and start_tip not numbers": lambda name, d: d | {"rate_hz": "fast", "start_tip": "zz"} if name == "omni_server"
                                                             else d,
        "config nested 100,000 deep": lambda name, d: {"json": "[" * 100_000 + "]" * 100_000} if name == "config" else d,
        "config and driver of the wrong type": lambda name, d: ({"json": "[1, 2, 3]"} if name == "config" else
                                                                d | {"driver": '"sim"'} if name == "omni_server" else d),
    }  # fmt: skip
    edited = {k: edited_recording(base, tmp / f"edited-{i}.mcap", fn) for i, (k, fn) in enumerate(edits.items())}
    later = edited_recording(base, tmp / "later.mcap", extra_field=True)
    warm = t.cli("replay", base, "--resimulate", timeout=START_S)  # the re-simulation's kernels compiled, if they must be
    judged(t, "replay --resimulate of a good recording", warm, 0)
    tries = [(f"run --duration {d}", ["run", "--duration", d, "--set", "zenoh.enabled=false"]) for d in ("nan", "inf", "1e308")]
    for what, path in (("an 8-byte file", tmp / "eight"), ("a folder", tmp / "folder.mcap")):
        tries += [(f"info of {what}", ["info", path]), (f"replay of {what}", replay(path)),
                  (f"analyze of {what}", ["analyze", path, "--out", tmp / "analysis"]),
                  (f"recover of {what}", ["recover", path, "--out", tmp / "recovered.mcap"])]  # fmt: skip
    for what, path in edited.items():
        tries += [(f"replay, {what}", replay(path)), (f"replay --resimulate, {what}", ["replay", path, "--resimulate"]),
                  (f"info, {what}", ["info", path])]  # fmt: skip
    tries += [("recover --out a missing folder", ["recover", base, "--out", tmp / "missing" / "sub" / "r.mcap"]),
              ("recover --out a folder", ["recover", base, "--out", tmp / "folder.mcap"]),
              ("analyze --out /proc/x", ["analyze", base, "--out", "/proc/x"]),
              ("load-scene of non-UTF-8", ["load-scene", tmp / "non-utf8.toml", "--connect", s.endpoint]),
              ("run --scene, a 5,000-character mesh name", ["run", "--scene", tmp / "long-name.toml", "--duration", "1",
                                                             "--set", "zenoh.enabled=false"]),
              ("load-scene, a 5,000-character mesh name", ["load-scene", tmp / "long-name.toml", "--connect", s.endpoint]),
              ("info, one tick field more", ["info", later]), ("replay, one tick field more", replay(later)),
              ("analyze, one tick field more", ["analyze", later, "--out", tmp / "analysis-later"])]  # fmt: skip

    until_sigint = []

    def attempt(item):
        label, argv = item
        p = Proc(t, cli_command(*argv), t._name(argv[0]))
        if argv[0] == "run" and p.wait_line(r"^first tick", START_S) and p.wait(5.0) is None:
            until_sigint.append(label.split()[-1])  # a duration taken as "until Ctrl-C": ended as one is
            p.interrupt(60.0)
        p.finish(180.0)
        return judged(t, label, p)

    codes = parallel(attempt, tries)
    s.stop()
    t.done = f"the {len(tries)} CLI cases of defect 9 (run --duration nan/inf/1e308, bad and edited files, --out, names)"
    t.figure(f"exit codes {dict(sorted(collections.Counter(codes).items(), key=lambda kv: str(kv[0])))}"
             + (f"; ran until SIGINT: {', '.join(until_sigint)}" if until_sigint else ""))


def case_symlink_loop(t: Trial) -> None:
    folder = t.tmp / "meshes"
    folder.mkdir()
    (folder / "loop_a.stl").symlink_to("loop_b.stl")
    (folder / "loop_b.stl").symlink_to("loop_a.stl")
    scene = t.tmp / "loop.toml"
    scene.write_text(scene_with_default("loop", mesh_object("m", "loop_a.stl")))
    s = t.server(press=False, record=False, remote=True, scene_dir=folder)
    p = t.cli("load-scene", scene, "--connect", s.endpoint)
    kind, body = t.ask(s.client(), "cmd/scene", scene.read_bytes(), timeout=30.0)
    s.stop()
    said = p.err() + p.out() + body.decode(errors="replace")
    t.done = "load-scene of a mesh that is a symlink loop inside the scene folder"
    t.figure(f"exit {p.rc}: {clipped(p.err(), 80)}")
    t.check(p.rc == 6 and kind == "err", f"load-scene exit {p.rc}, reply {kind}")
    t.check(str(t.tmp) not in said and str(t.tmp.resolve()) not in said, "the reply names a server path")


def rosout_lengths(path: Path) -> list[int]:
    """The length of every /rosout message of a recording."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [len(msg.msg) for _, _, _, msg in reader.iter_decoded_messages(topics=["/rosout"])]


def case_force_list(t: Trial) -> None:
    s = t.server(remote=True)
    c = s.client()
    t.wait_pressing(s)
    zeros = [0.0] * 300_000
    force = wire.to_json({"version": 2, "force": zeros, "ttl": 0.1})
    asks = {"force_feedback, 300,000 elements": ("force_feedback", force),
            "cmd/params max_force, 300,000 elements": ("cmd/params", wire.to_json({"version": 2, "max_force": zeros})),
            "cmd/params, a 60,000-character name": ("cmd/params", wire.to_json({"version": 2, "materials": {"x" * 60_000: {}}})),
            "cmd/scene, a 58,000-character key": ("cmd/scene", (DEFAULT_SCENE + "k" * 58_000 + " = 1\n").encode())}  # fmt: skip
    longest = {}
    for label, (key, payload) in asks.items():
        kind, body = t.ask(c, key, payload, timeout=30.0)
        longest[label] = len(body)
        t.check(kind == "err", f"{label}: {kind}")
    c.session.put(c.key["force_feedback"], force)  # a put: nobody to answer, logged
    time.sleep(1.5)
    s.stop()
    t.recorded(s)
    err_line = max(map(len, s.err().splitlines()), default=0)
    logs = rosout_lengths(s.record)
    t.done = "press; a 300,000-element force list (get and put), params of one, 60,000-character names"
    t.figure(f"longest reply {max(longest.values())} B, stderr line {err_line}, log message {max(logs, default=0)} chars")
    for label, n in longest.items():
        t.check(n < 1000, f"{label}: a {n} B reply")
    t.check(err_line < 1000, f"a {err_line}-character stderr line")
    t.check(max(logs, default=0) < 1000, f"a {max(logs, default=0)}-character log message")


def degenerate_mesh(path: Path) -> None:
    """An OBJ of 100 triangles, half their vertices at 1e158 m: zero and overflowing areas, and
    FCL's eigen solver gives up on it."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(300, 3)) * 0.01
    v[::2] *= 1e160
    vertices = [f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in v]
    path.write_text("".join(vertices) + "".join(f"f {i + 1} {i + 2} {i + 3}\n" for i in range(0, 300, 3)))


def case_stray_stderr(t: Trial) -> None:
    folder = t.tmp / "meshes"
    folder.mkdir()
    degenerate_mesh(folder / "degenerate.obj")
    scene = folder / "degenerate.toml"
    scene.write_text(scene_with_default("degenerate", mesh_object("d", "degenerate.obj", (0.0, -0.05, -0.02))))
    local = t.cli("run", "--scene", scene, "--duration", "2", "--set", "zenoh.enabled=false", label="run-degenerate")
    s = t.server(press=False, record=False, remote=True, scene_dir=folder)
    remote = t.cli("load-scene", scene, "--connect", s.endpoint)
    time.sleep(1.0)
    s.stop()
    stray = {name: stray_lines(p.err()) for name, p in (("run --scene", local), ("load-scene", remote), ("server", s))}
    t.done = "a degenerate mesh scene (vertices at 1e158 m): run --scene, and load-scene into a server"
    t.figure(f"run --scene exit {local.rc}, load-scene exit {remote.rc}; stray lines "
             + ", ".join(f"{name} {len(lines)}" for name, lines in stray.items()))
    for name, lines in stray.items():
        t.check(not lines, f"{name}: {len(lines)} stray lines ({clipped(lines[0], 40) if lines else ''})")


def case_zenoh_idle(t: Trial) -> None:
    n = 300 if t.quick else 1000
    s = t.server("--script", "idle", press=False, record=False)
    port = int(s.endpoint.rsplit(":", 1)[1])
    base = fds(s.pid)
    peak = Sampler(lambda: fds(s.pid), 0.2)
    socks, failed = idle_connections(port, n)
    fresh = t.helper("-c", CONNECTS, s.endpoint, 20)
    fresh.finish(60.0)
    got = json.loads(nonempty(fresh.out())[-1]) if nonempty(fresh.out()) else {"error": clipped(fresh.err(), 60)}
    held = peak.stop()
    for sock in socks:
        sock.close()
    s.stop()
    t.done = f"{n} idle TCP connections on the zenoh port, then a new zenoh client asks for info"
    t.figure(f"{len(socks)} opened ({failed} not); "
             + (f"info after {got['seconds']:.1f} s" if "seconds" in got else f"no info: {got['error']}")
             + f"; server fds {base} -> peak {held:.0f}")  # fmt: skip
    t.check("seconds" in got, "the new client got no info")


# --- the minor ones -------------------------------------------------------------------------------


def case_replay_speed0(t: Trial) -> None:
    p = t.cli("replay", base_recording(t), "--speed", "0", "--set", f'zenoh.listen=["{endpoint(free_port())}"]', timeout=60)
    t.done = "replay --speed 0"
    t.figure(f"exit {p.rc} in {p.seconds or 0:.1f} s: {clipped(p.err() or p.out(), 70)}")
    t.check(p.rc not in (0, None), "played (speed 0 taken as 1)")
    t.check(p.one_line(), "more than one line")


def case_duration_negative(t: Trial) -> None:
    p = t.cli("run", "--duration", "-1", "--set", "zenoh.enabled=false", timeout=30, quiet=True)
    t.done = "run --duration -1"
    t.figure(f"exit {p.rc}: {clipped(p.err(), 70)}" if not p.hung else "still running after 30 s")
    t.check(not p.hung, "never stops")
    t.check(p.hung or p.rc in (2, 3), f"exit {p.rc}")
    t.check(p.one_line(), "more than one line")


def case_echo_unreachable(t: Trial) -> None:
    p = t.cli("echo", "--connect", "tcp/127.0.0.1:1", "--duration", "5", timeout=60)
    t.done = "echo --connect tcp/127.0.0.1:1 --duration 5"
    t.figure(f"exit {p.rc} in {p.seconds or 0:.1f} s: {clipped(p.err() or p.out() or '(nothing)', 70)}")
    t.check(p.rc not in (0, None), f"exit {p.rc} with nobody there")
    t.check(p.one_line(), "more than one line")


#: How long a command given a FIFO may take before it counts as hung (generous: a loaded machine
#: takes tens of seconds to start a CLI process).
FIFO_S = 120.0


def case_fifo(t: Trial) -> None:
    fifos = [t.tmp / f"fifo{i}" for i in range(4)]  # one each: a reader and a writer of one FIFO would free each other
    for fifo in fifos:
        os.mkfifo(fifo)
    tries = {"--record": (["run", "--record", fifos[0], "--duration", "2", "--set", "zenoh.enabled=false"], {2, 9}),
             "--scene": (["run", "--scene", fifos[1], "--duration", "2", "--set", "zenoh.enabled=false"], 5),
             "--config": (["info", "--config", fifos[2], t.tmp / "nothing.mcap"], 3),
             "recover": (["recover", fifos[3], "--out", t.tmp / "recovered.mcap"], 7)}  # fmt: skip

    def attempt(item):
        label, (argv, code) = item
        p = t.cli(*argv, timeout=FIFO_S, label=label.strip("-"), quiet=True)
        judged(t, label, p, code)
        return f"{label} {'hung' if p.hung else p.rc}"

    results = parallel(attempt, tries.items(), workers=4)
    t.done = f"a FIFO given to run --record, run --scene, --config, recover ({FIFO_S:g} s each; expected exit 2 or 9, 5, 3, 7)"
    t.figure("exit: " + ", ".join(results))


def case_second_server(t: Trial) -> None:
    first = t.server()
    second = t.server()
    t.wait_pressing(second)
    time.sleep(4.0 if t.quick else 8.0)
    second.stop()
    first.stop()
    figures = []
    for name, s in (("first", first), ("second", second)):
        t.recorded(s)
        stats = s.loop_stats()
        missed, ticks = stats.get("missed_deadlines", 0), stats.get("ticks", 1)
        figures.append(f"{name} missed {missed} of {ticks}")
        t.check(missed <= 0.005 * ticks, f"the {name} missed {missed} of {ticks}")
    warned = [line for line in nonempty(second.err()) if "warning" in line]
    t.done = "two pressing servers at once on this machine"
    t.figure(", ".join(figures) + (f"; the second warned: {clipped(warned[0], 60)}" if warned else ""))


def case_rss_creep(t: Trial) -> None:
    warm, span = (15.0, 30.0) if t.quick else (60.0, 120.0)  # bench soak's warm-up: the allocator settles
    s = t.server(press=False, record=False, remote=False, foxglove=True)
    tap = s.client()
    tap.latest()  # a zenoh subscriber of every state, kept for the run
    samples, t0, junk_at = [], time.monotonic(), 0.0
    while (now := time.monotonic() - t0) < warm + span:
        if now >= junk_at:  # junk every 10 s, from a session that then leaves
            with Client(s.endpoint) as junk:
                t.ask(junk, "cmd/params", b"\x00" * 50_000, timeout=5.0)
            junk_at = now + 10.0
        samples.append((now, rss_mb(s.pid)))
        time.sleep(1.0)
    s.stop()
    at, mb = np.array(samples).T
    after = at >= warm
    slope = float(np.polyfit(at[after], mb[after], 1)[0]) * 60.0
    t.done = f"default run with a zenoh subscriber, a Foxglove view, junk every 10 s; {warm:.0f} s warm-up, {span:.0f} s measured"
    t.figure(f"RSS {mb[after][0]:.0f} -> {mb[after][-1]:.0f} MB, {slope:+.2f} MB/min")
    t.check(slope < 0.5, f"creeps {slope:.2f} MB/min (5 MB in 10 min is 0.5)")


CASES = {  # name -> (function, the issue's item)
    "reload": (case_reload, "1"),
    "params-1mb": (case_params, "3"),
    "large-scene": (case_large_scene, "4"),
    "large-scene-record": (case_large_scene_record, "4"),
    "oversize-scene": (case_oversize_scene, "4"),
    "busy": (case_busy, "deliver"),
    "foxglove-churn": (case_foxglove_churn, "5"),
    "foxglove-idle": (case_foxglove_idle, "12"),
    "sigint-loads": (case_sigint_loads, "6"),
    "glb-sparse": (case_glb_sparse, "7"),
    "toml-bypass": (case_toml_bypass, "8"),
    "cli-32": (case_cli, "9"),
    "symlink-loop": (case_symlink_loop, "10"),
    "force-list": (case_force_list, "11"),
    "stray-stderr": (case_stray_stderr, "11"),
    "zenoh-idle": (case_zenoh_idle, "12"),
    "replay-speed0": (case_replay_speed0, "minor"),
    "duration-negative": (case_duration_negative, "minor"),
    "echo-unreachable": (case_echo_unreachable, "minor"),
    "fifo": (case_fifo, "minor"),
    "second-server": (case_second_server, "minor"),
    "rss-creep": (case_rss_creep, "minor"),
}

ASSETS: Path  # the run's shared folder: generated scenes, a base recording


def run_case(name: str, folder: Path, quick: bool) -> Trial:
    fn, _ = CASES[name]
    (folder / name).mkdir()
    t = Trial(name, folder / name, quick)
    t0 = time.monotonic()
    try:
        fn(t)
    except CaseAbort:
        pass
    except Exception as e:  # the script's own failure in this case: reported, the others go on
        t.fail(f"the case itself failed: {type(e).__name__}: {clipped(str(e), 60)}")
    finally:
        t.close()
    t.traceback_count = t.tracebacks()  # before the folder goes
    for n, what in ((t.stale, "zeroed ticks while pressing"), (t.traceback_count, "tracebacks"), (t.unanswered, "unanswered")):
        if n:
            t.problems.insert(0, f"{n} {what}")
    t.figure(f"{time.monotonic() - t0:.0f} s")
    return t


def table(trials: list[Trial]) -> str:
    head = ("case", "what was done", "stale ticks", "tracebacks", "unanswered", "other figure", "verdict")
    rows = [head]
    for t in trials:
        more = f" (+{len(t.problems) - 3} more)" if len(t.problems) > 3 else ""
        verdict = "FAIL: " + "; ".join(t.problems[:3]) + more if t.problems else "ok"
        rows.append((t.name, t.done or "-", "-" if t.stale is None else str(t.stale), str(t.traceback_count),
                     "-" if t.unanswered is None else str(t.unanswered), "; ".join(t.figures), verdict))  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def main(argv=None) -> int:
    global ASSETS, VERBOSE
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", help="comma-separated case names (--list shows them)")
    parser.add_argument("--quick", action="store_true", help="shorter runs, fewer repeats and connections")
    parser.add_argument("--keep", action="store_true", help="keep each case's folder and print where")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--verbose", action="store_true", help="say on stderr what each case does, as it does it")
    args = parser.parse_args(argv)
    VERBOSE = args.verbose
    if args.list:
        for name, (_, item) in CASES.items():
            print(f"{name:20} issue 22 item {item}")
        return 0
    names = args.only.split(",") if args.only else list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        parser.error(f"unknown case(s): {', '.join(unknown)} (--list shows them)")
    folder = Path(tempfile.mkdtemp(prefix="adversarial-"))
    ASSETS = folder / "assets"
    ASSETS.mkdir()
    started, load0 = time.monotonic(), os.getloadavg()[0]
    trials = []
    try:
        # The numba cache first, outside every case: a cold one takes minutes to the first tick.
        warm = subprocess.run(cli_command("run", "--duration", "0.5", "--set", "zenoh.enabled=false"), capture_output=True,
                              timeout=START_S, env=ENV)  # fmt: skip
        print(f"warm-up run: exit {warm.returncode}, {time.monotonic() - started:.0f} s", file=sys.stderr, flush=True)
        for i, name in enumerate(names, 1):
            t = run_case(name, folder, args.quick)
            trials.append(t)
            print(f"[{i}/{len(names)}] {name}: {'FAIL' if t.problems else 'ok'} ({t.figures[-1]})", file=sys.stderr, flush=True)
    finally:
        if args.keep:
            print(f"case folders kept in {folder}", file=sys.stderr)
        else:
            shutil.rmtree(folder, ignore_errors=True)
    print(table(trials))
    failed = [t.name for t in trials if t.problems]
    for t in trials:
        if len(t.problems) > 3:
            print(f"\n{t.name}, every problem:\n" + "\n".join(f"- {why}" for why in t.problems))
    print(f"\n{len(trials) - len(failed)} of {len(trials)} ok{': FAIL ' + ', '.join(failed) if failed else ''}; "
          f"{time.monotonic() - started:.0f} s{' (--quick)' if args.quick else ''}; load average {load0:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} CPUs)")  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
