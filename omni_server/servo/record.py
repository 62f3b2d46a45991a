"""The tick record: one row per servo tick, a fixed numpy structured dtype.

A ``words.Layout`` of 8-byte fields, so the loop writes a record through two flat views of the
same memory (float64 and int64 columns) and the edge reads it back as its dtype. Units: SI, times
in ns.
"""

from __future__ import annotations

import sys

import numpy as np

from ..words import Layout, f8, i8

#: The tick record's fields; vectors are (x, y, z) or joints 1-3.
TICK = Layout("T",
    i8("tick", "tick index since the loop started"),
    i8("t_ns", "CLOCK_MONOTONIC at the start of the tick", unit="ns"),
    f8("q", "joint angles theta1..theta3 (paper frame, theta3 absolute)", 3, "rad"),
    f8("qdot", "joint velocities (filtered difference of q)", 3, "rad/s"),
    f8("x", "tip position, forward kinematics (eq. 2)", 3, "m"),
    f8("xdot", "tip velocity J qdot (eq. 14)", 3, "m/s"),
    f8("proxy", "surface proxy position", 3, "m"),
    f8("force", "force sent to the device, after safety", 3, "N"),
    f8("tau", "joint torques J^T F (eq. 19)", 3, "N m"),
    f8("f_ext", "a remote client's force added this tick, before safety", 3, "N"),
    f8("normal", "contact normal (zero out of contact)", 3),
    f8("depth", "penetration depth (zero out of contact)", unit="m"),
    i8("object", "index of the touched object, -1 for none"),
    i8("geometry", "tick whose proxy centred the cover in use; -1: the startup proxy, -2: none"),
    i8("buttons", "stylus button bits"),
    f8("manipulability", "abs(det J) (eq. 20)", unit="m^3"),
    f8("gimbal", "stylus gimbal angles, NaN unless the driver measures them", 3, "rad"),
    f8("orientation", "stylus orientation quaternion w, x, y, z; NaN unless measured", 4),
    i8("flags", "fault/safety bits, see omni_server.faults"),
    i8("period_error_ns", "tick start minus its deadline", unit="ns"),
    i8("compute_ns", "time from tick start to the end of its computation (0 when re-simulated)", unit="ns"),
)  # fmt: skip
#: Word offsets of the fields, folded by numba into the loop's writes (``T.q``).
T = TICK.at
TICK_DTYPE = TICK.dtype
WORDS = TICK.size
assert TICK_DTYPE.itemsize == 8 * WORDS  # every field of 8-byte words
LE_DTYPE = TICK_DTYPE.newbyteorder("<")
LITTLE_ENDIAN = sys.byteorder == "little"


#: The fields without which rows are no tick record; any other a file lacks reads as ``MISSING``.
REQUIRED = ("tick", "t_ns", "q", "flags")
#: What a field a recording does not hold reads as, by kind.
MISSING = {"f8": np.nan, "i8": -1}


def missing_fields(dtype: np.dtype) -> list[str]:
    """The fields of this version's record that rows of ``dtype`` lack, in record order."""
    return [f.name for f in TICK.fields if f.name not in dtype.names]


def as_record(rows: np.ndarray) -> np.ndarray:
    """Structured ``rows`` of any version's record as this version's (``TICK_DTYPE``): fields
    mapped by name, those ``rows`` lack (``missing_fields``) filled with ``MISSING``. Fields this
    version does not know are left out."""
    out = np.empty(len(rows), dtype=TICK_DTYPE)
    lacking = set(missing_fields(rows.dtype))
    for f in TICK.fields:
        out[f.name] = MISSING[f.kind] if f.name in lacking else rows[f.name]
    return out


def prefixed(records: np.ndarray, header: bytes) -> list[bytes]:
    """Each record as a message: ``header``, then the record's bytes, little-endian (how both the
    wire's state and a recording's tick message carry it)."""
    # The records are little-endian already on every machine but a big-endian one (3x faster).
    raw = (records if LITTLE_ENDIAN else records.astype(LE_DTYPE)).tobytes()
    size = TICK_DTYPE.itemsize
    return [header + raw[i * size : (i + 1) * size] for i in range(len(records))]


def describe() -> list[dict]:
    """The field table, for schemas embedded in recordings and the wire-format doc."""
    return [
        {"name": f.name, "type": f.kind, "count": f.count, "unit": f.unit, "offset": TICK_DTYPE.fields[f.name][1], "doc": f.doc}
        for f in TICK.fields
    ]
