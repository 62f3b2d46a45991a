"""The loop for a device whose own scheduler keeps the time (OpenHaptics' HD scheduler).

Instead of ``run_rig``'s clock, the device's callback calls ``scheduled_tick`` once per period,
a numba ``cfunc`` that needs no GIL. It reaches the loop's arrays through a table of addresses
(its user data), built here from the ``LoopArgs`` bundle by path name, so it is compiled once and
cached. The driver knows only two addresses: this function's and its table's (``ScheduledLoop``);
it never imports the servo.
"""

from __future__ import annotations

import functools
import time
from collections import namedtuple

import numpy as np
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic
from llvmlite import ir

from .. import faults
from ..drivers.base import DriverIO
from ..rendering.bvh import Mesh
from ..words import Words
from . import loop as L
from .clock import monotonic_ns
from .shared import Geometry, GeometrySlots, RingArrays

#: Every array the loop takes, by its path in LoopArgs, then the loop's own (counters, scratch).
ARRAYS = ("servo.driver.state", "servo.driver.params", "servo.driver.table", "servo.arm", "servo.base",
          "servo.control.f8", "servo.control.i8", "servo.safety", "servo.ls", "feedback.f8", "feedback.i8",
          *(f"geometry.{side}.{field}" for side in ("shared", "private")
            for field in ("meta.f8", "meta.i8", "near", "materials", "effects")),
          *(f"geometry.arena.{field}" for field in Mesh._fields), "geometry.every",
          "ring.f8", "ring.i8", "ring.head", "lc", "ts", "ext", "coupled")  # fmt: skip
#: Each array's entry by its path, dots as underscores: ``A.servo_control_f8``.
A = namedtuple("Arrays", [path.replace(".", "_") for path in ARRAYS])(*range(len(ARRAYS)))
T_KIND = 0  # the table's first word: the driver's kind
T_ARRAYS = 1
ENTRY = 5  # (address, up to four dimensions)
N_TABLE = T_ARRAYS + ENTRY * len(ARRAYS)


