"""The live Foxglove view: a run (or a replay) served over Foxglove's WebSocket protocol with
foxglove-sdk, in the recording's ROS 2 channels and types.

- ``/tf``, ``/<device>/joint_states``, ``pose``, ``wrench``, ``haptics`` (the arm, tip, proxy and
  force arrow): at ``display_hz``, from ``recording/display.py`` as in a recording;
- ``/<device>/scene``: the scene's meshes, on every scene change and again when a viewer
  subscribes (a viewer that connects late still sees them);
- ``/<device>/ticks``: every field of the record, one tick in ``rate / tick_hz``, for plots;
- ``/rosout``: start, faults rising and clearing, commands taken and refused.

It reads the ring on its own thread every ``1 / display_hz`` s (servo/edge.py ``Feeder``), so a
viewer costs the servo nothing and the zenoh subscribers one GIL-holding thread beside theirs.
Each viewer's queue is the SDK's, bounded (``message_backlog_size``, oldest data dropped first).
It takes no commands: no client publishing, no parameters, no services. It takes no login either,
so what anyone may cost it is bounded: the scene goes again at most once a second (``SceneLatch``),
and ``Gate`` holds the connections to ``[foxglove]``'s limits.
"""

from __future__ import annotations

import logging
import os
import socket
import stat
import struct
import threading
import time
from typing import NamedTuple

import foxglove
import numpy as np
from foxglove.websocket import ServerListener

from ..config import FoxgloveConfig
from ..errors import ConfigError, describe
from ..notes import Throttle
from ..recording import ticks
from ..recording.display import VIEWS, Display, channels, shown
from ..servo.clock import python_monotonic_ns
from .host import BridgeHost
from .view_front import ViewFront

log = logging.getLogger("omni_server.transport")

LOOPBACK = ("127.0.0.1", "localhost", "::1")
LINGER_S = 0.2
# The SDK (0.30) cannot send to one client from Python (its Client has no sink id), so a re-sent
# scene goes to every viewer, and each subscribe sent it to all: 150 subscribe/unsubscribe cycles
# queued 150 copies in every viewer that did not read (402 -> 1,276 MB). At most one a second now,
# and at most SCENE_BYTES_S of them a second, so churn costs each viewer's queue a few copies.
SCENE_RESEND_S = 1.0
SCENE_BYTES_S = 4e6
SWEEP_S = 0.5  # how often Gate looks at the connections
STOP_GRACE_S = 1.0  # what the SDK's stop may take before the connections left are ended


class OncePerSecond(logging.Filter):
    """Lets one record a second through, saying how many it held back: the SDK logs a line for
    each bad frame a client sends (``Received message for unknown channel``), and a client's
    flood must not flood stderr."""

    def __init__(self):
        super().__init__()
        self.throttle = Throttle(1.0)

    def filter(self, record: logging.LogRecord) -> bool:
        line = self.throttle.text(time.monotonic_ns(), "sdk", record.getMessage())
        record.msg, record.args = line, None
        return line is not None


def _quiet_sdk() -> None:
    """The SDK's log (logger ``foxglove`` and below) as one-line warnings, at most one a second."""
    sdk = logging.getLogger("foxglove")
    if not sdk.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("omni-server: warning: foxglove view: %(message)s"))
        handler.addFilter(OncePerSecond())
        sdk.addHandler(handler)
        sdk.propagate = False


class SceneLatch(ServerListener):
    """Asks a device's view for its scene again when a viewer subscribes to it; the view's thread
    sends it, at most once in SCENE_RESEND_S (the SDK's other callbacks keep their defaults:
    nothing)."""

    def __init__(self):
        self.views: list["FoxgloveView"] = []  # every device's view served here

    def on_subscribe(self, client, channel) -> None:
        for view in self.views:
            if channel.topic == view.scene_topic:
                view.scene_wanted = True


# struct tcp_info (linux/tcp.h, Linux >= 4.6): its size, where the fields read are, TCP_ESTABLISHED.
TCP_INFO_BYTES, ESTABLISHED = 160, 1
TCP_FIELDS = {"idle_ms": ("I", 44), "acked": ("Q", 120), "unsent": ("I", 144)}  # last_data_sent, bytes_acked, notsent_bytes


class Connection(NamedTuple):
    fd: int
    inode: int
    acked: int  # bytes the peer has acknowledged: 0 until the server answered its handshake
    unsent: int  # bytes queued for the peer that the kernel could not send yet
    idle_ms: int  # since data last went to the peer


def _socket_at(fd: int) -> socket.socket:
    """A socket object on a copy of ``fd``: closing it leaves the SDK's own descriptor alone."""
    copy = os.dup(fd)
    try:
        return socket.socket(fileno=copy)
    except OSError:
        os.close(copy)
        raise


