"""The tick channel of recordings made before it became a ROS 2 message (``recording/ticks.py``),
read for ``info``, ``replay``, ``analyze`` and ``recover``: batches of records stored column by
column.

One message holds ``count`` consecutive records: a little-endian u32 count, then each field of
``servo.record.FIELDS`` in order, all ``count`` values of it together.
"""

from __future__ import annotations

import struct

import numpy as np

from ..servo.record import TICK_DTYPE

MESSAGE_ENCODING = "omni_server.columns/1"
COUNT = struct.Struct("<I")


def decode(data: bytes) -> np.ndarray:
    (count,) = COUNT.unpack_from(data, 0)
    out = np.empty(count, dtype=TICK_DTYPE)
    offset = COUNT.size
    for name in TICK_DTYPE.names:
        field = TICK_DTYPE[name]
        size = count * field.itemsize
        out[name] = np.frombuffer(data, dtype=field.base.newbyteorder("<"), count=count * max(1, field.shape[0] if field.shape else 1), offset=offset).reshape((count, *field.shape))
        offset += size
    if offset != len(data):
        raise ValueError(f"tick batch of {count} records should be {offset} bytes, is {len(data)}")
    return out
