"""The tick channel: one ROS 2 message per tick, ``omni_server/msg/Tick`` (schema encoding
``ros2msg``, message encoding ``cdr``), so Foxglove, PlotJuggler and ROS 2 tools read it as is.

Every field of the record is 8 bytes, and CDR aligns a field to its size counted from the end of
the 4-byte encapsulation header: a message is that header, then the record's bytes as they are.
Writing is a copy, and reading a file back is a scan of each chunk for the tick messages
(``scan_chunk``), not a decode per message.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..servo.record import FIELDS, LE_DTYPE, TICK_DTYPE, prefixed

SCHEMA_NAME = "omni_server/msg/Tick"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
#: The encapsulation header: plain CDR, little-endian, no options.
CDR_LE = b"\x00\x01\x00\x00"
MESSAGE_BYTES = len(CDR_LE) + TICK_DTYPE.itemsize
#: An MCAP Message record before its data: channel id u16, sequence u32, log and publish time u64.
MESSAGE_HEAD = 2 + 4 + 8 + 8

ROS_TYPE = {"i8": "int64", "f8": "float64"}


def schema() -> bytes:
    """The message definition written into the file: a line per field, its unit and meaning in a
    comment."""
    lines = ["# One servo tick of omni_server. Units SI, times in ns (CLOCK_MONOTONIC)."]
    for name, kind, n, unit, doc in FIELDS:
        array = f"[{n}]" if n > 1 else ""
        lines.append(f"{ROS_TYPE[kind]}{array} {name}  # {unit + ': ' if unit else ''}{doc}")
    return ("\n".join(lines) + "\n").encode()


def payloads(records: np.ndarray) -> list[bytes]:
    """One message per record, as bytes."""
    return prefixed(records, CDR_LE)


@njit(cache=True)
def _scan(buf, channel, out):
    """Copy the record of every tick message of ``channel`` in ``buf`` (a chunk's records, uint8)
    into ``out`` (uint8, room for them all), in file order; returns how many."""
    size = MESSAGE_BYTES - 4
    i, n = 0, 0
    while i + 9 <= len(buf):
        length = 0
        for k in range(8):
            length |= np.int64(buf[i + 1 + k]) << (8 * k)
        body = i + 9
        if buf[i] == 0x05 and length == MESSAGE_HEAD + MESSAGE_BYTES and (buf[body] | (np.int64(buf[body + 1]) << 8)) == channel:
            start = body + MESSAGE_HEAD + 4
            out[n * size : (n + 1) * size] = buf[start : start + size]
            n += 1
        i = body + length
    return n


def records_of(bodies) -> np.ndarray:
    """Tick records from the messages' bodies after their CDR headers, back to back."""
    return np.frombuffer(bodies, dtype=LE_DTYPE).astype(TICK_DTYPE, copy=False)


def scan_chunk(records: bytes, channel: int) -> np.ndarray:
    """The tick records that a chunk's decompressed ``records`` hold on ``channel`` (an MCAP
    channel id), in the order written."""
    buf = np.frombuffer(records, dtype=np.uint8)
    out = np.empty((len(buf) // (9 + MESSAGE_HEAD + MESSAGE_BYTES) + 1) * TICK_DTYPE.itemsize, dtype=np.uint8)
    n = _scan(buf, channel, out)
    return records_of(out[: n * TICK_DTYPE.itemsize])