def connections(port: int) -> list[Connection]:
    """This process's established TCP connections on local ``port``: the view's, as the SDK holds them."""
    found = []
    for name in os.listdir("/proc/self/fd"):
        fd = int(name)
        try:
            st = os.fstat(fd)
            if not stat.S_ISSOCK(st.st_mode):
                continue
            with _socket_at(fd) as s:
                if s.family not in (socket.AF_INET, socket.AF_INET6) or s.type != socket.SOCK_STREAM:
                    continue
                if s.getsockname()[1] != port:
                    continue
                info = s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, TCP_INFO_BYTES)
        except OSError:  # closed meanwhile
            continue
        if info[0] == ESTABLISHED:
            fields = {field: struct.unpack_from(kind, info, at)[0] for field, (kind, at) in TCP_FIELDS.items()}
            found.append(Connection(fd, st.st_ino, **fields))
    return found


def _shut(c: Connection) -> None:
    """Shut ``c`` down, never close it: the SDK owns the descriptor, sees the end and drops it."""
    try:
        with _socket_at(c.fd) as s:
            if os.fstat(s.fileno()).st_ino == c.inode:  # the fd was not closed and reused meanwhile
                s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


class Gate:
    """Holds the view's connections to ``[foxglove]``'s limits, which foxglove-sdk (0.30) has no
    option or hook for: it accepts every connection, waits for a handshake for ever (3,000 idle
    connections held 2,121 descriptors) and keeps a viewer that never reads. Every SWEEP_S it looks
    at the process's sockets on the view's port and shuts down those past a limit: connections
    without a handshake beyond ``max_clients`` (the oldest) or older than ``handshake_timeout_s``,
    viewers beyond ``max_clients`` (those longest without data), viewers with data waiting that
    took none for ``stall_timeout_s``."""

    def __init__(self, port: int, fc: FoxgloveConfig):
        self.port, self.fc = port, fc
        self.first_seen: dict[int, float] = {}  # socket inode -> monotonic s
        self._next = 0.0
        self._throttle = Throttle(1.0)

    def sweep(self, now: float) -> None:
        if now < self._next:
            return
        self._next = now + SWEEP_S
        fc, found = self.fc, connections(self.port)
        self.first_seen = {c.inode: self.first_seen.get(c.inode, now) for c in found}
        oldest_first = sorted(found, key=lambda c: (self.first_seen[c.inode], c.inode))
        waiting, viewers = [c for c in oldest_first if not c.acked], [c for c in oldest_first if c.acked]
        drop = {c: f"no handshake in {fc.handshake_timeout_s:g} s (foxglove.handshake_timeout_s)"
                for c in waiting if now - self.first_seen[c.inode] >= fc.handshake_timeout_s}  # fmt: skip
        drop |= {c: f"more than {fc.max_clients} in their handshake (foxglove.max_clients)" for c in waiting[: -fc.max_clients]}  # fmt: skip
        # Past the limit, the viewers that went longest without data go first: a viewer served
        # its subscriptions never waits long, so connections opened and left idle cannot lock it out.
        by_idle = sorted(viewers, key=lambda c: (-c.idle_ms, -self.first_seen[c.inode]))
        drop |= {c: f"{fc.max_clients} viewers already (foxglove.max_clients), and it had the longest without data"
                 for c in by_idle[: max(0, len(viewers) - fc.max_clients)]}  # fmt: skip
        drop |= {c: f"the viewer took no data for {fc.stall_timeout_s:g} s (foxglove.stall_timeout_s)"
                 for c in viewers if c.unsent and c.idle_ms >= fc.stall_timeout_s * 1e3}  # fmt: skip
        for c, why in drop.items():
            _shut(c)
            line = self._throttle.text(time.monotonic_ns(), why, f"the Foxglove view closed a connection: {why}")
            if line is not None:
                log.warning(line)


class ViewServer:
    """The WebSocket server of the view: foxglove-sdk's on a loopback port, behind the front on
    ``[foxglove]``'s address, with the Gate on its connections. Listens from construction, so a
    port in use is a ConfigError before the servo starts."""

    def __init__(self, device: str, fc: FoxgloveConfig):
        if fc.host not in LOOPBACK:
            log.warning("the Foxglove view listens on %s: anyone who reaches it watches the device", fc.host)
        _quiet_sdk()
        self.context, self.latch = foxglove.Context(), SceneLatch()
        try:  # the front takes the view's port; the SDK serves it from a loopback port of its own
            self.front = ViewFront(fc.host, fc.port)
        except OSError as e:
            raise ConfigError("config", "foxglove.port", f"cannot serve the Foxglove view on {fc.host}:{fc.port}: {describe(e)}") from None
        try:
            self.server = foxglove.start_server(name=f"omni_server {device}", host="127.0.0.1", port=0, context=self.context,
                                                server_listener=self.latch)  # fmt: skip
        except Exception as e:  # the SDK raises RuntimeError with the OS's reason
            self.front.close()
            raise ConfigError("config", "foxglove.port", f"cannot serve the Foxglove view: {describe(e)}") from None
        # Kept as a number: the SDK's server object is borrowed by its stop, and a read of its
        # port meanwhile raised "Already mutably borrowed".
        self.sdk_port = self.server.port
        self.front.start(self.sdk_port)
        self.port = self.front.port
        self.gate = Gate(self.sdk_port, fc)

    def close(self) -> None:
        time.sleep(LINGER_S)  # the SDK sends from its own threads: let the run's last messages (its shutdown) go first
        # The SDK's stop waits for every connection to end, one still in its handshake too: for
        # ever, so one idle TCP connection held `run` after SIGTERM. What lingers is ended here.
        stopping = threading.Thread(target=self.server.stop, name="omni-view-stop", daemon=True)
        stopping.start()
        stopping.join(STOP_GRACE_S)
        while stopping.is_alive():
            for c in connections(self.sdk_port):
                _shut(c)
            stopping.join(SWEEP_S / 5)
        self.front.close()


