import atexit
import concurrent.futures
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def cli_command(*args) -> list[str]:
    """The installed ``omni-server`` console script with ``args``."""
    exe = Path(sys.executable).with_name("omni-server")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "omni_server"]
    return [*cmd, *map(str, args)]


def run_cli(*args, timeout=120, env=None, **kw) -> subprocess.CompletedProcess:
    """Run ``omni-server`` as a process of its own: forked by the zygote (tests/cli_zygote.py),
    which has the CLI's imports done, when the command runs in this process's environment with
    no other options than ``cwd``; otherwise the console script itself."""
    zygote = Zygote.get() if env is None and set(kw) <= {"cwd"} else None
    if zygote is not None and zygote.env == os.environ:
        return zygote.run([str(a) for a in args], str(kw.get("cwd") or os.getcwd()), timeout)
    env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
    return subprocess.run(cli_command(*args), capture_output=True, text=True, timeout=timeout, env=env, **kw)


class Zygote:
    """The test session's zygote (tests/cli_zygote.py): started on first use, killed at exit."""

    _one: "Zygote | None" = None

    def __init__(self):
        self.env = dict(os.environ)  # what its children see: run_cli falls back when it changed
        self.dir = tempfile.mkdtemp(prefix="omni-zygote-")
        self.path = os.path.join(self.dir, "socket")
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("cli_zygote.py")), self.path], stdout=subprocess.PIPE,
                                     env={**self.env, "PYTHONUNBUFFERED": "1"}, text=True)  # fmt: skip
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the CLI zygote did not start")
        atexit.register(self.close)

    @classmethod
    def get(cls) -> "Zygote":
        if cls._one is None:
            cls._one = cls()
        return cls._one

    def run(self, args: list[str], cwd: str, timeout: float) -> subprocess.CompletedProcess:
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        with open(os.devnull, "rb") as stdin, socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            conn.connect(self.path)
            socket.send_fds(conn, [json.dumps({"args": args, "cwd": cwd}).encode()], [stdin.fileno(), out_w, err_w])
            os.close(out_w)
            os.close(err_w)
            answers = conn.makefile("r")
            pid = json.loads(answers.readline())["pid"]
            got: dict[int, bytes] = {}
            readers = [threading.Thread(target=lambda fd: got.__setitem__(fd, _read_all(fd)), args=(fd,), daemon=True) for fd in (out_r, err_r)]
            for r in readers:
                r.start()
            conn.settimeout(timeout)
            try:
                line = answers.readline()
            except TimeoutError:
                os.kill(pid, signal.SIGKILL)
                raise subprocess.TimeoutExpired(cli_command(*args), timeout) from None
            for r in readers:
                r.join()
        returncode = json.loads(line)["returncode"]
        # As subprocess's text mode reads it: UTF-8, universal newlines.
        text = {fd: got[fd].decode().replace("\r\n", "\n").replace("\r", "\n") for fd in got}
        return subprocess.CompletedProcess(cli_command(*args), returncode, text[out_r], text[err_r])

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        shutil.rmtree(self.dir, ignore_errors=True)


def _read_all(fd: int) -> bytes:
    with os.fdopen(fd, "rb") as f:
        return f.read()


def descendants(pid: int) -> set[int]:
    """Every process below ``pid``, from /proc's lists of each thread's children."""
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                with open(f"/proc/{parent}/task/{tid}/children") as f:
                    children = [int(c) for c in f.read().split()]
            except OSError:
                continue
            found.update(children)
            todo.extend(children)
    return found


def run_cli_all(commands, timeout=120, workers=4) -> list[subprocess.CompletedProcess]:
    """``run_cli(*args)`` for each args of ``commands``, a few at a time, in their order: each is a
    process of its own, and most of its time is Python's imports."""
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda args: run_cli(*args, timeout=timeout), commands))


@pytest.fixture(autouse=True)
def main_thread_placement_restored(request):
    """Every test starts with the test process's CPUs and niceness on its thread: a server keeps
    its caller off the servo's CPU while it runs, and a subprocess (the CLI under test) inherits
    its parent thread's placement. A test that leaves it changed is named in a warning."""
    tid = threading.get_native_id()
    cpus, nice = os.sched_getaffinity(0), os.getpriority(os.PRIO_PROCESS, tid)
    yield
    if (os.sched_getaffinity(0), os.getpriority(os.PRIO_PROCESS, tid)) != (cpus, nice):
        warnings.warn(f"{request.node.nodeid} left its thread on CPUs {sorted(os.sched_getaffinity(0))}, "
                      f"niceness {os.getpriority(os.PRIO_PROCESS, tid)}")  # fmt: skip
        os.sched_setaffinity(0, cpus)
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except PermissionError:
            pass  # lowering niceness takes CAP_SYS_NICE


@pytest.fixture
def cli():
    return run_cli
