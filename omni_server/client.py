"""A client for a running omni_server (or a replay of one), over zenoh.

    from omni_server.client import Client

    with Client() as c:                      # tcp/127.0.0.1:7447, omni/omni0
        c.wait_alive(5.0)
        print(c.info()["device"])
        for record, replay in c.states():    # every tick, decoded (servo.record.TICK_DTYPE)
            print(record["x"], record["force"])
            break
        c.send_force([0.0, 0.5, 0.0], ttl=0.2)

Commands raise ``CommandRefused`` with the server's reason.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from typing import Iterator

import numpy as np
import zenoh

from .config import ZenohConfig
from .errors import OmniError
from .transport import wire
from .transport.session import keys, session_config


class CommandRefused(OmniError):
    """The server refused a command; the message is its reason."""

    exit_code = 6


class Client:
    """A remote client of one server: ``state()``/``states()`` read the published ticks,
    ``request`` asks a queryable (info, scene, params), ``force`` sends a force with its time to
    live. Connects to ``connect`` (or as ``config_file`` says) in client mode; use it as a
    context manager so the session closes."""

    def __init__(self, connect: str | None = "tcp/127.0.0.1:7447", prefix: str = "omni", device: str = "omni0",
                 zenoh_config: ZenohConfig | None = None, config_file: str = ""):  # fmt: skip
        """A session to the server at ``connect``; ``config_file``, a zenoh json5 file for the
        client's side of a secure profile (its login; ``connect``, if given, replaces its endpoints)."""
        zc = zenoh_config or ZenohConfig(prefix=prefix, device=device, connect=(connect,) if connect else (), listen=(),
                                         config_file=config_file)  # fmt: skip
        self.key = keys(zc)
        self.session = zenoh.open(session_config(zc, listen=False))
        self._latest: tuple[np.void, bool] | None = None
        self._latest_sub = None
        self._lock = threading.Lock()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.session.close()

    # -- state ---------------------------------------------------------------------------------

    def states(self, timeout: float | None = None, capacity: int = 1 << 16) -> Iterator[tuple[np.void, bool]]:
        """Every tick record from now on, with whether it comes from a replay. Stops after
        ``timeout`` s without a message (None: never)."""
        inbox: queue.Queue = queue.Queue(capacity)
        sub = self.session.declare_subscriber(self.key["state"], lambda sample: inbox.put(bytes(sample.payload)))
        try:
            while True:
                try:
                    payload = inbox.get(timeout=timeout)
                except queue.Empty:
                    return
                record, flags = wire.decode_state(payload)
                yield record, bool(flags & wire.FLAG_REPLAY)
        finally:
            sub.undeclare()

    def latest(self, timeout: float = 2.0) -> tuple[np.void, bool] | None:
        """The most recent tick record (subscribes on first use; waits up to ``timeout`` for one)."""
        if self._latest_sub is None:
            def keep(sample):
                with self._lock:
                    record, flags = wire.decode_state(bytes(sample.payload))
                    self._latest = (record, bool(flags & wire.FLAG_REPLAY))

            self._latest_sub = self.session.declare_subscriber(self.key["state"], keep)
        deadline = time.monotonic() + timeout
        while self._latest is None and time.monotonic() < deadline:
            time.sleep(0.001)
        with self._lock:
            return self._latest

    def wait_alive(self, timeout: float = 5.0) -> bool:
        """Whether the device's liveliness token appears within ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.alive():
                return True
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        replies = self.session.liveliness().get(self.key["alive"], timeout=1.0)
        return any(r.ok is not None for r in replies)

    def info(self, timeout: float = 2.0) -> dict:
        return self._get("info", None, timeout)

    # -- commands ------------------------------------------------------------------------------

    def send_force(self, force, ttl: float = 0.1, wait: bool = True) -> dict | None:
        """Add ``force`` (N) to the rendered force for ``ttl`` s. ``wait=False`` sends a plain put,
        for streaming at the servo rate (refusals are then only logged by the server)."""
        payload = wire.encode_force(np.asarray(force, dtype=float), float(ttl))
        if not wait:
            self.session.put(self.key["force_feedback"], payload)
            return None
        return self._get("force_feedback", payload)

    def load_scene(self, text: str, timeout: float = wire.SCENE_WAIT_S) -> dict:
        """Replace the server's scene with this TOML text; a load not carried out within
        ``timeout`` s is dropped by the server too."""
        return self._get("cmd/scene", text.encode("utf-8"), timeout=timeout, parameters=f"timeout={timeout:g}")

    def set_params(self, max_force: float | None = None, materials: dict | None = None) -> dict:
        """Lower the force limit and/or change materials, e.g. materials={"box": {"stiffness": 300}}."""
        body = {"version": wire.VERSIONS["cmd/params"]}
        if max_force is not None:
            body["max_force"] = max_force
        if materials:
            body["materials"] = materials
        return self._get("cmd/params", wire.to_json(body))

    def request(self, name: str, payload: bytes, timeout: float = 5.0) -> dict:
        """Send raw bytes to a command key and return the answer (for tools and tests)."""
        return self._get(name, payload, timeout)

    def _get(self, name: str, payload: bytes | None, timeout: float = 5.0, parameters: str = "") -> dict:
        selector = f"{self.key[name]}?{parameters}" if parameters else self.key[name]
        for reply in self.session.get(selector, payload=payload, timeout=timeout):  # the first answer will do
            if reply.ok is not None:
                return json.loads(bytes(reply.ok.payload))
            answer = json.loads(bytes(reply.err.payload))
            raise CommandRefused(answer.get("error", "refused"))
        raise CommandRefused(f"no answer on {self.key[name]} within {timeout} s (is the server running?)")

