"""CLOCK_MONOTONIC and a busy-wait/sleep pacer, callable from nopython, nogil code.

``clock_gettime`` and ``clock_nanosleep`` are bound by symbol name through an LLVM declaration
rather than a ctypes pointer, so the functions that use them can be cached (``cache=True``).
"""

from __future__ import annotations

import time

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

CLOCK_MONOTONIC = 1  # <time.h> on Linux
TIMER_ABSTIME = 1


def _timespec_ptr(builder, arr):
    return builder.bitcast(arr.data, ir.IntType(8).as_pointer())


@intrinsic
def _clock_gettime(typingctx, clock, ts):
    """int clock_gettime(clockid_t, struct timespec *) on an int64 (2,) array."""
    sig = types.int32(types.int32, ts)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32), ir.IntType(8).as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        arr = context.make_array(signature.args[1])(context, builder, args[1])
        return builder.call(fn, [args[0], _timespec_ptr(builder, arr)])

    return sig, codegen


@intrinsic
def _clock_nanosleep(typingctx, clock, flags, ts):
    """int clock_nanosleep(clockid_t, int, const struct timespec *, NULL) on an int64 (2,) array."""
    sig = types.int32(types.int32, types.int32, ts)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32), ir.IntType(32), i8p, i8p])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_nanosleep")
        arr = context.make_array(signature.args[2])(context, builder, args[2])
        return builder.call(fn, [args[0], args[1], _timespec_ptr(builder, arr), ir.Constant(i8p, None)])

    return sig, codegen


@njit(cache=True, nogil=True)
def monotonic_ns(ts):
    """CLOCK_MONOTONIC in ns; ``ts`` is an int64 (2,) scratch array."""
    _clock_gettime(np.int32(CLOCK_MONOTONIC), ts)
    return ts[0] * 1_000_000_000 + ts[1]


@njit(cache=True, nogil=True)
def wait_until(deadline_ns, spin_ns, ts):
    """Sleep (absolute, CLOCK_MONOTONIC) until ``spin_ns`` before the deadline, then busy-wait.
    ``spin_ns`` >= the period means pure busy-wait. Returns the time reached, ns."""
    now = monotonic_ns(ts)
    if deadline_ns - now > spin_ns:
        wake = deadline_ns - spin_ns
        ts[0], ts[1] = wake // 1_000_000_000, wake % 1_000_000_000
        _clock_nanosleep(np.int32(CLOCK_MONOTONIC), np.int32(TIMER_ABSTIME), ts)
        now = monotonic_ns(ts)
    while now < deadline_ns:
        now = monotonic_ns(ts)
    return now


@njit(cache=True, nogil=True)
def await_count(counter, count, wake_ns, until_ns, ts):
    """Sleep (absolute) until ``wake_ns``, then spin until ``counter[0]`` exceeds ``count`` or the
    clock reaches ``until_ns``: how a reader that follows the ring (servo/edge.py) waits for the
    next record without holding the GIL. Returns ``counter[0]``."""
    if wake_ns > monotonic_ns(ts):
        ts[0], ts[1] = wake_ns // 1_000_000_000, wake_ns % 1_000_000_000
        _clock_nanosleep(np.int32(CLOCK_MONOTONIC), np.int32(TIMER_ABSTIME), ts)
    while counter[0] <= count and monotonic_ns(ts) < until_ns:  # the call makes the load fresh
        pass
    return counter[0]


@njit(cache=True, nogil=True)
def next_deadline(deadline_ns, started_ns, period_ns):
    """The deadline after ``deadline_ns`` for a tick that started at ``started_ns``. After a stall
    the deadlines it swallowed are skipped, not run in a burst: one preemption is one late tick."""
    deadline_ns += period_ns
    if started_ns > deadline_ns:
        deadline_ns += (started_ns - deadline_ns) // period_ns * period_ns + period_ns
    return deadline_ns


def missed_deadlines(period_errors_ns, period_ns: int) -> int:
    """Deadlines that passed with no tick started within one period of them: a tick that starts
    k periods and more late accounts for k (itself late, and the k - 1 skipped after it)."""
    e = np.asarray(period_errors_ns)
    return int(np.sum(np.maximum(e, 0) // period_ns))


def python_monotonic_ns() -> int:
    """The same clock from Python, for the shell."""
    return time.monotonic_ns()
