"""The tick record: one row per servo tick, a fixed numpy structured dtype.

Every field is 8 bytes, so the loop writes a record through two flat views of the same memory
(float64 and int64 columns) and the edge reads it back as this dtype. Units: SI, times in ns.
"""

from __future__ import annotations

import sys

import numpy as np

#: (name, kind, count, unit, meaning). ``kind`` is "i8" or "f8"; vectors are (x, y, z) or joints 1-3.
FIELDS = [
    ("tick", "i8", 1, "", "tick index since the loop started"),
    ("t_ns", "i8", 1, "ns", "CLOCK_MONOTONIC at the start of the tick"),
    ("q", "f8", 3, "rad", "joint angles theta1..theta3 (paper frame, theta3 absolute)"),
    ("qdot", "f8", 3, "rad/s", "joint velocities (filtered difference of q)"),
    ("x", "f8", 3, "m", "tip position, forward kinematics (eq. 2)"),
    ("xdot", "f8", 3, "m/s", "tip velocity J qdot (eq. 14)"),
    ("proxy", "f8", 3, "m", "surface proxy position"),
    ("force", "f8", 3, "N", "force sent to the device, after safety"),
    ("tau", "f8", 3, "N m", "joint torques J^T F (eq. 19)"),
    ("f_ext", "f8", 3, "N", "a remote client's force added this tick, before safety"),
    ("normal", "f8", 3, "", "contact normal (zero out of contact)"),
    ("depth", "f8", 1, "m", "penetration depth (zero out of contact)"),
    ("object", "i8", 1, "", "index of the touched object, -1 for none"),
    ("geometry", "i8", 1, "", "tick whose proxy centred the cover in use; -1: the startup proxy, -2: none"),
    ("buttons", "i8", 1, "", "stylus button bits"),
    ("manipulability", "f8", 1, "m^3", "abs(det J) (eq. 20)"),
    ("gimbal", "f8", 3, "rad", "stylus gimbal angles, NaN unless the driver measures them"),
    ("orientation", "f8", 4, "", "stylus orientation quaternion w, x, y, z; NaN unless measured"),
    ("flags", "i8", 1, "", "fault/safety bits, see omni_server.faults"),
    ("period_error_ns", "i8", 1, "ns", "tick start minus its deadline"),
    ("compute_ns", "i8", 1, "ns", "time from tick start to the end of its computation (0 when re-simulated)"),
]

TICK_DTYPE = np.dtype([(name, kind, (n,)) if n > 1 else (name, kind) for name, kind, n, _, _ in FIELDS])
assert TICK_DTYPE.itemsize % 8 == 0
WORDS = TICK_DTYPE.itemsize // 8
LE_DTYPE = TICK_DTYPE.newbyteorder("<")
LITTLE_ENDIAN = sys.byteorder == "little"


def prefixed(records: np.ndarray, header: bytes) -> list[bytes]:
    """Each record as a message: ``header``, then the record's bytes, little-endian (how both the
    wire's state and a recording's tick message carry it)."""
    # The records are little-endian already on every machine but a big-endian one (3x faster).
    raw = (records if LITTLE_ENDIAN else records.astype(LE_DTYPE)).tobytes()
    size = TICK_DTYPE.itemsize
    return [header + raw[i * size : (i + 1) * size] for i in range(len(records))]


def _columns() -> dict[str, int]:
    return {name: TICK_DTYPE.fields[name][1] // 8 for name, *_ in FIELDS}


COL = _columns()
# Column indices the loop writes, as module constants so numba folds them.
C_TICK, C_T, C_Q, C_QDOT, C_X, C_XDOT = COL["tick"], COL["t_ns"], COL["q"], COL["qdot"], COL["x"], COL["xdot"]
C_PROXY, C_FORCE, C_TAU, C_F_EXT = COL["proxy"], COL["force"], COL["tau"], COL["f_ext"]
C_NORMAL, C_DEPTH, C_OBJECT, C_GEOMETRY = COL["normal"], COL["depth"], COL["object"], COL["geometry"]
C_BUTTONS, C_MANIP, C_FLAGS = COL["buttons"], COL["manipulability"], COL["flags"]
C_GIMBAL, C_ORIENTATION = COL["gimbal"], COL["orientation"]
C_PERIOD_ERR, C_COMPUTE = COL["period_error_ns"], COL["compute_ns"]


def describe() -> list[dict]:
    """The field table, for schemas embedded in recordings and the wire-format doc."""
    return [
        {"name": name, "type": kind, "count": n, "unit": unit, "offset": TICK_DTYPE.fields[name][1], "doc": doc}
        for name, kind, n, unit, doc in FIELDS
    ]
