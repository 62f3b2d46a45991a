"""The servo's scheduling: the chosen policy is applied where it is permitted, the server says so in
one line where it is not, and no other thread of the process runs on the servo's CPU. Timing is
measured by ``omni-server bench servo --load``, never asserted here."""

import ctypes
import mmap
import os
import resource
import subprocess
import threading
import time

import pytest

from omni_server.config import load_config
from omni_server.server import Server
from omni_server.servo import scheduling
from omni_server.servo.loop import CT
from omni_server.servo.params import UNPINNED_SPIN_NS
from omni_server.transport.bridge import ZenohBridge

from .conftest import cli_command, run_cli
from .test_zenoh import endpoint, free_port

CAP_SYS_NICE = 23  # <linux/capability.h>
PR_CAPBSET_DROP = 24  # <linux/prctl.h>


def fifo_permitted() -> bool:
    """Whether this process may make a thread SCHED_FIFO (tried on a thread of its own)."""
    result = []

    def attempt():
        result.append(scheduling.make_realtime(10) is None)

    t = threading.Thread(target=attempt)
    t.start()
    t.join()
    return result[0]


def running(server):
    server.start(duration_s=30.0)
    while server.control.i8[CT.ticks] < 200:
        time.sleep(0.005)
    return server


def test_the_servo_thread_runs_the_chosen_policy_where_it_is_permitted():
    server = running(Server(load_config(None, ["zenoh.enabled=false"])))
    try:
        tid, c = server.servo.tid, server.config.servo
        assert c.sched_fifo and c.lock_memory  # the defaults
        if fifo_permitted():
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == c.priority
            assert scheduling.FALLBACK not in server.warnings
        else:
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER and scheduling.FALLBACK in server.warnings
        if server.servo_cpu is not None:
            assert os.sched_getaffinity(tid) == {server.servo_cpu}
        locked = int(open("/proc/self/status").read().split("VmLck:")[1].split()[0])  # kB
        assert locked > 0 or any("memory not locked" in w for w in server.warnings)
    finally:
        summary = server.stop()
    assert summary["servo_context_switches_per_s"]["involuntary"] >= 0


def test_without_permission_the_server_warns_once_and_runs_sched_other():
    def unprivileged():
        # No CAP_SYS_NICE after exec, and no real-time priority by rlimit: as an ordinary user.
        if ctypes.CDLL(None, use_errno=True).prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) != 0 and os.geteuid() == 0:
            raise OSError("cannot drop CAP_SYS_NICE")
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    r = run_cli("run", "--duration", "1", "--set", "zenoh.enabled=false", timeout=300, preexec_fn=unprivileged)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "SCHED_FIFO" in ln]
    assert lines == [f"omni-server: warning: {scheduling.FALLBACK}"], r.stderr
    for what in ("CAP_SYS_NICE", "limits.conf", "CPUSchedulingPolicy"):
        assert what in lines[0]


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the servo is pinned only with two CPUs or more")
def test_no_thread_but_the_servos_runs_on_the_servos_cpu():
    # A thread made before the server, with the whole machine allowed, and the zenoh bridge's.
    early = threading.Event()
    before = threading.Thread(target=early.wait, daemon=True)
    before.start()
    port = free_port()
    config = load_config(None, [f'zenoh.listen=["{endpoint(port)}"]'])
    server = Server(config)
    server.attach(ZenohBridge(server, config.zenoh))
    running(server)
    try:
        cpu = server.servo_cpu
        assert cpu is not None
        seen = 0
        for tid in scheduling.threads():
            allowed = os.sched_getaffinity(tid)
            if tid == server.servo.tid:
                assert allowed == {cpu}
            else:
                assert cpu not in allowed, (tid, scheduling.status(tid)["name"], allowed)
                seen += 1
        assert seen >= 5  # main, the early thread, scene, edge, the bridge's feeder, zenoh's own
        assert cpu not in os.sched_getaffinity(before.native_id)
    finally:
        server.stop()
        early.set()


def children(pid: int) -> list[int]:
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        out += [int(c) for c in open(f"/proc/{pid}/task/{tid}/children").read().split()]
    return out


def alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().split(")")[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def keeper_policy(pid: int) -> tuple[int, int]:
    """The keeper's (policy, niceness), once it has set them (it does so as it starts)."""
    deadline = time.monotonic() + 30
    while (policy := os.sched_getscheduler(pid)) == os.SCHED_OTHER and os.getpriority(os.PRIO_PROCESS, pid) == 0:
        assert time.monotonic() < deadline, "the keeper never set its priority"
        time.sleep(0.01)
    return policy, os.getpriority(os.PRIO_PROCESS, pid)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the servo is pinned only with two CPUs or more")
@pytest.mark.parametrize("fifo", ["true", "false"])
def test_the_keeper_idles_on_the_servos_cpu_and_dies_with_the_server(fifo):
    server = running(Server(load_config(None, ["zenoh.enabled=false", f"servo.sched_fifo={fifo}"])))
    try:
        keeper = server.placement.keeper.pid
        # so the kernel does not see an idle CPU there to put others' woken threads on; or one
        # which the SCHED_OTHER servo preempts at once
        lowered = (lambda: keeper_policy(keeper) == (os.SCHED_OTHER, 19)) if server.servo.realtime else (lambda: keeper_policy(keeper)[0] == os.SCHED_IDLE)
        # The keeper pins and lowers itself as its first acts; its interpreter's start takes up to
        # seconds beside other tests, and till then it has its parent's placement.
        deadline = time.monotonic() + 30
        while not (os.sched_getaffinity(keeper) == {server.servo_cpu} and lowered()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert os.sched_getaffinity(keeper) == {server.servo_cpu}
        assert server.servo.realtime == (fifo == "true" and fifo_permitted())
        if server.servo.realtime:
            assert keeper_policy(keeper) == (os.SCHED_OTHER, 19)
        else:
            assert keeper_policy(keeper)[0] == os.SCHED_IDLE
    finally:
        server.stop()
    assert not alive(keeper)
    if fifo == "false":
        return
    # A server killed outright takes its keeper with it.
    proc = subprocess.Popen(cli_command("run", "--duration", "60", "--set", "zenoh.enabled=false"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not proc.stdout.readline().startswith("first tick"):
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
        (keeper,) = children(proc.pid)
        assert alive(keeper)
        proc.kill()
        proc.wait(10)
        for _ in range(100):
            if not alive(keeper):
                break
            time.sleep(0.02)
        assert not alive(keeper)
    finally:
        proc.kill()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the servo is pinned only with two CPUs or more")
def test_a_caller_confined_to_one_cpu_still_gets_a_pinned_servo():
    # A thread that once ran a helper's body (yield_to_servo) is confined off the servo's CPU; the
    # next server it makes must still pin its servo, and put the caller back as it found it.
    everything = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(everything)})
    try:
        server = running(Server(load_config(None, ["zenoh.enabled=false"])))
        try:
            assert server.servo_cpu == max(scheduling.PROCESS_CPUS)
            assert os.sched_getaffinity(server.servo.tid) == {server.servo_cpu}
        finally:
            server.stop()
        assert os.sched_getaffinity(0) == {min(everything)}
        assert scheduling.SERVO_CPU == []
    finally:
        os.sched_setaffinity(0, everything)


def test_a_real_time_loop_without_a_cpu_of_its_own_spins_briefly_and_a_busy_loop_is_never_real_time():
    unpinned = Server(load_config(None, ["zenoh.enabled=false", "servo.pin=false"]))
    assert unpinned.servo_cpu is None and unpinned.control.i8[CT.spin_ns] == UNPINNED_SPIN_NS
    if len(scheduling.PROCESS_CPUS) > 1:
        pinned = Server(load_config(None, ["zenoh.enabled=false"]))
        assert pinned.control.i8[CT.spin_ns] == 600_000  # servo.spin_us
    busy = running(Server(load_config(None, ["zenoh.enabled=false", "servo.mode=\"busy\""])))
    try:
        assert os.sched_getscheduler(busy.servo.tid) == os.SCHED_OTHER
        assert busy.control.i8[CT.spin_ns] >= busy.period_ns
    finally:
        busy.stop()


def test_the_ring_is_resident_before_the_first_tick():
    # Counted by mincore(2), page by page: /proc/self/statm's resident count is a per-CPU
    # approximation that lagged a 23 MB fault-in entirely on a many-CPU CI machine.
    from omni_server.servo.shared import Ring

    libc = ctypes.CDLL(None, use_errno=True)
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p]

    def resident_pages(array):
        pages = -(-array.nbytes // mmap.PAGESIZE)
        vec = ctypes.create_string_buffer(pages)
        assert libc.mincore(array.ctypes.data, array.nbytes, vec) == 0, os.strerror(ctypes.get_errno())
        return sum(b & 1 for b in vec.raw), pages

    ring = Ring(1 << 16)
    before, pages = resident_pages(ring.i8)
    ring.prefault()
    after, _ = resident_pages(ring.i8)
    assert before < 0.1 * pages and after == pages, (before, after, pages)


def test_a_device_that_will_not_open_leaves_no_keeper_and_the_caller_where_it_was():
    from omni_server.errors import DriverError

    cpus = os.sched_getaffinity(0)
    server = Server(load_config(None, ["zenoh.enabled=false"]))

    def refuse():
        raise DriverError("sim", "not calibrated")

    server.driver.open = refuse
    with pytest.raises(DriverError):
        server.start(duration_s=1.0)
    assert server.placement.keeper is None and os.sched_getaffinity(0) == cpus and scheduling.SERVO_CPU == []
    assert int(open("/proc/self/status").read().split("VmLck:")[1].split()[0]) == 0  # unlocked again
