"""Several devices in one server: a ``Server`` per device, one servo loop for all of them.

Each device keeps everything a single device has: its driver, scene thread, ring, edge,
statistics, limits and commands, and its zenoh keys under its own name
(``omni/<name>/...``). The first device's server leads. Its servo thread runs
``servo/loop.py run_rig`` over every device's loop arguments, in its one place (its CPU, its
scheduling, its keeper). The others follow: they open their devices and start their threads
before the leader's loop starts, and never start a loop of their own. The zenoh bridges share
the leader's session and the Foxglove views its WebSocket server, so one endpoint and one
address serve every device; each ROS 2 node is a session of its own, in the device's namespace.

``Rig`` offers what ``cli.run_in_foreground`` uses of a server (start, wait, stop, the first
device's control words and statistics, failures), so ``run`` runs one device or several the
same way.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .config import Config, DeviceEntry, TeleopConfig
from .errors import ConfigError, OmniError
from .server import Server, teleop_coupling

def device_config(config: Config, entry: DeviceEntry) -> Config:
    """The configuration of one device of ``config``: its own device and driver tables, base pose,
    scene if it has one, and its name in the zenoh keys; the rest (servo, control, ...) is every
    device's, but for ``[teleop]``, which couples two of them."""
    scene = replace(config.scene, path=entry.scene) if entry.scene else config.scene
    # A local coupling is the rig's: a device's record keeps its force (f_ext). A remote side is
    # the one device's, whose server sends its samples.
    teleop = config.teleop if config.teleop.remote else TeleopConfig()
    return replace(config, device=entry.device, driver=entry.driver, base=entry.base, scene=scene,
                   zenoh=replace(config.zenoh, device=entry.name), devices=(), teleop=teleop)  # fmt: skip


def fault_groups(entries: tuple[DeviceEntry, ...], teleop: TeleopConfig = TeleopConfig()) -> np.ndarray:
    """(n,) int64: each device's fault group, by ``group`` name; a device with none is its own.
    A teleoperation pair stops together, whatever its groups: the master's group joins the
    slave's."""
    ids: dict[str, int] = {}
    groups = np.array([ids.setdefault(e.group or f"/{e.name}", len(ids)) for e in entries], dtype=np.int64)
    if teleop.master:
        names = [e.name for e in entries]
        groups[groups == groups[names.index(teleop.master)]] = groups[names.index(teleop.slave)]
    return groups


#: The keys of a device's own tables: an error in one names the device's (``devices.left.driver...``).
OWN_KEYS = ("device.", "driver.", "base.")


def _server(config: Config, entry: DeviceEntry, config_dir: Path | None, several: bool) -> Server:
    try:
        return Server(device_config(config, entry), config_dir=config_dir)
    except ConfigError as e:
        if several and e.key.startswith(OWN_KEYS):
            raise ConfigError(e.source, f"devices.{entry.name}.{e.key}", e.reason) from None
        raise


class Rig:
    """Servers for the devices of ``config`` (``Config.device_entries``), led by the first."""

    def __init__(self, config: Config, *, config_dir: Path | None = None, servers: list[Server] | None = None):
        """``servers``: the devices' servers made already (a benchmark's, with drivers of its own),
        one per device of ``config``, in its order."""
        entries = config.device_entries()
        self.names = [e.name for e in entries]
        self.servers = servers or [_server(config, e, config_dir, several=len(entries) > 1) for e in entries]
        self.leader, self.followers = self.servers[0], self.servers[1:]
        if config.teleop.master and self.leader.driver.owns_clock:
            raise ConfigError("config", "teleop.master", f"the {self.leader.driver.name} driver's devices cannot be coupled yet: its scheduler runs them")
        self.leader.lead(self.followers, fault_groups(entries, config.teleop), teleop_coupling(config))
        self.failed: OmniError | None = None

    # What run_in_foreground reads of a server: the first device's.
    @property
    def control(self):
        return self.leader.control

    @property
    def stats(self):
        return self.leader.stats

    @property
    def warnings(self) -> list[str]:
        return self.leader.warnings

    def start(self, duration_s: float | None = None) -> None:
        """Open every device and start its threads, the followers first; then the one loop."""
        started = []
        try:
            for server in self.followers:
                server.follow(duration_s)
                started.append(server)
            self.leader.start(duration_s)
        except BaseException:
            for server in started:
                server.stop()
            raise

    def request_stop(self) -> None:
        for server in self.servers:
            server.request_stop()

    def running(self) -> bool:
        return self.leader.running()

    def wait(self, timeout: float | None = None) -> bool:
        return self.leader.wait(timeout)

    def parts(self) -> list[Server]:
        return self.servers

    def failure(self) -> OmniError | None:
        return next((f for s in self.servers if (f := s.failure()) is not None), None)

    def take_error(self) -> OmniError | None:
        return next((e for s in self.servers if (e := s.take_error()) is not None), None)

    def stop(self) -> dict:
        """Every device's force ramps out and the loop stops, then each server closes; returns
        each device's summary under its name."""
        self.request_stop()
        self.leader.wait(30.0)  # the loop, which runs every device, ends first
        # The followers close before the leader, whose bridge's session they share.
        summaries = {name: server.stop() for name, server in reversed(list(zip(self.names, self.servers)))}
        summaries = {name: summaries[name] for name in self.names}
        self.failed = self.failed or next((s.failed for s in self.servers if s.failed is not None), None)
        return {"devices": summaries}
