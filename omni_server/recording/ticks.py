"""The tick channel's message layout: a batch of tick records stored column by column.

One message holds ``count`` consecutive records: a little-endian u32 count, then each field of
``servo.record.FIELDS`` in order, all ``count`` values of it together. Columns of slowly varying
values sit side by side, which zstd compresses far better than rows.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from ..servo.record import TICK_DTYPE, describe

SCHEMA_NAME = "omni_server.TickBatch"
SCHEMA_ENCODING = "omni_server.columns/1"  # not a well-known MCAP encoding: the schema says how
MESSAGE_ENCODING = "omni_server.columns/1"
COUNT = struct.Struct("<I")


def schema() -> bytes:
    """The schema written into the file: the field table and the layout, as JSON."""
    return json.dumps({"layout": __doc__.strip(), "fields": describe()}, indent=1).encode()


def encode(records: np.ndarray) -> bytes:
    parts = [COUNT.pack(len(records))]
    parts += [np.ascontiguousarray(records[name]).astype(TICK_DTYPE[name].base.newbyteorder("<")).tobytes() for name in TICK_DTYPE.names]
    return b"".join(parts)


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
