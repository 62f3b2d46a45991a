"""The server's zenoh side: an edge sink that publishes every tick, plus liveliness, info and commands.

Keys (``<prefix>/<device>/...``, mirroring the ROS Omni drivers): ``state`` (every tick, the full
record), ``joint_states`` and ``pose`` (every tick), ``button`` and ``contact`` (on change, JSON),
``stats`` (JSON, ``stats_hz``), ``alive`` (a liveliness token), ``info`` (a queryable). Commands,
refused unless ``[control] allow_remote``: ``force_feedback`` (put or get), ``cmd/scene`` and
``cmd/params`` (get, answered with the result or the reason for refusing).
"""

from __future__ import annotations

import logging
import math
import os
import time

import numpy as np
import zenoh

from .. import commands, faults
from ..config import ZenohConfig, clipped, shown
from ..errors import ConfigError, OmniError, describe
from ..notes import MAX_TEXT, Throttle
from ..rendering.safety import SP
from . import wire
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


class ZenohBridge:
    """Publishes the ticks of ``server`` (a ``Server``, or a replay) and serves its commands."""

    component = "zenoh transport"

    def __init__(self, server: BridgeHost, zc: ZenohConfig, *, replay: bool = False):
        self.server, self.zc = server, zc
        self.key = keys(zc)
        self.flags = wire.FLAG_REPLAY if replay else 0
        self.state_header = wire.state_header(self.flags)
        self.session = zenoh.open(session_config(zc, listen=True))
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
        self.rejected = 0
        self._log_throttle = Throttle(1.0)  # refusals reach stderr at most once a second
        self.loads = commands.SceneLoads(server.load_scene_text)
        self._declared = []

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Announce the device: the liveliness token, info, and the command endpoints."""
        s = self.session
        self._declared = [
            s.liveliness().declare_token(self.key["alive"]),
            s.declare_queryable(self.key["info"], self._on_info),
            s.declare_queryable(self.key["force_feedback"], lambda q: self._answer(q, self._force)),
            s.declare_subscriber(self.key["force_feedback"], lambda sample: self._quiet(sample.payload, self._force)),
            s.declare_queryable(self.key["cmd/scene"], self._on_scene),
            s.declare_queryable(self.key["cmd/params"], lambda q: self._answer(q, self._params)),
        ]

    def close(self) -> None:
        self.loads.close("the server is shutting down")  # answered while the session is still open
        for d in self._declared:
            d.undeclare()
        self._declared = []
        self.session.close()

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
            values = batch[field]
            if last is not None and values.min() == last == values.max():
                continue  # the common case, without building arrays
            prev = np.concatenate([[values[0] if last is None else last], values[:-1]])
            changed = np.flatnonzero(values != prev)
            if last is None:
                changed = np.concatenate([[0], changed])
            for i in changed:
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
            "rejected_commands": self.rejected,
            "replay": bool(self.flags),
        }))  # fmt: skip

    # -- info and commands (on zenoh's threads) ------------------------------------------------

    def info(self) -> dict:
        return {"wire_versions": wire.VERSIONS} | commands.info(self.server, self.key, bool(self.flags))

    def _on_info(self, query) -> None:
        query.reply(self.key["info"], wire.to_json(self.info()))
        query.drop()  # finalise now, so the client's get ends without waiting for its timeout

    def _answer(self, query, command) -> None:
        """Run a command from a get; reply with its result or the reason it was refused."""
        try:
            result = command(query.payload)
        except Exception as e:
            self._reply(query, None, e)
        else:
            self._reply(query, result, None)

    def _on_scene(self, query) -> None:
        """Queue a scene load from a get (``commands.SceneLoads``): it is answered once carried
        out or dropped, and zenoh's thread goes on at once to this client's next message."""
        try:
            text = self._scene_text(query.payload)
            self.loads.submit(text, "<remote scene>", self._wait_s(query), lambda result, error: self._reply(query, result, error))
        except Exception as e:
            self._reply(query, None, e)

    def _reply(self, query, result: dict | None, error: Exception | None) -> None:
        """Answer a get with ``result``, or with the reason ``error`` refused it."""
        if error is None:
            query.reply(query.key_expr, wire.to_json({"ok": True, **result}))
        else:
            query.reply_err(wire.to_json({"ok": False, "error": self._refusal(str(query.key_expr), error)}))
        query.drop()  # finalise now, so the client's get ends without waiting for its timeout

    def _quiet(self, payload, command) -> None:
        """Run a command from a put: there is nobody to answer, so a refusal is logged and counted."""
        try:
            command(payload)
        except Exception as e:
            self._refusal("a put", e)

    def _refusal(self, what: str, e: Exception) -> str:
        """The reason ``e`` refused a command (``what``), cut short, as its client is told it.
        It is counted, noted for the recording and logged, at most once a second (a flood of bad
        commands must not flood stderr, or block on it)."""
        if isinstance(e, (wire.WireError, OmniError)):
            reason, level, line = str(e), "warning", f"refused {what}: {e}"
        else:  # a bug in a command: answered and logged, never a traceback
            reason = f"internal error: {type(e).__name__}: {describe(e)}"
            level, line = "error", f"failed {what}: {reason}"
        self.rejected += 1
        self.server.note("refused", level, line)
        if (shown_line := self._log_throttle.text(time.monotonic_ns(), "refused", clipped(line, MAX_TEXT))) is not None:
            getattr(log, level)(shown_line)
        return clipped(reason, MAX_TEXT)

    def _payload(self, payload, name: str) -> bytes:
        """The payload of command ``name`` as bytes, once remote control is known to be allowed
        and the payload no larger than the command's bound (wire.MAX_BYTES): checked before
        anything copies, decodes or parses it."""
        if not self.server.config.control.allow_remote:
            raise wire.WireError("remote control is disabled ([control] allow_remote = false)")
        if payload is None:
            return b""
        if (size := len(payload)) > (limit := wire.MAX_BYTES[name]):
            raise wire.WireError(f"a {name} payload of {size} bytes exceeds the limit of {limit} bytes")
        return bytes(payload)

    def _force(self, payload) -> dict:
        force, ttl = wire.decode_force(self._payload(payload, "force_feedback"), float(self.server.safety[SP.max_force]),
                                       self.server.config.control.force_ttl_max)  # fmt: skip
        self.server.apply_force(force, ttl)
        return {"force": force.tolist(), "ttl": ttl}

    def _scene_text(self, payload) -> str:
        try:
            return self._payload(payload, "cmd/scene").decode("utf-8")
        except UnicodeDecodeError as e:
            raise wire.WireError(f"a scene is TOML text in UTF-8: {e}") from None

    @staticmethod
    def _wait_s(query) -> float:
        """How long the client waits for its scene (s): what its query says (``?timeout=S``), else
        wire.SCENE_WAIT_S. zenoh tells a queryable nothing of the client's own timeout."""
        said = query.parameters.get("timeout")
        if said is None:
            return wire.SCENE_WAIT_S
        try:
            wait_s = float(said)
        except ValueError:
            wait_s = math.nan
        if not wait_s > 0:
            raise wire.WireError(f"timeout must be a number of seconds above 0, got {shown(said)}")
        return wait_s

    def _params(self, payload) -> dict:
        body = wire.decode_json(self._payload(payload, "cmd/params"), "cmd/params")
        wire.check_fields(body, {"version", "max_force", "materials"})
        max_force = wire.number(body["max_force"], "max_force") if "max_force" in body else None
        materials = body.get("materials", {})
        if not isinstance(materials, dict):
            raise wire.WireError("materials must be an object of object name -> {stiffness, damping, static_friction, dynamic_friction}")
        return self.server.set_params(max_force=max_force, materials=materials)
