"""How the servo thread is scheduled, and how the rest of the process keeps out of its way.

The servo thread:
- is pinned to its own CPU (``servo.cpu``), and every other thread of the process is moved off it
  (``clear_cpu``); threads made later inherit their creator's affinity, which is off it too;
- runs SCHED_FIFO at ``servo.priority`` where that is permitted, so an ordinary busy process on
  its CPU waits for it instead of sharing the CPU with it. It sleeps until ``spin_us`` before
  each deadline and spins the rest: a SCHED_FIFO thread that never sleeps is throttled by the
  kernel (sched_rt_runtime_us) for 50 ms every second;
- sleeps with 1 us timer slack instead of Linux's default 50 us.

While the servo sleeps, a keeper process (``start_keeper``) spins on its CPU at the lowest
priority: the CPU never idles, so the servo's wake-up does not wait for it to leave a
power-saving state (here that halved the idle p99.9 from 0.7-2.8 ms). Beside a SCHED_FIFO servo
the keeper runs SCHED_OTHER at nice 19: the servo preempts it at once whatever its policy, and a
CPU running it does not look idle to the kernel, so it does not place other processes' woken
threads (a subscriber's) there, to wait behind the servo's next tick (SCHED_IDLE did: a local
subscriber's p99 was 1.2 ms, against 0.7 ms). Beside a SCHED_OTHER servo it runs SCHED_IDLE,
which any waking SCHED_OTHER thread preempts at once. It is a process, not a thread, so no
thread of the server but the servo's runs there; it dies with the server.

The process locks its memory (``mlockall``, pages locked as they are first touched), so no tick
waits for a page to come back from swap. Where real-time scheduling is not permitted the servo
runs SCHED_OTHER and the server says once what is lost and how to permit it (``FALLBACK``).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading

#: The one line a server prints when it may not run the servo SCHED_FIFO.
FALLBACK = ("SCHED_FIFO not permitted: the servo runs SCHED_OTHER and misses deadlines on a busy machine "
            "(see the README, 'Real-time scheduling': CAP_SYS_NICE, an rtprio line in /etc/security/limits.conf, "
            "or a systemd unit with CPUSchedulingPolicy=fifo)")  # fmt: skip

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>
PR_SET_TIMERSLACK = 29  # <linux/prctl.h>


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def tight_timer() -> None:
    """Let this thread's sleeps end within 1 us of their time instead of Linux's default 50 us
    slack (the servo sleeps to each deadline, the edge thread hundreds of microseconds)."""
    try:
        _libc().prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: keep the default


def lock_memory() -> str | None:
    """Lock the process's pages in RAM as they are touched; a warning if that is refused."""
    libc = _libc()
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return None
    err = ctypes.get_errno()
    return f"memory not locked (mlockall: {os.strerror(err)}): a page swapped out can stall a tick; raise RLIMIT_MEMLOCK"


def unlock_memory() -> None:
    _libc().munlockall()


def make_realtime(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for the calling thread; FALLBACK if not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return FALLBACK
    return None


def pin_thread(cpu: int) -> str | None:
    """Pin the calling thread to ``cpu``; a warning if that is refused."""
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        return f"could not pin the loop to CPU {cpu}: {e}"
    return None


def threads() -> list[int]:
    """The native ids of this process's threads."""
    return sorted(int(t) for t in os.listdir("/proc/self/task"))


def clear_cpu(cpu: int | None, keep: int, reset_policy: bool = True) -> None:
    """Move every thread of the process but ``keep`` (a native thread id) off ``cpu`` (None: leave
    the CPUs) and, with ``reset_policy``, back to SCHED_OTHER: a process started real-time
    (systemd's CPUSchedulingPolicy) would otherwise run its helpers at the servo's priority. (A
    device's own scheduler thread keeps its policy: it runs the ticks.)"""
    for tid in threads():
        if tid == keep:
            continue
        try:
            if reset_policy and os.sched_getscheduler(tid) != os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            allowed = os.sched_getaffinity(tid)
            if cpu is not None and cpu in allowed and len(allowed) > 1:
                os.sched_setaffinity(tid, allowed - {cpu})
        except OSError:
            pass  # the thread ended meanwhile


def status(tid: int) -> dict:
    """What /proc says of one thread: its name, the CPUs it may run on, its context switches."""
    out = {}
    with open(f"/proc/self/task/{tid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            out[key] = value.strip()
    return {"name": out.get("Name", ""), "cpus": out.get("Cpus_allowed_list", ""),
            "voluntary": int(out.get("voluntary_ctxt_switches", 0)),
            "involuntary": int(out.get("nonvoluntary_ctxt_switches", 0))}  # fmt: skip


#: Niceness of the helper threads without a deadline of their own (edge feeders, recorder): on a
#: 2-core machine they share a core with the busy-waiting servo now and then, and should lose
#: those contests.
HELPER_NICENESS = 5


#: The CPUs this process may use, as it started: the servo's CPU is chosen from these, whatever
#: a thread's own affinity has become since.
PROCESS_CPUS: frozenset[int] = frozenset(os.sched_getaffinity(0))

#: The CPU the servo thread is pinned to, if any: helper threads keep off it.
SERVO_CPU: list[int] = []


PR_SET_NAME = 15  # <linux/prctl.h>


def name_thread() -> None:
    """Give the calling thread its Python name in /proc (``top -H``, ``ps -L``), cut to the 15
    bytes Linux keeps."""
    try:
        _libc().prctl(PR_SET_NAME, threading.current_thread().name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def yield_to_servo(niceness: int = HELPER_NICENESS) -> None:
    """Name the calling thread, set its niceness (Linux: niceness is per thread) and, when the
    servo is pinned, keep the thread off the servo's CPU."""
    name_thread()
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
        if SERVO_CPU:
            others = os.sched_getaffinity(0) - set(SERVO_CPU)
            if others:
                os.sched_setaffinity(0, others)
    except (OSError, AttributeError):
        pass  # not permitted or not Linux: keep the defaults


def current_tid() -> int:
    """The calling thread's native id."""
    return threading.get_native_id()


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

#: The keeper: pinned to the servo's CPU (argv[1]), SCHED_IDLE or nice 19 (argv[2]), spinning.
KEEPER = """
import os, sys
os.sched_setaffinity(0, {int(sys.argv[1])})
if sys.argv[2] == "idle":
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
else:
    os.nice(19)
while True:
    pass
"""


def _die_with_parent() -> None:
    _libc().prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def start_keeper(cpu: int, beside_fifo: bool) -> subprocess.Popen:
    """The keeper process on ``cpu``, for a servo that runs SCHED_FIFO (``beside_fifo``) or not; it
    is killed when the thread that started it ends, so start it from the thread that lives as long
    as the server (the main thread)."""
    return subprocess.Popen([sys.executable, "-c", KEEPER, str(cpu), "nice" if beside_fifo else "idle"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)  # fmt: skip
