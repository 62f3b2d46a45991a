"""The wire format (docs/wire-format.md): little-endian fixed layouts for the high-rate topics, JSON
for the low-rate ones. Every binary message starts with an 8-byte header: a 4-byte magic naming
the message, the format version (u16) and flags (u16).
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

from ..bounded import excess
from ..config import clipped, shown
from ..servo.record import LE_DTYPE, prefixed

#: Each message's own format version, by topic: a change to one message moves its version only,
#: so a client of the others goes on. state 2: the record gained f_ext, geometry, gimbal and
#: orientation (every message went to 2 with it, when one version served all).
VERSIONS = {"state": 2, "joint_states": 2, "pose": 2, "force_feedback": 2, "cmd/params": 2}
HEADER = struct.Struct("<4sHH")
FLAG_REPLAY = 1  # the message comes from a recording being replayed, not a live device
FLAG_ORIENTATION = 2  # pose: the quaternion and gimbal angles are measured

MAGIC_STATE = b"OMNS"
MAGIC_JOINTS = b"OMNJ"
MAGIC_POSE = b"OMNP"
MAGIC_FORCE = b"OMNF"
#: The topic of each binary message, by its magic.
TOPIC_OF = {MAGIC_STATE: "state", MAGIC_JOINTS: "joint_states", MAGIC_POSE: "pose", MAGIC_FORCE: "force_feedback"}

STATE = np.dtype([("magic", "S4"), ("version", "<u2"), ("flags", "<u2"), ("record", LE_DTYPE)])
JOINTS = np.dtype([("magic", "S4"), ("version", "<u2"), ("flags", "<u2"), ("tick", "<i8"), ("t_ns", "<i8"),
                   ("q", "<f8", (3,)), ("qdot", "<f8", (3,)), ("tau", "<f8", (3,))])  # fmt: skip
POSE = np.dtype([("magic", "S4"), ("version", "<u2"), ("flags", "<u2"), ("tick", "<i8"), ("t_ns", "<i8"),
                 ("position", "<f8", (3,)), ("orientation", "<f8", (4,)), ("gimbal", "<f8", (3,))])  # fmt: skip
FORCE = np.dtype([("magic", "S4"), ("version", "<u2"), ("flags", "<u2"), ("force", "<f8", (3,)), ("ttl", "<f8")])

#: How long a remote scene's client waits for its answer (s), unless its query says
#: (``cmd/scene?timeout=S``); omni_server.client waits this long. A load not carried out by then
#: is dropped (commands.SceneLoads): its client has been told Timeout, and a scene swapped in
#: under nobody's command would surprise the hand on the device.
SCENE_WAIT_S = 30.0

#: The largest payload of each command (bytes), refused before anything decodes or parses it:
#: checking and parsing a 1 MB command held the GIL for 90 ms, longer than the scene thread may
#: go silent. A force is 40 bytes binary, about 100 as JSON; the largest shipped scene is 5 kB.
MAX_BYTES = {"force_feedback": 512, "cmd/params": 64 << 10, "cmd/scene": 64 << 10}


class WireError(ValueError):
    """A payload that is not a valid message: the reason is the message."""


def header_ok(payload: bytes, magic: bytes, dtype: np.dtype) -> np.void:
    if len(payload) != dtype.itemsize:
        raise WireError(f"expected {dtype.itemsize} bytes, got {len(payload)}")
    msg = np.frombuffer(payload, dtype=dtype, count=1)[0]
    if msg["magic"] != magic:
        raise WireError(f"expected magic {magic!r}, got {bytes(msg['magic'])!r}")
    if msg["version"] != (version := VERSIONS[TOPIC_OF[magic]]):
        raise WireError(f"unsupported {TOPIC_OF[magic]} version {int(msg['version'])} (this side speaks {version})")
    return msg


def batch(records: np.ndarray, dtype: np.dtype, magic: bytes, flags: int) -> np.ndarray:
    """An array of ``dtype`` messages with their headers filled, one per record."""
    out = np.zeros(len(records), dtype=dtype)
    out["magic"], out["version"], out["flags"] = magic, VERSIONS[TOPIC_OF[magic]], flags
    return out


def state_header(flags: int = 0) -> bytes:
    """The bytes of a ``state`` message before its record."""
    return batch(np.zeros(1), STATE, MAGIC_STATE, flags).tobytes()[: STATE.fields["record"][1]]


def state_payloads(records: np.ndarray, header: bytes) -> list[bytes]:
    """One ``state`` message per record, as bytes: the ``header`` (state_header), then the record
    as it is."""
    return prefixed(records, header)


def states(records: np.ndarray, flags: int = 0) -> np.ndarray:
    out = batch(records, STATE, MAGIC_STATE, flags)
    out["record"] = records
    return out


def joints(records: np.ndarray, flags: int = 0) -> np.ndarray:
    out = batch(records, JOINTS, MAGIC_JOINTS, flags)
    for name in ("tick", "t_ns", "q", "qdot", "tau"):
        out[name] = records[name]
    return out


def poses(records: np.ndarray, flags: int = 0) -> np.ndarray:
    """Tip positions, with the stylus orientation and gimbal angles where the driver measures
    them (header flag bit 1; NaN otherwise)."""
    out = batch(records, POSE, MAGIC_POSE, flags)
    out["tick"], out["t_ns"], out["position"] = records["tick"], records["t_ns"], records["x"]
    out["orientation"], out["gimbal"] = records["orientation"], records["gimbal"]
    measured = np.isfinite(records["orientation"]).all(axis=1)
    out["flags"] |= np.where(measured, FLAG_ORIENTATION, 0).astype(out["flags"].dtype)
    return out


def decode_state(payload: bytes) -> tuple[np.void, int]:
    """(tick record, header flags) from a ``state`` message."""
    msg = header_ok(payload, MAGIC_STATE, STATE)
    return msg["record"], int(msg["flags"])


def encode_force(force, ttl: float) -> bytes:
    msg = np.zeros(1, dtype=FORCE)
    msg["magic"], msg["version"], msg["force"], msg["ttl"] = MAGIC_FORCE, VERSIONS["force_feedback"], force, ttl
    return msg.tobytes()


def decode_force(payload: bytes, max_force: float, max_ttl: float) -> tuple[np.ndarray, float]:
    """A force command, binary (FORCE) or JSON {"version": 2, "force": [fx, fy, fz], "ttl": s}."""
    if payload[:4] == MAGIC_FORCE:
        msg = header_ok(payload, MAGIC_FORCE, FORCE)
        if int(msg["flags"]) != 0:
            raise WireError(f"a force command has no flags, got {int(msg['flags']):#x}")
        force, ttl = np.array(msg["force"], dtype=float), float(msg["ttl"])
    else:
        body = decode_json(payload, "force_feedback")
        check_fields(body, {"version", "force", "ttl"}, {"force"})
        force, ttl = np.array(vector(body["force"], "force"), dtype=float), number(body.get("ttl", max_ttl), "ttl")
    checked_force(force, max_force)
    if not 0.0 < ttl <= max_ttl:
        raise WireError(f"ttl must be in (0, {max_ttl}] s, got {ttl}")
    return force, ttl


def checked_force(force: np.ndarray, max_force: float) -> np.ndarray:
    """A remote force (3,) N: finite, and no larger than the limit in force (N)."""
    if not np.all(np.isfinite(force)):
        raise WireError("force must be finite")
    if np.linalg.norm(force) > max_force:
        raise WireError(f"|force| = {np.linalg.norm(force):.4g} N exceeds the device limit {max_force} N")
    return force


# --- JSON ------------------------------------------------------------------------------------


def decode_json(payload: bytes, topic: str) -> dict:
    """A JSON object of command ``topic``, its "version" (if given) that command's."""
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as e:
        raise WireError(f"not a JSON message: {e}") from None
    if (why := excess(text)) is not None:
        raise WireError(f"not accepted as a JSON message: {why}")
    try:
        body = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise WireError(f"not a JSON message: {e}") from None
    if not isinstance(body, dict):
        raise WireError("expected a JSON object")
    if body.get("version", version := VERSIONS[topic]) != version:
        raise WireError(f"unsupported {topic} version {shown(body.get('version'))} (this server speaks {version})")
    return body


def _no_constants(name: str):
    raise WireError(f"{name} is not a number")


def check_fields(body: dict, allowed: set[str], required: set[str] = frozenset()) -> None:
    unknown = set(body) - allowed
    if unknown:
        raise WireError(f"unknown field(s) {clipped(', '.join(sorted(unknown)))} (expected: {', '.join(sorted(allowed))})")
    missing = required - set(body)
    if missing:
        raise WireError(f"missing field(s) {', '.join(sorted(missing))}")


def number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise WireError(f"{name} must be a finite number, got {shown(value)}")
    return float(value)


def vector(value, name: str, n: int = 3) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise WireError(f"{name} must be a list of {n} numbers, got {shown(value)}")
    return [number(v, name) for v in value]


def to_json(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()