class FoxgloveView:
    """Serves ``host`` (a ``Server`` or a ``Playback``) to Foxglove, on the ``ViewServer`` of
    ``host.view_server``, or on one of its own put there: the devices of one server share the
    first's, so one address shows them all, each under its own topics."""

    component = "foxglove view"

    def __init__(self, host: BridgeHost, fc: FoxgloveConfig):
        self.host = host
        device = host.config.zenoh.device
        how = shown(host.config, host.several)
        self.display = Display(how.arm, host.clock_offset_ns, fc.display_hz, how.frames, how.label)
        self.every = max(1, round(1e9 / host.period_ns / fc.tick_hz))  # ticks per tick message
        self.feeder = None  # set by the Feeder that runs this
        self._throttle = Throttle()
        self._notes = None
        self.scene_message: bytes | None = None  # the latest, for each new subscriber
        self.scene_wanted = False  # a viewer subscribed to it since it last went
        self._scene_due = 0.0  # monotonic s: the scene may go again from then
        # The devices of one server share the first one's WebSocket server: one address shows them all.
        self.owns_server = host.view_server is None
        if self.owns_server:
            host.view_server = ViewServer(device, fc)
        served = self.served = host.view_server
        self.context, self.port, self.gate = served.context, served.port, served.gate
        served.latch.views.append(self)
        self.channels = {channel: foxglove.Channel(topic, message_encoding=ticks.MESSAGE_ENCODING, context=self.context,
                                                   schema=foxglove.Schema(name=typename, encoding=ticks.SCHEMA_ENCODING, data=definition))
                         for channel, (topic, typename, definition) in channels(device).items()}  # fmt: skip
        self.scene_topic = self.channels["scene"].topic()

    # -- lifecycle (the Feeder's start and close) ----------------------------------------------

    def start(self) -> None:
        now = python_monotonic_ns()
        self._show_scene(now, self.host.scene)
        self._notes = self.host.notes.reader()
        self._put(*self.display.log(now, "info", f"viewing: scene {self.host.scene.name!r}, {1e9 / self.host.period_ns:g} Hz"))

    def close(self) -> None:
        if self._notes is not None:
            self.host.notes.leave(self._notes)
        if self.owns_server:  # the last to close: the other devices' views close before it
            self.served.close()
            self.host.view_server = None

    # -- publishing (on the Feeder's thread) ---------------------------------------------------

    def __call__(self, batch: np.ndarray) -> None:
        now = time.monotonic()
        self.gate.sweep(now)
        if self.scene_wanted and now >= self._scene_due:
            self._send_scene(python_monotonic_ns())
        # What nobody subscribes to is not built: a view served to nobody costs the fault logs.
        watched = any(self.channels[c].has_sinks() for c in VIEWS)
        for message in self.display.messages(batch, views=watched):
            self._put(*message)
        channel = self.channels["ticks"]
        if channel.has_sinks():
            kept = batch[batch["tick"] % self.every == 0]
            for t_ns, data in zip(kept["t_ns"].tolist(), ticks.payloads(kept)):
                channel.log(data, log_time=t_ns + self.display.offset)
        while self._notes:
            t_ns, kind, level, text, data = self._notes.popleft()
            if kind == "scene" and data is not None:
                self._show_scene(t_ns, data["scene"])
            if (line := self._throttle.text(t_ns, kind, text)) is not None:
                self._put(*self.display.log(t_ns, level, line))

    def _show_scene(self, t_ns: int, scene) -> None:
        _, _, self.scene_message = self.display.scene(t_ns, scene)
        self._send_scene(t_ns)

    def _send_scene(self, t_ns: int) -> None:
        self.scene_wanted = False  # first: a viewer whose subscribe this clears is a sink already
        self._put("scene", t_ns, self.scene_message)
        self._scene_due = time.monotonic() + max(SCENE_RESEND_S, len(self.scene_message) / SCENE_BYTES_S)

    def _put(self, channel: str, t_ns: int, data: bytes) -> None:
        self.channels[channel].log(data, log_time=t_ns + self.display.offset)
