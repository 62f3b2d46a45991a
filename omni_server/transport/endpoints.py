"""The zenoh bridge's info and command endpoints, served on zenoh's threads: ``info`` (a
queryable), ``force_feedback`` (put or get), ``cmd/scene`` and ``cmd/params`` (get, answered with
the result or the reason for refusing). Commands are refused unless ``[control] allow_remote``;
every payload is bounded (wire.MAX_BYTES) before anything copies or parses it.
"""

from __future__ import annotations

import math

from .. import commands
from ..config import shown
from ..rendering.safety import SP
from . import wire
from .host import BridgeHost
from .refusals import Refusals


class Endpoints:
    """The endpoints of ``server`` on ``session`` under ``key`` (session.keys); ``flags``: the
    wire flags of every answer (wire.FLAG_REPLAY for a replay); ``refusals`` counts what they refused."""

    def __init__(self, session, server: BridgeHost, key: dict, flags: int):
        self.session, self.server, self.key, self.flags = session, server, key, flags
        self.refusals = Refusals(server)
        self.loads = commands.SceneLoads(server.load_scene_text)
        self._declared = []

    def declare(self) -> None:
        """The liveliness token, info and the command endpoints."""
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
            query.reply_err(wire.to_json({"ok": False, "error": self.refusals.refuse(str(query.key_expr), error)}))
        query.drop()  # finalise now, so the client's get ends without waiting for its timeout

    def _quiet(self, payload, command) -> None:
        """Run a command from a put: there is nobody to answer, so a refusal is logged and counted."""
        try:
            command(payload)
        except Exception as e:
            self.refusals.refuse("a put", e)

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
