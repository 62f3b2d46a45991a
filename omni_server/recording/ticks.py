"""The tick channel: one ROS 2 message per tick, ``omni_server/msg/Tick`` (schema encoding
``ros2msg``, message encoding ``cdr``), so Foxglove, PlotJuggler and ROS 2 tools read it as is.

Every field of the record is 8 bytes, and CDR aligns a field to its size counted from the end of
the 4-byte encapsulation header: a message is that header, then the record's bytes as they are.
Writing is a copy, and reading a file back is a scan of each chunk for the tick messages
(``scan_chunk``), not a decode per message. A file keeps its own definition of the message, so one
from a later version with more fields reads too (``layout``).
"""

from __future__ import annotations

import re
import reprlib

import numpy as np
from numba import njit

from ..servo.record import LE_DTYPE, REQUIRED, TICK, TICK_DTYPE, as_record, prefixed
from ..words import copy_into

SCHEMA_NAME = "omni_server/msg/Tick"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
#: The encapsulation header: plain CDR, little-endian, no options.
CDR_LE = b"\x00\x01\x00\x00"
#: An MCAP Message record before its data: channel id u16, sequence u32, log and publish time u64.
MESSAGE_HEAD = 2 + 4 + 8 + 8

ROS_TYPE = {"i8": "int64", "f8": "float64"}
#: ros2msg's fixed-size types, as CDR lays them out here (little-endian).
PRIMITIVES = {"bool": "u1", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
              "int32": "<i4", "uint32": "<u4", "float32": "<f4", "int64": "<i8", "uint64": "<u8", "float64": "<f8"}  # fmt: skip
_LINE = re.compile(r"(\S+)\s+(\w+)\s*(=)?.*")  # a type, a name, and '=' if it is a constant
_SPEC = re.compile(r"(\w+)(?:\[(\d{1,9})\])?")  # a type, and the length of a fixed array of it
#: The largest tick message body read (bytes): a later version's far beyond any record.
MAX_BODY = 1 << 16


class UnknownLayout(Exception):
    """A tick message definition this version cannot read: the reason."""


def schema() -> bytes:
    """The message definition written into the file: a line per field, its unit and meaning in a
    comment."""
    lines = ["# One servo tick of omni_server. Units SI, times in ns (CLOCK_MONOTONIC)."]
    for f in TICK.fields:
        array = f"[{f.count}]" if f.count > 1 else ""
        lines.append(f"{ROS_TYPE[f.kind]}{array} {f.name}  # {f.unit + ': ' if f.unit else ''}{f.doc}")
    return ("\n".join(lines) + "\n").encode()


def payloads(records: np.ndarray) -> list[bytes]:
    """One message per record, as bytes."""
    return prefixed(records, CDR_LE)


def layout(definition: bytes) -> np.dtype:
    """The body of a tick message after its CDR header, as a file's ``definition`` (its schema's
    text) lays it out: a structured dtype with each field at its CDR offset, aligned to the size of
    its element. A later version's definition reads if it holds every field of this one with the
    same type, wherever it puts them and whatever it adds of fixed size; an older version's, if it
    holds the REQUIRED fields (the rest read as MISSING); else UnknownLayout."""
    names, formats, offsets, specs, end = [], [], [], {}, 0
    for line in definition.decode("utf-8", "replace").splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("==="):
            break  # the definitions of nested types follow (a field of one was refused already)
        if not line:
            continue
        if not (field := _LINE.fullmatch(line)):
            raise UnknownLayout(f"line {reprlib.repr(line)} is no field")
        spec, name, constant = field.groups()
        if constant:
            continue
        if name in specs:
            raise UnknownLayout(f"field {reprlib.repr(name)} is defined twice")
        m = _SPEC.fullmatch(spec)
        if not m or m[1] not in PRIMITIVES:
            why = "not a number or fixed array of numbers"
            raise UnknownLayout(f"field {reprlib.repr(name)} is of type {reprlib.repr(spec)}, {why}")
        kind, count = np.dtype(PRIMITIVES[m[1]]), int(m[2] or 1)
        start = -(-end // kind.itemsize) * kind.itemsize
        names.append(name)
        formats.append((kind, (count,)) if m[2] else kind)
        offsets.append(start)
        specs[name] = spec
        end = start + kind.itemsize * count
        if end > MAX_BODY:
            raise UnknownLayout(f"its messages would be more than {MAX_BODY} bytes")
    found = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": end})
    for f in TICK.fields:
        want = ROS_TYPE[f.kind] + (f"[{f.count}]" if f.count > 1 else "")
        if f.name not in specs:
            if f.name in REQUIRED:
                raise UnknownLayout(f"has no field {f.name!r} ({want})")
            continue  # an older version's: read as MISSING (servo/record.py as_record)
        if found.fields[f.name][0] != LE_DTYPE.fields[f.name][0]:
            raise UnknownLayout(f"field {f.name!r} is {reprlib.repr(specs[f.name])}, where this version reads {want}")
    return found


@njit(cache=True)
def _scan(buf, channel, size, out):
    """Copy the ``size`` bytes after the CDR header of every tick message of ``channel`` in
    ``buf`` (a chunk's records, uint8) into ``out`` (uint8, room for them all), in file order;
    returns how many."""
    i, n = 0, 0
    while i + 9 <= len(buf):
        length = 0
        for k in range(8):
            length |= np.int64(buf[i + 1 + k]) << (8 * k)
        body = i + 9
        if buf[i] == 0x05 and length == MESSAGE_HEAD + 4 + size and (buf[body] | (np.int64(buf[body + 1]) << 8)) == channel:
            start = body + MESSAGE_HEAD + 4
            copy_into(out[n * size : (n + 1) * size], buf[start : start + size])
            n += 1
        i = body + length
    return n


def records_of(bodies, found: np.dtype) -> np.ndarray:
    """Tick records from the messages' bodies after their CDR headers, back to back, laid out as
    ``found`` (``layout``) says."""
    rows = np.frombuffer(bodies, dtype=found)
    if found == LE_DTYPE:  # this version's: a view, on a little-endian machine
        return rows.astype(TICK_DTYPE, copy=False)
    return as_record(rows)  # by name: a later version's may stand anywhere, an older one's lack some


def scan_chunk(records: bytes, channel: int, found: np.dtype) -> np.ndarray:
    """The tick records that a chunk's decompressed ``records`` hold on ``channel`` (an MCAP
    channel id), in the order written; ``found``: their layout (``layout``)."""
    buf = np.frombuffer(records, dtype=np.uint8)
    size = found.itemsize
    out = np.empty((len(buf) // (9 + MESSAGE_HEAD + len(CDR_LE) + size) + 1) * size, dtype=np.uint8)
    n = _scan(buf, channel, size, out)
    return records_of(out[: n * size], found)
