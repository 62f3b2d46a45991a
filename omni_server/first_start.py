"""The first start: numba compiles the kernels into the cache once per version of the package
(``omni_server/__init__.py`` keys the cache directory on the package's source), and every later
start loads them in about a second.

What the user sees meanwhile: ``announce`` prints one line before the heavy imports (numba alone
takes a second to import), and on a terminal ``Progress`` rewrites a second line with the
kernel being compiled and the time so far; off a terminal nothing more. A cache is marked warm
(``STAMP``) once a loop has been compiled into it, so the line is printed only while it is not;
should a warm cache still lack a kernel (a kind of run not made before), the line comes at its
first compile instead.

A cold ``run`` shares the compile with a helper process (``start_helper``). The loop is one
deep kernel whose callees numba compiles one by one as it types it, and it would load any of
them another process had saved meanwhile; so the helper compiles the loop's callees, from the
last the loop reaches back towards the first, while the loop's own compile works forward, and
they meet in the middle. Their signatures come from ``LEAVES``, recorded from a cold compile
(``python -m omni_server.first_start --record``; ``tests/test_first_start.py`` says when it is
stale). A stale or unreadable list costs only the time it would have saved.

``compile_all`` fills the cache ahead of time (``omni-server compile``): the loops of the usual
kinds of run, each in a process of its own, in parallel, all filling the one cache (a kernel one
process has saved, the others load).
"""

from __future__ import annotations

import importlib
import os
import pickle
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

#: In the cache directory once a loop has been compiled into it.
STAMP = "warm"
#: The loop's callees in the order a cold compile of one device's loop reaches them: (module,
#: qualified name, numba argument types), pickled.
LEAVES = Path(__file__).with_name("leaves.pickle")
#: The loop itself, which the helper leaves to the process that runs it.
LOOP = ("run_rig", "loop_tick")
#: The commands that compile a servo loop (the others compile a few small kernels at most), and
#: where each says so: beside its status lines, or on stderr where stdout is data (JSON).
COMPILING = {"run": "stdout", "compile": "stdout", "bench": "stderr"}


def cache_dir() -> Path:
    return Path(os.environ["NUMBA_CACHE_DIR"])


def warm() -> bool:
    return (cache_dir() / STAMP).exists()


def mark_warm() -> None:
    try:
        (cache_dir() / STAMP).touch()
    except OSError:
        pass  # a read-only cache: numba compiles in memory, and the line comes each start


def announcement() -> str:
    return f"compiling the kernels: first start only, 20-60 s; cache {cache_dir()}"


def command_of(argv: list[str]) -> str | None:
    """The subcommand of ``argv``: its first word that is neither an option nor an option's value."""
    takes_value = {"--config", "--set"}
    skip = False
    for word in argv:
        if skip:
            skip = False
        elif word in takes_value:
            skip = True
        elif not word.startswith("-"):
            return word
    return None


class Progress:
    """Listens to numba's compile events. Off a terminal it only prints the announcement, at the
    first compile, if ``announced`` is False; on one it also keeps a line showing the kernel
    being compiled and the seconds since ``started`` (time.monotonic), and clears it when asked
    (``done``: the loop has compiled), when it also stops the ``helper`` process, if any."""

    def __init__(self, out=sys.stdout, announced: bool = False, started: float | None = None, helper=None):
        from numba.core import event  # here, not at the top: launch.py imports this before numba

        self.out, self.announced, self.tty, self.helper = out, announced, out.isatty(), helper
        self.started = time.monotonic() if started is None else started
        self.shown = False
        self._event, self._listener = event, _listen(lambda func, args: self.compiling(func.__qualname__))

    def compiling(self, name: str) -> None:
        if not self.announced:
            self.announced = True
            print(announcement(), file=self.out, flush=True)
        if self.tty:
            self.out.write(f"\r\033[K  compiling {name[:60]} ({time.monotonic() - self.started:.1f} s)")
            self.out.flush()
            self.shown = True

    def done(self) -> None:
        if self.helper is not None:
            self.helper.kill()  # what it has not compiled by now, the loop did not need from it
            self.helper.wait()
            self.helper = None
        if self._listener is None:
            return
        self._event.unregister("numba:compile", self._listener)
        self._listener = None
        if self.shown:
            self.out.write("\r\033[K")
            self.out.flush()


def _listen(call):
    """Register, for numba's compile events, a listener that calls ``call(py_func, argument
    types)`` as each of the package's own kernels starts compiling (not numba's overloads)."""
    from numba.core import event

    class Listener(event.Listener):
        def on_start(self, ev):
            func = ev.data["dispatcher"].py_func
            if func.__module__.startswith("omni_server"):
                call(func, ev.data["args"])

        def on_end(self, ev):
            pass

    listener = Listener()
    event.register("numba:compile", listener)
    return listener


def _compiles_of(fn) -> list[tuple]:
    """(module, qualname, argument types) of each of the package's kernels numba compiles while
    ``fn()`` runs, in order."""
    from numba.core import event

    seen = []
    listener = _listen(lambda func, args: seen.append((func.__module__, func.__qualname__, args)))
    try:
        fn()
    finally:
        event.unregister("numba:compile", listener)
    return seen