def leaves(bundle, prefix: str = ""):
    """(path, value) for every leaf of a bundle of namedtuples, depth first."""
    for name, value in zip(bundle._fields, bundle):
        if isinstance(value, tuple):
            yield from leaves(value, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", value


@intrinsic
def _pointer(typingctx, address):
    """An int64 address as a void pointer, for carray."""

    def codegen(context, builder, sig, args):
        return builder.inttoptr(args[0], ir.IntType(8).as_pointer())

    return types.voidptr(types.int64), codegen


@njit(cache=True, nogil=True, inline="always")
def _a1(t, k, dtype):
    """Entry k of the table as a 1-D array (and _a2.. for more dimensions)."""
    e = T_ARRAYS + ENTRY * k
    return carray(_pointer(t[e]), (t[e + 1],), dtype)


@njit(cache=True, nogil=True, inline="always")
def _a2(t, k, dtype):
    e = T_ARRAYS + ENTRY * k
    return carray(_pointer(t[e]), (t[e + 1], t[e + 2]), dtype)


@njit(cache=True, nogil=True, inline="always")
def _a3(t, k, dtype):
    e = T_ARRAYS + ENTRY * k
    return carray(_pointer(t[e]), (t[e + 1], t[e + 2], t[e + 3]), dtype)


@njit(cache=True, nogil=True, inline="always")
def _a4(t, k, dtype):
    e = T_ARRAYS + ENTRY * k
    return carray(_pointer(t[e]), (t[e + 1], t[e + 2], t[e + 3], t[e + 4]), dtype)


@njit(cache=True, nogil=True, inline="always")
def _slots(t, meta_f8, meta_i8, near, materials, effects):
    f8, i8 = np.float64, np.int64
    return GeometrySlots(Words(_a2(t, meta_f8, f8), _a2(t, meta_i8, i8)), _a2(t, near, i8), _a3(t, materials, f8),
                         _a3(t, effects, f8))  # fmt: skip


#: What ``scheduled_tick`` returns, bit by bit: the loop is done; its tick had a fault that zeroes
#: its group's force (faults.GROUP_SPREAD).
TICK_DONE, TICK_SPREAD = 1, 2


def _tick(user, stop, imposed):
    """One tick of the loop whose table is ``user``; ``stop`` != 0 asks it to ramp the force out
    and stop (the device failed); ``imposed``: ENVIRONMENT bits from outside the device
    (faults.GROUP: another device of its group faulted). Returns TICK_DONE | TICK_SPREAD bits."""
    t = carray(user, (N_TABLE,), np.int64)
    f8, i8 = np.float64, np.int64
    control = Words(_a1(t, A.servo_control_f8, f8), _a1(t, A.servo_control_i8, i8))
    args = L.LoopArgs(
        L.Servo(DriverIO(t[T_KIND], _a1(t, A.servo_driver_state, f8), _a1(t, A.servo_driver_params, f8),
                         _a2(t, A.servo_driver_table, f8)),
                _a1(t, A.servo_arm, f8), _a1(t, A.servo_base, f8), control, _a1(t, A.servo_safety, f8), _a1(t, A.servo_ls, f8)),
        Words(_a1(t, A.feedback_f8, f8), _a1(t, A.feedback_i8, i8)),
        Geometry(_slots(t, A.geometry_shared_meta_f8, A.geometry_shared_meta_i8, A.geometry_shared_near,
                        A.geometry_shared_materials, A.geometry_shared_effects),
                 _slots(t, A.geometry_private_meta_f8, A.geometry_private_meta_i8, A.geometry_private_near,
                        A.geometry_private_materials, A.geometry_private_effects),
                 Mesh(_a4(t, A.geometry_arena_tris, f8), _a3(t, A.geometry_arena_normals, f8),
                      _a2(t, A.geometry_arena_tri_obj, np.int32), _a2(t, A.geometry_arena_two_sided, np.bool_),
                      _a3(t, A.geometry_arena_lo, f8), _a3(t, A.geometry_arena_hi, f8), _a3(t, A.geometry_arena_trees, i8)),
                 _a1(t, A.geometry_every, i8)),
        RingArrays(_a2(t, A.ring_f8, f8), _a2(t, A.ring_i8, i8), _a1(t, A.ring_head, i8)))  # fmt: skip
    lc, work = _a1(t, A.lc, i8), L.Scratch(_a1(t, A.ts, i8), _a1(t, A.ext, f8), _a1(t, A.coupled, f8))
    now = monotonic_ns(work.ts)
    if control.i8[L.CT.running] == 0:
        L.loop_start(control, lc, now)
    if stop != 0:
        control.i8[L.CT.stop] = 1
    done = L.loop_tick(args, lc, work, now, imposed)
    # The scheduler keeps the time: its next call is due one period after this one.
    lc[L.LC.deadline] = now + control.i8[L.CT.period_ns]
    spread = control.i8[L.CT.last_flags] & faults.GROUP_SPREAD
    return (TICK_DONE if done else 0) | (TICK_SPREAD if spread != 0 else 0)


@functools.cache
def scheduled_tick():
    """The tick as a cfunc, built on first use: only a device with its own scheduler pays for
    its compile, and only once per cache. It calls the same compiled ``loop_tick`` as run_rig
    (the array types match: loop.arm_params), so the compile is the table's unpacking alone."""
    return cfunc(types.uint32(types.voidptr, types.int64, types.int64), nogil=True, cache=True)(_tick)


class ScheduledLoop:
    """A loop ready for a device's scheduler: ``address`` of ``scheduled_tick`` and ``user``, the
    address of its table. Keep it alive while the scheduler may call."""

    def __init__(self, args: L.LoopArgs):
        self.control = args.servo.control
        self.lc = np.zeros(L.N_LOOP_COUNTERS, dtype=np.int64)
        arrays = dict(leaves(args)) | {"lc": self.lc, "ts": np.zeros(2, dtype=np.int64), "ext": np.zeros(3), "coupled": np.zeros(3)}
        kind = arrays.pop("servo.driver.kind")
        assert set(arrays) == set(ARRAYS), set(arrays) ^ set(ARRAYS)  # the table names every array the loop takes
        self.table = np.zeros(N_TABLE, dtype=np.int64)
        self.table[T_KIND] = kind
        for k, name in enumerate(ARRAYS):
            a = arrays[name]
            assert a.flags.c_contiguous, name
            e = T_ARRAYS + ENTRY * k
            self.table[e] = a.ctypes.data
            self.table[e + 1 : e + 1 + a.ndim] = a.shape
        self._arrays = arrays  # what the table points at
        self.address, self.user = scheduled_tick().address, self.table.ctypes.data
        self.rate_hz = 1e9 / self.control.i8[L.CT.period_ns]

    def running(self) -> bool:
        return self.control.i8[L.CT.running] != 0

    @property
    def ticks(self) -> int:
        return int(self.lc[L.LC.tick])

    def wait(self, start_timeout_s: float = 5.0) -> int:
        """Until the loop has started and finished (or never started); returns the ticks run."""
        started = time.monotonic()
        while not self.running() and time.monotonic() - started < start_timeout_s:
            time.sleep(0.001)
        while self.running():
            time.sleep(0.002)
        return self.ticks
