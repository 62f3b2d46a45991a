"""The remote teleoperation link: each tick's sample to the peer, and the peer's into the loop.

Each side of a remote pair (``[teleop] role``) publishes its device's sample every tick on
``<prefix>/<device>/teleop`` and subscribes to its peer's, ``<prefix>/<peer>/teleop``, over a zenoh
session of the link's own (``[teleop] mode``, ``listen``, ``connect``), so a scene load or a
large command on the server's own session never queues in front of it. The message is fixed
binary (``MESSAGE``; docs/wire-format.md, "Teleoperation samples"). What comes in is checked
(size, magic, version, the peer's role, finite numbers), and a sample older than the last one
taken is dropped, so a reordered or repeated one never moves the peer back; what passes goes to
the loop through the server's ``link`` (rendering/coupling.py PEER, under its lock).
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import threading
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import zenoh

from .. import faults
from ..config import TeleopConfig
from ..errors import ConfigError
from ..rendering.coupling import CS, INBOX, IN_USE, MASTER, PEER_DOWN, PEER_ENGAGED, PS, ROLES, SLAVE
from ..rendering.tdpa import PT
from ..servo.clock import python_monotonic_ns
from .session import exposed_without_login, session_config, zenoh_reason

log = logging.getLogger("omni_server.transport")

MAGIC, VERSION = b"OMTL", 1
#: magic, version, role, flags, session, seq, t_ns, buttons, x, v, offset, f_env, f_coupling,
#: f_sent, e_in, e_out, e_peer, peer_seq, peer_t_ns (docs/wire-format.md).
MESSAGE = struct.Struct("<4sBBHQqqq18d3dqq")
#: The sender is clutched (informational; the peer reads the clutch from the buttons).
CLUTCHED = 4
#: What a sample's flags may hold.
FLAGS = PEER_ENGAGED | PEER_DOWN | CLUTCHED
#: A sender's device is down when a fault zeroed its force or it is stopping.
DOWN_FLAGS = faults.ZEROING | faults.SHUTDOWN


class Sample(NamedTuple):
    """One decoded message: the sender's tick and state, in SI units."""

    role: int
    flags: int
    session: int
    seq: int
    t_ns: int
    buttons: int
    x: tuple
    v: tuple
    offset: tuple
    f_env: tuple
    f_coupling: tuple
    f_sent: tuple
    e_in: float
    e_out: float
    e_peer: float
    peer_seq: int
    peer_t_ns: int


def encode(sample: Sample) -> bytes:
    return MESSAGE.pack(MAGIC, VERSION, sample.role, sample.flags, sample.session, sample.seq, sample.t_ns, sample.buttons,
                        *sample.x, *sample.v, *sample.offset, *sample.f_env, *sample.f_coupling, *sample.f_sent,
                        sample.e_in, sample.e_out, sample.e_peer, sample.peer_seq, sample.peer_t_ns)  # fmt: skip


def decode(payload: bytes) -> Sample:
    """The sample in ``payload``; ValueError saying what is wrong with it."""
    if len(payload) != MESSAGE.size:
        raise ValueError(f"{len(payload)} bytes, not {MESSAGE.size}")
    magic, version, role, flags, session, seq, t_ns, buttons, *v = MESSAGE.unpack(payload)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"not a version-{VERSION} teleoperation sample (magic {magic!r}, version {version})")
    if role not in (MASTER, SLAVE) or flags & ~FLAGS or seq < 0:
        raise ValueError(f"role {role}, flags {flags}, seq {seq}")
    floats, (peer_seq, peer_t_ns) = v[:21], v[21:]
    if not all(math.isfinite(f) for f in floats):
        raise ValueError("a value is not finite")
    vec = [tuple(floats[i : i + 3]) for i in range(0, 18, 3)]
    return Sample(role, flags, session, seq, t_ns, buttons, *vec, *floats[18:21], peer_seq, peer_t_ns)


def take(link, sample: Sample, received_ns: int, epoch: int) -> None:
    """Write ``sample`` into ``link``'s INBOX under its lock (the loop copies it whole, or not)."""
    i8, f8 = link.i8, link.f8
    i8[INBOX, PS.lock] += 1
    i8[INBOX, PS.seq], i8[INBOX, PS.t_ns], i8[INBOX, PS.received_ns] = sample.seq, sample.t_ns, received_ns
    i8[INBOX, PS.buttons], i8[INBOX, PS.flags], i8[INBOX, PS.epoch] = sample.buttons, sample.flags & (PEER_ENGAGED | PEER_DOWN), epoch
    f8[INBOX, PS.x : PS.x + 3], f8[INBOX, PS.v : PS.v + 3] = sample.x, sample.v
    f8[INBOX, PS.offset : PS.offset + 3], f8[INBOX, PS.f_env : PS.f_env + 3] = sample.offset, sample.f_env
    f8[INBOX, PS.e_in], f8[INBOX, PS.e_out] = sample.e_in, sample.e_out
    i8[INBOX, PS.lock] += 1


