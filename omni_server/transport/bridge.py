"""The server's zenoh side: an edge sink that publishes every tick, plus liveliness, info and
commands (``endpoints.py``).

Keys (``<prefix>/<device>/...``, mirroring the ROS Omni drivers): ``state`` (every tick, the full
record), ``joint_states`` and ``pose`` (every tick), ``button`` and ``contact`` (on change, JSON),
``stats`` (JSON, ``stats_hz``), ``alive`` (a liveliness token), ``info`` (a queryable). Commands,
refused unless ``[control] allow_remote``: ``force_feedback`` (put or get), ``cmd/scene`` and
``cmd/params`` (get, answered with the result or the reason for refusing).
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import zenoh

from .. import faults
from ..config import ZenohConfig
from ..errors import ConfigError
from . import wire
from .endpoints import Endpoints
from .host import BridgeHost
from .session import exposed_without_login, keys, session_config, zenoh_reason

log = logging.getLogger("omni_server.transport")

def open_bridge(server, zc: ZenohConfig, *, replay: bool = False) -> "ZenohBridge":
    """A bridge for ``server``; a zenoh config or endpoint that cannot be used (a port in use, a
    bad locator, an unreadable json5 file) is a ConfigError naming it. Listening beyond this
    machine with no login is allowed, with a warning: anyone who reaches it can speak for the device."""
    open_to = exposed_without_login(session_config(zc, listen=True))
    if open_to:
        log.warning("zenoh listens on %s with no login: anyone who reaches it can read the device, and command it if "
                    "[control] allow_remote is on; see docs/security.md for the secure profile", ", ".join(open_to))  # fmt: skip
    try:
        return ZenohBridge(server, zc, replay=replay)
    except zenoh.ZError as e:
        key = "zenoh.config_file" if zc.config_file else "zenoh.listen"
        raise ConfigError("config", key, f"zenoh could not open a session: {zenoh_reason(e)}") from None


def changed_at(values: np.ndarray, last: int | None) -> np.ndarray:
    """Where ``values`` differ from the value before (``last`` before the first; None: the first
    is a change). Found with numpy, as changes are rare."""
    if last is not None and values.min() == last == values.max():
        return np.zeros(0, dtype=np.int64)  # the common case, without building arrays
    prev = np.concatenate([[values[0] if last is None else last], values[:-1]])
    changed = np.flatnonzero(values != prev)
    return np.concatenate([[0], changed]) if last is None else changed


class ZenohBridge:
    """Publishes the ticks of ``server`` (a ``Server``, or a replay) and serves its commands."""

    component = "zenoh transport"

    def __init__(self, server: BridgeHost, zc: ZenohConfig, *, replay: bool = False):
        self.server, self.zc = server, zc
        self.key = keys(zc)
        self.flags = wire.FLAG_REPLAY if replay else 0
        self.state_header = wire.state_header(self.flags)
        # The devices of one server share the first one's session: one endpoint serves them all.
        self.own_session = server.zenoh_session is None
        if self.own_session:
            server.zenoh_session = zenoh.open(session_config(zc, listen=True))
        self.session = server.zenoh_session
        # express: send each message at once rather than batch it (latency). BLOCK: every
        # subscriber that keeps up gets every tick; one that cannot holds up only this bridge's
        # feeder thread, never the servo, the recorder or the statistics, and what the feeder
        # then misses of the ring is counted (``dropped_by``).
        self.pubs = {name: self.session.declare_publisher(self.key[name], express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                     for name in ("state", "joint_states", "pose", "button", "contact", "stats")}  # fmt: skip
        self.feeder = None  # the server's Feeder sets itself here; its reader counts what this missed
        self._last_buttons: int | None = None
        self._last_object: int | None = None
        self._next_stats = 0.0
        self._window: list[np.ndarray] = []
        self.endpoints = Endpoints(self.session, server, self.key, self.flags)

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Announce the device: the liveliness token, info, and the command endpoints."""
        self.endpoints.declare()

    def close(self) -> None:
        self.endpoints.close()
        if self.own_session:
            self.session.close()
            self.server.zenoh_session = None

    def info(self) -> dict:
        return self.endpoints.info()

    # -- publishing (on the feeder's thread) ---------------------------------------------------

    def __call__(self, batch: np.ndarray) -> None:
        for payload in wire.state_payloads(batch, self.state_header):  # the state first: its latency is measured
            self.pubs["state"].put(payload)
        os.sched_yield()  # let zenoh's sender, and a subscriber on this CPU, run before the rest
        for name, msgs in (("joint_states", wire.joints(batch, self.flags)), ("pose", wire.poses(batch, self.flags))):
            pub, raw, size = self.pubs[name], msgs.tobytes(), msgs.dtype.itemsize  # zenoh takes bytes, not views
            for i in range(len(msgs)):
                pub.put(raw[i * size : (i + 1) * size])
        self._changes(batch)
        self._window.append((batch["t_ns"], batch["period_error_ns"], batch["flags"], batch["force"]))  # views, joined in _stats
        now = time.monotonic()
        if now >= self._next_stats:
            self._next_stats = now + 1.0 / self.zc.stats_hz
            self._stats()

    def _changes(self, batch: np.ndarray) -> None:
        """Publish button and contact changes (found with numpy; they are rare)."""
        for field, last, topic in (("buttons", self._last_buttons, "button"), ("object", self._last_object, "contact")):
            for i in changed_at(batch[field], last):
                self.pubs[topic].put(wire.to_json(self._change_message(topic, batch[i])))
        self._last_buttons, self._last_object = int(batch["buttons"][-1]), int(batch["object"][-1])

    def _change_message(self, topic: str, rec) -> dict:
        head = {"tick": int(rec["tick"]), "t_ns": int(rec["t_ns"]), "replay": bool(self.flags)}
        if topic == "button":
            return head | {"buttons": int(rec["buttons"])}
        return head | {"object": self._object_name(int(rec["object"])), "point": rec["proxy"].tolist(),
                       "normal": rec["normal"].tolist(), "force": rec["force"].tolist()}  # fmt: skip

    def _object_name(self, obj: int):
        objects = self.server.scene.objects
        return objects[obj].name if 0 <= obj < len(objects) else None

    def _stats(self) -> None:
        # Plain columns, joined once here: joining the window's structured rows took 0.5 ms, in
        # the feeder's time between two ticks, ten times a second.
        t_ns, errors, flags, force = (np.concatenate(column) for column in zip(*self._window)) if self._window else [()] * 4
        self._window = []
        if len(t_ns) < 2:
            return
        period = self.server.period_ns
        span = (int(t_ns[-1]) - int(t_ns[0])) * 1e-9
        self.pubs["stats"].put(wire.to_json({
            "rate_hz": (len(t_ns) - 1) / span if span > 0 else 0.0,
            "jitter_p99_us": float(np.percentile(np.abs(errors), 99)) / 1e3,
            "overruns": int(np.count_nonzero(errors > period)),
            "dropped": int(self.server.dropped_records),
            "transport_dropped": int(self.feeder.missed) if self.feeder else 0,
            "faults": faults.describe(int(np.bitwise_or.reduce(flags))),
            "max_force_n": float(np.sqrt(np.einsum("ij,ij->i", force, force).max())),
            "rejected_commands": self.endpoints.refusals.count,
            "replay": bool(self.flags),
        }))  # fmt: skip
