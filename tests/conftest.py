import concurrent.futures
import os
import subprocess
import sys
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
    """Run ``omni-server`` as a subprocess."""
    env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
    return subprocess.run(cli_command(*args), capture_output=True, text=True, timeout=timeout, env=env, **kw)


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