#: A link that dies is tried again this soon, then a little less often, up to the most (zenoh's
#: defaults, 1 s to 4 s, left a pair apart for seconds after the network came back).
RETRY = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}


def link_session_config(server, tc: TeleopConfig) -> zenoh.Config:
    """The link's own session: the server's zenoh settings (limits) with the link's endpoints."""
    zc = replace(server.config.zenoh, config_file="", mode=tc.mode, listen=tc.listen, connect=tc.connect, multicast_scouting=False)
    conf = session_config(zc, listen=True)
    conf.insert_json5("connect/retry", json.dumps(RETRY))
    return conf


class TeleopLink:
    """A sink (fed every tick) that sends this side's samples and takes the peer's."""

    component = "teleop link"

    def __init__(self, server, tc: TeleopConfig):
        self.server, self.tc = server, tc
        self.role, self.peer_role = ROLES[tc.role], SLAVE if tc.role == "master" else MASTER
        prefix = server.config.zenoh.prefix
        self.key, self.peer_key = f"{prefix}/{server.config.zenoh.device}/teleop", f"{prefix}/{tc.peer}/teleop"
        self.session_id = int.from_bytes(os.urandom(8), "little")
        self.sent = self.received = self.late = self.refused = 0
        self.refusal = ""  # the last refused sample's reason
        self._peer_session, self._last_seq, self._epoch = None, -1, 0
        self._lock = threading.Lock()  # zenoh may call back on several threads
        conf = link_session_config(server, tc)
        open_to = exposed_without_login(conf)
        if open_to:
            log.warning("the teleoperation link listens on %s with no login: anyone who reaches it can move this side's device "
                        "(docs/security.md)", ", ".join(open_to))  # fmt: skip
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            key = "teleop.listen" if tc.listen else "teleop.connect"
            raise ConfigError("config", key, f"zenoh could not open the teleoperation link: {zenoh_reason(e)}") from None
        self.publisher = None
        self.subscriber = None

    def start(self) -> None:
        self.publisher = self.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP,
                                                        priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)  # fmt: skip
        self.subscriber = self.session.declare_subscriber(self.peer_key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        received_ns = python_monotonic_ns()
        try:
            s = decode(sample.payload.to_bytes())
            if s.role != self.peer_role:
                raise ValueError(f"from a {'master' if s.role == MASTER else 'slave'}, and this side is one too")
        except ValueError as e:
            self.refused += 1
            self.refusal = str(e)
            return
        with self._lock:
            if s.session != self._peer_session:  # a new peer (restarted): its ticks count from zero
                self._peer_session, self._last_seq = s.session, -1
                self._epoch += 1
            if s.seq <= self._last_seq:
                self.late += 1
                return
            self._last_seq = s.seq
            take(self.server.link, s, received_ns, self._epoch)
            self.received += 1

    def __call__(self, batch: np.ndarray) -> None:
        r = batch[-1]  # the freshest tick: the peer wants the state, not the history
        state, in_use = self.server.coupling_state, self.server.link.i8[IN_USE]
        flags = (PEER_ENGAGED if state[CS.engaged] else 0) | (PEER_DOWN if r["flags"] & DOWN_FLAGS else 0)
        flags |= CLUTCHED if state[CS.clutched] else 0
        f_env = r["force"] - r["f_ext"]  # what the scene pushed with, after safety
        sample = Sample(self.role, flags, self.session_id, int(r["tick"]), int(r["t_ns"]), int(r["buttons"]), tuple(r["x"]),
                        tuple(r["xdot"]), tuple(state[CS.offset : CS.offset + 3]), tuple(f_env), tuple(state[CS.force : CS.force + 3]),
                        tuple(r["force"]), float(state[CS.port + PT.e_in]), float(state[CS.port + PT.e_out]), float(state[CS.e_peer]), int(in_use[PS.seq]),
                        int(in_use[PS.t_ns]))  # fmt: skip
        self.publisher.put(encode(sample))
        self.sent += 1

    def close(self) -> None:
        for part in (self.subscriber, self.publisher):
            if part is not None:
                part.undeclare()
        self.session.close()

    def report(self) -> dict:
        """The link's part of the run's summary."""
        state = self.server.coupling_state
        out = {"key": self.key, "peer": self.peer_key, "sent": self.sent, "received": self.received, "late": self.late,
               "refused": self.refused, "tdpa": self.tc.tdpa, "energy_in_J": float(state[CS.port + PT.e_in]),
               "energy_out_J": float(state[CS.port + PT.e_out]),
               "observer_min_J": float(state[CS.w_min]) if np.isfinite(state[CS.w_min]) else None}  # fmt: skip
        return out | ({"last_refusal": self.refusal} if self.refused else {})
