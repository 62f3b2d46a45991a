"""Per-tick cost of ``loop_tick`` (20,000 ticks, no clock waits) and of re-simulation, for the
omni_server imported: old (before the plumbing refactor, flat arguments) or new (LoopArgs, with
the control words under ``shared`` before the second redesign step, under ``servo`` after it).

    git worktree add /tmp/before c6f724d
    OMNI_NUMBA_CACHE=/tmp/before-numba python benchmarks/in_tree.py /tmp/before benchmarks/tick_cost.py tests/data/recorded_before_the_plumbing_refactor.mcap 5
    OMNI_NUMBA_CACHE=/tmp/after-numba python benchmarks/tick_cost.py tests/data/recorded_before_the_plumbing_refactor.mcap 5

Alternate the two a few times: the machine is shared. Prints microseconds of CPU per tick per repetition, each the median of many batches.
"""
import sys, time, json
import numpy as np
from numba import njit
from omni_server.config import load_config
from omni_server.server import Server
from omni_server.servo import loop as L
from omni_server.recording.resim import Resimulation

server = Server(load_config(None, ["zenoh.enabled=false"]))
server.feed.refresh()
args = server._args()
new = hasattr(L, "LoopArgs")
if new:
    # Since several devices share a loop, loop_tick takes the faults imposed from outside too.
    imposing = L.loop_tick.py_func.__code__.co_argcount == 5
    tick = njit(lambda args, lc, work, now: L.loop_tick(args, lc, work, now, 0)) if imposing else L.loop_tick

    @njit(nogil=True)
    def spin(args, control, n, t0):
        lc = np.zeros(L.N_LOOP_COUNTERS, dtype=np.int64); work = L.scratch()
        L.loop_start(control, lc, t0)
        for i in range(n):
            now = t0 + (i % 500) * 1_000_000
            tick(args, lc, work, now); lc[L.LC.deadline] = now + 1_000_000
        return lc[L.LC.tick]
    control = args.servo.control if hasattr(args, "servo") else args.shared.control
    run = lambda n, t0: spin(args, control, n, t0)
else:
    @njit(nogil=True)
    def spin(kind, dstate, dparams, dtable, arm, control, safety, feedback, ls, g_meta, g_near, g_mat, g_eff, p_meta, p_near, p_mat, p_eff, arena, ring_f8, ring_i8, head, n, t0):
        lc = np.zeros(L.N_LOOP_COUNTERS, dtype=np.int64); ts = np.zeros(2, dtype=np.int64); ext = np.zeros(3)
        L.loop_start(control, lc, t0)
        for i in range(n):
            now = t0 + (i % 500) * 1_000_000
            L.loop_tick(kind, dstate, dparams, dtable, arm, control, safety, feedback, ls, g_meta, g_near, g_mat, g_eff, p_meta, p_near, p_mat, p_eff, arena, ring_f8, ring_i8, head, lc, ts, ext, now)
            lc[L.LC_DEADLINE] = now + 1_000_000
        return lc[L.LC_TICK]
    run = lambda n, t0: spin(*args, n, t0)
t0 = time.monotonic_ns()
run(10, t0)
res = Resimulation(sys.argv[1]); res.run()
# Many short batches, timed on the thread's CPU clock: a batch the machine preempted costs no
# more than one it did not, and the median over batches shrugs off cache and frequency noise.
out = {"loop_tick_us": [], "resim_us": []}
for rep in range(int(sys.argv[2])):
    batches = []
    for _ in range(40):
        t = time.thread_time_ns(); run(2000, t0); batches.append((time.thread_time_ns() - t) / 2000 / 1e3)
    out["loop_tick_us"].append(float(np.median(batches)))
    batches = []
    for _ in range(5):
        t = time.thread_time_ns(); res.run(); batches.append((time.thread_time_ns() - t) / len(res.recorded) / 1e3)
    out["resim_us"].append(float(np.median(batches)))
print(json.dumps({k: [round(x, 3) for x in v] for k, v in out.items()}))
