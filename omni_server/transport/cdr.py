"""CDR messages of a fixed layout, laid out once and filled from tick records by one kernel.

A JointState with the same six names every tick, a PoseStamped or a WrenchStamped with the same
frame: every field sits at the same byte in every message. ``Template`` lays a message out once,
as CDR does (little-endian, the 4-byte encapsulation header, each primitive aligned to its size
counted from the end of that header), keeping the constant bytes and a plan of what each tick
writes where: a tick record's float64 words copied byte for byte, a stamp, a quaternion, the
buttons. ``fill`` runs the plan over a batch of records in one numba call, where a generic
serializer (rosbags) builds and walks a message object per tick (tens of microseconds).
``tests/test_ros2.py`` checks each template against rosbags' own serialization, byte for byte.
"""

from __future__ import annotations

import struct

import numpy as np
from numba import njit

from ..servo.record import TICK, TICK_DTYPE, T
from ..words import copy_into

HEADER = b"\x00\x01\x00\x00"  # CDR, little-endian

#: What a plan row (kind, byte in the message, word of the record, words) writes.
COPY = 0  # ``words`` float64 words of the record, as they are
STAMP = 1  # a builtin_interfaces/Time (int32 sec, uint32 nanosec) of the tick's wall-clock time
QUATERNION = 2  # the record's (w, x, y, z) as ROS's (x, y, z, w); identity where not finite
BUTTONS = 3  # int32 grey (bit 0), int32 white (bit 1) of the record's buttons word

WORDS_OF = {f.name: f.count for f in TICK.fields}


@njit(cache=True, nogil=True)
def _put_u32(out, i, at, value):
    for k in range(4):
        out[i, at + k] = (value >> (8 * k)) & 0xFF


@njit(cache=True, nogil=True)
def _word(rec, i, src):
    """Word ``src`` of record ``i`` (rec: (n, record bytes) uint8) as an unsigned 64-bit integer."""
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(rec[i, 8 * src + k]) << np.uint64(8 * k)
    return v


@njit(cache=True, nogil=True)
def _finite(bits):
    """Whether the float64 of these bits is finite: its exponent is not all ones."""
    return (bits >> np.uint64(52)) & np.uint64(0x7FF) != np.uint64(0x7FF)


@njit(cache=True, nogil=True)
def fill(template, plan, records, wall_ns):
    """Messages from records: ``template`` (size,) uint8 the constant bytes, ``plan`` (k, 4) int64
    rows (kind, byte, word, words), ``records`` (n,) tick records (servo/record.py TICK_DTYPE,
    contiguous), ``wall_ns`` (n,) their wall-clock times (ns since the epoch). Returns (n, size)
    uint8, the messages."""
    n = records.shape[0]
    rec = records.view(np.uint8).reshape((n, records.itemsize))  # here: a view made in Python costs 1.4 us
    out = np.empty((n, template.shape[0]), dtype=np.uint8)
    for i in range(n):
        copy_into(out[i, :], template)
        for r in range(plan.shape[0]):
            kind, at, src, words = plan[r, 0], plan[r, 1], plan[r, 2], plan[r, 3]
            if kind == COPY:
                copy_into(out[i, at : at + 8 * words], rec[i, 8 * src : 8 * (src + words)])
            elif kind == STAMP:
                sec = wall_ns[i] // 1_000_000_000
                _put_u32(out, i, at, sec & 0xFFFFFFFF)
                _put_u32(out, i, at + 4, wall_ns[i] - sec * 1_000_000_000)
            elif kind == QUATERNION:
                finite = True
                for w in range(4):
                    finite = finite and _finite(_word(rec, i, src + w))
                if finite:  # else the constant bytes: the identity
                    copy_into(out[i, at : at + 24], rec[i, 8 * (src + 1) : 8 * (src + 4)])
                    copy_into(out[i, at + 24 : at + 32], rec[i, 8 * src : 8 * (src + 1)])
            elif kind == BUTTONS:
                buttons = _word(rec, i, src)
                _put_u32(out, i, at, buttons & np.uint64(1))
                _put_u32(out, i, at + 4, (buttons >> np.uint64(1)) & np.uint64(1))
    return out


