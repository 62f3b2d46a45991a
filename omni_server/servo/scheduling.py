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


def servo_cpu(servo) -> int | None:
    """The CPU the loop will be pinned to for ``[servo]`` settings ``servo``, or None."""
    cpus = sorted(PROCESS_CPUS)
    if not servo.pin or len(cpus) < 2:
        return None
    return servo.cpu if servo.cpu >= 0 else cpus[-1]


#: How long a thread may hold the GIL while another waits for it (s), while a server runs.
GIL_SWITCH_S = 0.0005


class Placement:
    """The process kept out of the servo's way for one run (``[servo]`` settings ``servo``): the
    other threads off its CPU, a short GIL switch interval, its memory locked, and the keeper.
    ``take`` before the threads start, ``settle`` once the servo thread runs, ``undo`` after it
    stopped: safe to call again, and after a ``take`` that failed half way."""

    def __init__(self, servo):
        self.cpu, self.lock, self.keep = servo_cpu(servo), servo.lock_memory, servo.keeper
        self.warnings: list[str] = []
        self.keeper: subprocess.Popen | None = None
        self._affinity: set[int] | None = None  # the calling thread's, while it keeps off the servo's CPU
        self._switch_s: float | None = None  # the process's GIL switch interval before

    def take(self) -> None:
        SERVO_CPU[:] = [] if self.cpu is None else [self.cpu]
        if self.cpu is not None and self._affinity is None:
            # Threads and processes made from here on (the feed, the edge, zenoh's) inherit the
            # creating thread's CPU affinity: keep them all off the servo's CPU.
            self._affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(PROCESS_CPUS) - {self.cpu})
        if self._switch_s is None:
            # A thread that wants the GIL waits for the holder to let go, by default up to 5 ms: the
            # zenoh feeder's latency is at stake while the live view or the recorder holds it.
            # (bench view: the state's p99 beside a served view 1025 -> 787 us, with a viewer 2514 -> 1398 us.)
            self._switch_s = sys.getswitchinterval()
            sys.setswitchinterval(GIL_SWITCH_S)
        if self.lock and (warning := lock_memory()):
            self.warnings.append(warning)

    def settle(self, servo_tid: int, realtime: bool, owns_clock: bool) -> None:
        """The keeper on the servo's CPU (its policy follows the servo's), and every other
        thread off it: those made before the server (zenoh's, numba's) too."""
        if self.keep and self.cpu is not None and self.keeper is None:
            self.keeper = start_keeper(self.cpu, beside_fifo=realtime)
        clear_cpu(self.cpu, keep=servo_tid, reset_policy=not owns_clock)

    def unsettle(self) -> None:
        """The keeper stopped."""
        if self.keeper is not None:
            self.keeper.kill()
            self.keeper.wait()
            self.keeper = None

    def undo(self) -> None:
        self.unsettle()
        if self._affinity is not None:
            os.sched_setaffinity(0, self._affinity)
            self._affinity = None
        if self._switch_s is not None:
            sys.setswitchinterval(self._switch_s)
            self._switch_s = None
        SERVO_CPU[:] = []  # helpers made from now on may use every CPU again
        if self.lock:
            unlock_memory()