def record_leaves(into: Path = LEAVES) -> int:
    """Write ``LEAVES`` from a compile of one device's loop in a fresh process with an empty cache
    of its own; returns how many callees it holds."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        subprocess.run([sys.executable, "-m", "omni_server.first_start", "--record-into", str(into)], env=env, check=True)
    return len(load_leaves(into))


def _record_into(path: Path) -> None:
    from .config import load_config
    from .server import Server

    server = Server(load_config())
    compiled = _compiles_of(server.compile)
    leaves = [c for c in compiled if c[1] not in LOOP]
    path.write_bytes(pickle.dumps(leaves, protocol=4))


def load_leaves(path: Path = LEAVES) -> list[tuple]:
    try:
        return pickle.loads(path.read_bytes())
    except Exception:  # a list from another numba, or none: no helper, only slower
        return []


def compile_leaves(leaves: list[tuple] | None = None, parent: int | None = None) -> int:
    """Compile ``leaves`` (default ``LEAVES``) into the cache, the last first; returns how many
    compiled. One that no longer compiles as listed (a stale list) is skipped. With ``parent``
    (a pid), it stops once that process has gone: a helper outlives no run."""
    done = 0
    for module, name, args in reversed(load_leaves() if leaves is None else leaves):
        if parent is not None and os.getppid() != parent:
            break
        try:
            getattr(importlib.import_module(module), name).compile(args)
            done += 1
        except Exception:
            pass
    return done


def start_helper() -> subprocess.Popen | None:
    """On a machine with a CPU to spare, a process compiling ``LEAVES`` into this cache."""
    if (os.cpu_count() or 1) < 2 or not LEAVES.exists():
        return None
    return subprocess.Popen([sys.executable, "-m", "omni_server.first_start", "--leaves", str(os.getpid())],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip


def stale_leaves(leaves: list[tuple] | None = None) -> list[str]:
    """The kernels whose cached signatures ``LEAVES`` does not list, or that it lists but that
    have none cached: after a cold run into this cache, the list's errors."""
    leaves = load_leaves() if leaves is None else leaves
    listed: dict[tuple, set] = {}
    for module, name, args in leaves:
        listed.setdefault((module, name), set()).add(tuple(args))
    stale = []
    for (module, name), sigs in listed.items():
        cached = {tuple(key[0]) for key in getattr(importlib.import_module(module), name)._cache._cache_file._load_index()}
        if not cached or not cached <= sigs:
            stale.append(f"{module}.{name}")
    return stale


def _one_device() -> None:
    """``run``'s default, for a tenth of a second and recorded: its loop and every kernel its
    threads, publisher and recorder compile; then its re-simulation (``replay --resimulate``),
    the kinematics ``analyze`` runs on it, and the tick a device's own scheduler calls
    (OpenHaptics'), which runs the same compiled loop."""
    import contextlib

    from . import kinematics as kin
    from .analysis.recording import summarize
    from .cli import main
    from .drivers import openhaptics  # noqa: F401  its servo callback compiles with the module
    from .recording.resim import Resimulation
    from .servo.scheduled import scheduled_tick

    with tempfile.TemporaryDirectory() as tmp, open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
        # zenoh on a port of its own: a server already on the default one is left alone
        main(["run", "--duration", "0.1", "--set", 'zenoh.listen=["tcp/127.0.0.1:0"]', "--record", str(Path(tmp) / "compile.mcap")])
        resim = Resimulation(str(Path(tmp) / "compile.mcap"))
        resim.compile()
        summarize(resim.recorded, resim.config.device.arm, resim.config.servo.rate_hz)
        kin.singularity(resim.recorded["q"], resim.config.device.arm)
    scheduled_tick()


def _remote_side() -> None:
    from .config import config_from_table
    from .server import Server

    Server(config_from_table({"teleop": {"role": "master", "peer": "slave", "connect": ["tcp/127.0.0.1:7447"]}}, "compile")).compile()


def _coupled_pair() -> None:
    from .config import config_from_table
    from .rig import Rig

    config = config_from_table({"devices": {"master": {}, "slave": {}}, "teleop": {"master": "master", "slave": "slave"}}, "compile")
    Rig(config).leader.compile()


#: What ``compile_all`` compiles, each in a process of its own, in this order: the loop's callees
#: from the last back (as the helper does), beside the loop of one device (``run``'s default);
#: then the loops of one side of a remote teleoperation pair and of two coupled devices.
JOBS = {"callees": compile_leaves, "one device": _one_device, "remote side": _remote_side, "coupled pair": _coupled_pair}


def _job(name: str) -> tuple[str, float]:
    t0 = time.perf_counter()
    JOBS[name]()
    return name, time.perf_counter() - t0


def compile_all(workers: int | None = None, out=sys.stdout) -> dict[str, float]:
    """Compile every job's kernels into the cache, ``workers`` processes at a time (default: one
    per CPU); returns each job's seconds and the total's (``total``)."""
    t0 = time.perf_counter()
    workers = workers or min(len(JOBS), os.cpu_count() or 1)
    seconds = {}
    # spawn: a fresh interpreter per worker, not a fork of this one's threads and numba state
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        for name, s in pool.map(_job, JOBS):
            seconds[name] = s
            print(f"  {name}: {s:.1f} s", file=out, flush=True)
    mark_warm()
    seconds["total"] = time.perf_counter() - t0
    return seconds


if __name__ == "__main__":
    if sys.argv[1:2] == ["--leaves"]:
        compile_leaves(parent=int(sys.argv[2]))
    elif sys.argv[1:2] == ["--record-into"]:
        _record_into(Path(sys.argv[2]))
    elif sys.argv[1:] == ["--record"]:
        print(f"{record_leaves()} callees into {LEAVES}")