class Template:
    """A message layout being written, field by field in the order of its definition."""

    def __init__(self):
        self._bytes = bytearray(HEADER)
        self._plan: list[tuple[int, int, int, int]] = []

    def _align(self, size: int) -> int:
        self._bytes += b"\x00" * (-(len(self._bytes) - len(HEADER)) % size)
        return len(self._bytes)

    def _doubles(self, values) -> int:
        at = self._align(8)
        self._bytes += struct.pack(f"<{len(values)}d", *values)
        return at

    def stamp(self) -> "Template":
        """A builtin_interfaces/Time: the tick's wall-clock time."""
        self._plan.append((STAMP, self._align(4), 0, 0))
        self._bytes += b"\x00" * 8
        return self

    def string(self, text: str) -> "Template":
        raw = text.encode() + b"\x00"
        self._align(4)
        self._bytes += struct.pack("<I", len(raw)) + raw
        return self

    def length(self, count: int) -> "Template":
        """The length of a sequence whose elements follow."""
        self._align(4)
        self._bytes += struct.pack("<I", count)
        return self

    def strings(self, texts) -> "Template":
        """A sequence of constant strings."""
        self.length(len(texts))
        for text in texts:
            self.string(text)
        return self

    def record(self, field: str) -> "Template":
        """A record field's float64s as they are (a Vector3 or Point from ``x``, ...)."""
        at = self._doubles([0.0] * WORDS_OF[field])
        self._plan.append((COPY, at, getattr(T, field), WORDS_OF[field]))
        return self

    def constant(self, *values: float) -> "Template":
        self._doubles(values)
        return self

    def quaternion(self, field: str | None = None) -> "Template":
        """A Quaternion: the record's ``field`` (w, x, y, z) where measured, else the identity."""
        at = self._doubles([0.0, 0.0, 0.0, 1.0])
        if field is not None:
            self._plan.append((QUATERNION, at, getattr(T, field), 4))
        return self

    def buttons(self) -> "Template":
        """Two int32, the grey and the white button, as the ROS Omni drivers send them."""
        self._plan.append((BUTTONS, self._align(4), T.buttons, 1))
        self._bytes += b"\x00" * 8
        return self

    def build(self) -> "Filled":
        return Filled(bytes(self._bytes), np.array(self._plan, dtype=np.int64).reshape(-1, 4))


class Filled:
    """A finished template: its constant bytes and its plan."""

    def __init__(self, raw: bytes, plan: np.ndarray):
        self.raw, self.size, self.plan = raw, len(raw), plan


class Messages:
    """Several templates filled together, one row of all of them per record, in one kernel call
    a batch: ``payloads(records, wall_ns)`` gives, by name, each record's message."""

    def __init__(self, templates: dict[str, Filled]):
        self.names = list(templates)
        starts = np.cumsum([0] + [t.size for t in templates.values()])
        self.slices = {name: (int(a), int(b)) for name, a, b in zip(self.names, starts[:-1], starts[1:])}
        self.size = int(starts[-1])
        self._template = np.frombuffer(b"".join(t.raw for t in templates.values()), dtype=np.uint8)
        plans = [t.plan + np.array([0, a, 0, 0]) for t, (a, _) in zip(templates.values(), self.slices.values())]
        self._plan = np.concatenate(plans).astype(np.int64)

    def rows(self, records: np.ndarray, wall_ns: np.ndarray) -> np.ndarray:
        """(n, size) uint8: each record's messages side by side (records of TICK_DTYPE)."""
        if (records.dtype is not TICK_DTYPE and records.dtype != TICK_DTYPE) or not records.flags.c_contiguous:
            records = np.ascontiguousarray(records, dtype=TICK_DTYPE)
        return fill(self._template, self._plan, records, wall_ns)

    def payloads(self, records: np.ndarray, wall_ns: np.ndarray) -> dict[str, list[bytes]]:
        """By name, each record's message as bytes."""
        rows = [row.tobytes() for row in self.rows(records, wall_ns)]
        return {name: [row[a:b] for row in rows] for name, (a, b) in self.slices.items()}
