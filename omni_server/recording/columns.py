"""The tick channel of recordings made before it became a ROS 2 message (``recording/ticks.py``),
read for ``info``, ``replay``, ``analyze`` and ``recover``: batches of records stored column by
column.

One message holds ``count`` consecutive records: a little-endian u32 count, then each field of
``FIELDS`` in order, all ``count`` values of it together.
"""

from __future__ import annotations

import struct

import numpy as np

from ..servo.record import as_record

MESSAGE_ENCODING = "omni_server.columns/1"
COUNT = struct.Struct("<I")
#: The record as these batches hold it (name, kind, count), frozen when they were retired: a
#: file of them names no fields, and the record has moved on since.
FIELDS = (("tick", "i8", 1), ("t_ns", "i8", 1), ("q", "f8", 3), ("qdot", "f8", 3), ("x", "f8", 3), ("xdot", "f8", 3),
          ("proxy", "f8", 3), ("force", "f8", 3), ("tau", "f8", 3), ("f_ext", "f8", 3), ("normal", "f8", 3),
          ("depth", "f8", 1), ("object", "i8", 1), ("geometry", "i8", 1), ("buttons", "i8", 1), ("manipulability", "f8", 1),
          ("gimbal", "f8", 3), ("orientation", "f8", 4), ("flags", "i8", 1), ("period_error_ns", "i8", 1),
          ("compute_ns", "i8", 1))  # fmt: skip

DTYPE = np.dtype([(name, kind, (n,)) if n > 1 else (name, kind) for name, kind, n in FIELDS])


def decode(data: bytes) -> np.ndarray:
    """One batch as this version's records (``servo.record.as_record``)."""
    (count,) = COUNT.unpack_from(data, 0)
    rows, offset = np.empty(count, dtype=DTYPE), COUNT.size
    for name, kind, n in FIELDS:
        rows[name] = np.frombuffer(data, dtype=np.dtype(kind).newbyteorder("<"), count=count * n, offset=offset).reshape(rows[name].shape)
        offset += count * n * 8
    if offset != len(data):
        raise ValueError(f"tick batch of {count} records should be {offset} bytes, is {len(data)}")
    return as_record(rows)
