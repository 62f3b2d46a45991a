"""The sinks of ``run`` and ``replay``: what gets the ticks besides the statistics, chosen by ``SINKS``.

``SINKS`` is the one table of sinks: name -> ``Entry`` (its factory as a "module:callable" string,
the commands it serves, when the config and the command line ask for it, the factory's arguments,
how it is fed, its config section ``Config.<name>``). The CLI wires a command's sinks from it in
one place (``cli.py _Sinks``), in the table's order, which is the order they start in. A sink's
module is imported only when the sink is made, so a command that makes none (``info``, a client
command, a refusal) never loads zenoh, the Foxglove SDK or the MCAP writer.

A sink is fed in one of two ways (``Entry.attach``, docs/new-sink.md):

- ``FEEDER``: a callable with start() and close() that takes batches of tick records
  (``servo/record.py``). A run hands it to a ``servo/edge.py Feeder``, its own thread and ring
  reader: each tick as it comes, or what came every ``Entry.interval``. A replay calls it with
  each batch as the recording plays.
- ``SERVICE``: something with start() and close() that reads the server's ring on its own
  thread (the recorder). Only a run has a ring, so a service serves ``run`` alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .config import Config, FoxgloveConfig, RecordingConfig, Ros2Config, TeleopConfig, ZenohConfig
from .outputs import output_file

#: The commands that run sinks.
COMMANDS = ("run", "replay")
#: How a sink is fed: batches handed to it by a Feeder (or the playback), or the ring read by itself.
FEEDER, SERVICE = "feeder", "service"


@dataclass(frozen=True)
class Entry:
    """One sink: its factory, the commands it serves, when it is wanted, how it is fed."""

    #: The factory as "module:callable", called as ``factory(host, **arguments(config, args))``;
    #: ``host`` is the run's ``Server`` or the replay's ``Playback`` (both ``transport.host.BridgeHost``).
    target: str
    #: The commands it serves, of ``COMMANDS``.
    commands: frozenset[str]
    #: Whether the config and the command line (an argparse namespace, with its ``command``) ask for it.
    enabled: Callable[[Config, argparse.Namespace], bool]
    #: The factory's keyword arguments, from the same. Called for each sink chosen, before anything
    #: starts, so what it refuses (a --record path that is a folder) is refused before the device opens.
    arguments: Callable[[Config, argparse.Namespace], dict]
    #: The dataclass of its config section, ``Config.<name>``; None: it has none.
    settings: type | None = None
    #: FEEDER or SERVICE.
    attach: str = FEEDER
    #: A FEEDER that needs no tick's latency is handed what came every ``interval(config)`` s.
    interval: Callable[[Config], float] | None = None
    #: A line said on stdout once the sink is made (where to reach it), or None: ``announce(sink, config)``.
    announce: Callable[[Any, Config], str | None] | None = None
    #: Its part of the command's summary, under its name, once the command is over: ``report(sink)``.
    report: Callable[[Any], dict] | None = None
    #: With several devices, one for each (True), or one made for the first that serves them all
    #: (False: the recorder, one file).
    every_device: bool = True

    def __post_init__(self):
        if not self.commands <= set(COMMANDS) or self.attach not in (FEEDER, SERVICE):
            raise ValueError(f"a sink serves some of {COMMANDS} and is a {FEEDER} or a {SERVICE}: {self}")
        if self.attach == SERVICE and "replay" in self.commands:
            raise ValueError(f"a replay has no ring for a service to read: {self.target}")

    def load(self) -> Callable:
        """The factory, imported now."""
        module, _, name = self.target.partition(":")
        return getattr(importlib.import_module(module), name)


def _zenoh_enabled(config: Config, args) -> bool:
    """[zenoh] enabled; in a replay, also when nothing else shows it."""
    # A replay shown nowhere else publishes over zenoh whatever [zenoh] says: it would play to nobody.
    return config.zenoh.enabled or (args.command == "replay" and not config.foxglove.enabled and not config.ros2.enabled)


def beside_ros2(config: Config) -> ZenohConfig:
    """[zenoh], beside a ROS 2 node: where it would listen on the rmw_zenoh router's own endpoint
    (both default to port 7447 on loopback), it joins the router there instead, and its clients
    reach it through the router at the address they always used."""
    zc, router = config.zenoh, config.ros2.router
    if not config.ros2.enabled or zc.config_file or not any(same_endpoint(e, router) for e in zc.listen):
        return zc
    return dataclasses.replace(zc, listen=tuple(e for e in zc.listen if not same_endpoint(e, router)), connect=(*zc.connect, router))


def same_endpoint(a: str, b: str) -> bool:
    """Whether two zenoh endpoints name one socket on this machine (localhost is 127.0.0.1)."""
    return a.replace("localhost", "127.0.0.1").split("#")[0] == b.replace("localhost", "127.0.0.1").split("#")[0]


def _record_path(config: Config, args) -> dict:
    """The recorder's file: ``--record PATH``, else one named by the time in ``[recording] directory``."""
    default = Path(config.recording.directory) / time.strftime("omni-%Y%m%d-%H%M%S.mcap")
    return {"path": output_file("--record", args.record or default)}


def _recorded(recorder) -> dict:
    """What the recorder wrote, for the run's summary."""
    size = recorder.path.stat().st_size if recorder.path.is_file() else 0
    out = {"path": str(recorder.path), "ticks": recorder.ticks, "bytes": size}
    return out | ({"ticks_by_device": recorder.ticks_by_device} if recorder.ticks_by_device else {})


SINKS: dict[str, Entry] = {
    "zenoh": Entry(
        "omni_server.transport.bridge:open_bridge", frozenset(COMMANDS), settings=ZenohConfig, enabled=_zenoh_enabled,
        arguments=lambda config, args: {"zc": beside_ros2(config), "replay": args.command == "replay"},
    ),
    "foxglove": Entry(
        "omni_server.transport.foxglove:FoxgloveView", frozenset(COMMANDS), settings=FoxgloveConfig,
        enabled=lambda config, args: config.foxglove.enabled, arguments=lambda config, args: {"fc": config.foxglove},
        interval=lambda config: 1.0 / config.foxglove.display_hz,
        # The address said on stdout, once: [foxglove] port may be 0, any free one.
        announce=lambda view, config: f"foxglove view on ws://{config.foxglove.host}:{view.port}" if view.owns_server else None,
    ),
    "ros2": Entry(
        "omni_server.transport.ros2_node:Ros2Node", frozenset(COMMANDS), settings=Ros2Config,
        enabled=lambda config, args: config.ros2.enabled, arguments=lambda config, args: {"rc": config.ros2, "replay": args.command == "replay"},
    ),
    "teleop": Entry(
        "omni_server.transport.teleop:TeleopLink", frozenset({"run"}), settings=TeleopConfig,
        enabled=lambda config, args: config.teleop.remote, arguments=lambda config, args: {"tc": config.teleop},
        announce=lambda link, config: f"teleoperation: {config.teleop.role} of {link.peer_key}, on {link.key}",
        report=lambda link: link.report(),
    ),
    "recording": Entry(
        "omni_server.recording.writer:Recorder", frozenset({"run"}), settings=RecordingConfig, attach=SERVICE,
        enabled=lambda config, args: args.record is not None, arguments=_record_path, report=_recorded, every_device=False,
    ),
}  # fmt: skip


def chosen(config: Config, args) -> list[tuple[str, Entry]]:
    """The sinks ``args.command`` runs with for this config and command line, in the table's order."""
    return [(name, entry) for name, entry in SINKS.items() if args.command in entry.commands and entry.enabled(config, args)]
