"""``omni-server``: the command line.

Global options (``--config``, ``--set``) may stand before or after the command: every ``--set``
applies, in command-line order, and of two ``--config`` the later one. Exit codes: 0 success, 2
usage, and each ``OmniError`` subclass its own (see ``errors.py``). Every error is one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Callable

from . import __version__, drivers, sinks
from .outputs import output_file, writing
from .config import Config, load_config
from .drivers.settings import OPERATORS, SCRIPTS
from .errors import ConfigError, OmniError, OmniWarning, SceneError, UsageError

#: The longest a run, an echo or a soak may be told to last (s): 116 days, and far from where a
#: tick count or a deadline in ns overflows.
MAX_SECONDS = 1e7


def _common(parser: argparse.ArgumentParser, prefix: str) -> None:
    """--config and --set, into ``prefix``config and ``prefix``overrides: the command's own dests,
    since a subcommand's values would replace the ones given before it (``_merge_common``)."""
    parser.add_argument("--config", metavar="PATH", dest=f"{prefix}config",
                        help="config TOML file (default: built-in defaults, as in config.toml); of two, the later")  # fmt: skip
    parser.add_argument(
        "--set", metavar="KEY=VALUE", action="append", dest=f"{prefix}overrides", default=[],
        help="override one config value, e.g. --set device.max_force=2.0 (repeatable; in order, the later wins)",
    )  # fmt: skip


def _merge_common(args) -> None:
    """The --config and --set given before the command and after it, as one: every --set in
    command-line order, and the later --config."""
    args.overrides = [*args.overrides, *args.command_overrides]
    args.config = args.command_config or args.config


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, like every other error (argparse prints the whole usage first)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _device_name(text: str) -> str:
    """A device's name as --device gives it: one zenoh key chunk, never a wildcard."""
    from .config import DEVICE_NAME

    if not DEVICE_NAME.match(text):
        raise argparse.ArgumentTypeError(f"a device's name is letters, digits and _, not starting with a digit, got {text!r}")
    return text


def _number(kind: type, low: float = -math.inf, high: float = math.inf, *, above: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite ``kind`` from ``low`` (excluded if ``above``) to ``high``."""
    what = "an integer" if kind is int else "a finite number"
    bounds = []
    if low > -math.inf:
        bounds.append(f"{'>' if above else '>='} {low:g}")
    if high < math.inf:
        bounds.append(f"<= {high:g}")
    rule = " ".join([what, *bounds[:1], *(f"and {b}" for b in bounds[1:])])

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (math.isfinite(value) and (value > low if above else value >= low) and value <= high):
            raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
        return value

    return parse


SECONDS = _number(float, 0.0, MAX_SECONDS, above=True)
#: The finest workspace grid per joint axis: its cube of configurations (10^6 here, 0.4 GB) is sampled at once.
MAX_GRID = 101
#: The fastest replay: far beyond what a subscriber or a re-simulation keeps up with.
MAX_SPEED = 1e6
#: How long echo waits for the server's liveliness token before it says nobody is there (s).
ALIVE_WAIT_S = 5.0


def _cmd_workspace(config: Config, args) -> int:
    from .analysis import workspace

    if args.out and Path(args.out).suffix.lower() != ".png":  # checked before the sampling, which takes a while
        raise UsageError("--out", args.out, "must name a .png file")
    out = args.out and output_file("--out", args.out)
    arm = config.device.arm
    summary = workspace.summarize(arm, n=args.grid)
    lo, hi = summary.bbox_min, summary.bbox_max
    print(f"device: {config.device.device_model.label}, {summary.samples} admissible configurations sampled")
    print("bounding box (m):  " + "  ".join(f"{a} [{l:+.4f}, {h:+.4f}]" for a, l, h in zip("xyz", lo, hi)))
    print(f"manipulability (m^3): min {summary.manipulability_min:.3e}  max {summary.manipulability_max:.3e}")
    print(
        f"near a singularity: {100 * summary.near_singular_joint_fraction:.1f} % of joint space, "
        f"{100 * summary.near_singular_volume_fraction:.2f} % of Cartesian volume"
    )
    if out:
        with writing("--out", out):
            written = workspace.plot(arm, summary, out)
        print(f"wrote {written}")
    if args.json:
        print(json.dumps(summary.as_dict()))
    return 0


def status_line(server, window) -> str:
    """One line on the tick records ``window`` (servo/record.py), the ticks since the last line:
    their rate (over the time they span, not the printer's wake-ups), jitter, contact, force and
    faults."""
    import numpy as np

    from . import faults

    if not len(window):
        return "waiting for ticks"
    last = window[-1]
    span_ns = int(last["t_ns"]) - int(window[0]["t_ns"])
    rate = (len(window) - 1) * 1e9 / span_ns if span_ns > 0 else 0.0
    err = np.abs(window["period_error_ns"]) / 1e3
    obj, objects = int(last["object"]), server.scene.objects
    contact = objects[obj].name if 0 <= obj < len(objects) else "-"
    seen = faults.describe(int(np.bitwise_or.reduce(window["flags"])) & ~(faults.CONTACT | faults.CLAMPED))
    stopped = server.recording_stopped()
    return (
        f"rate {rate:7.1f} Hz | jitter p99 {np.percentile(err, 99):7.1f} us | "
        f"contact {contact:>10} | force {np.linalg.norm(last['force']):5.2f} N | faults {','.join(seen) or 'none'}"
        + (f" | {stopped}" if stopped else "")
    )


def run_in_foreground(server, duration_s: float | None = None, out: Callable[[str], None] = print,
                      status_every: float = 0.5, launched: float | None = None, progress=None) -> dict:  # fmt: skip
    """Run ``server`` until the duration ends, a part fails or a signal arrives (a second one
    forces the exit); print the status line meanwhile; return the summary. ``launched``
    (time.monotonic) is when the process started, for the first-tick report; ``progress`` the
    first start's, cleared before the first status line."""
    from .servo.loop import CT

    signals = []

    def on_signal(signum, frame):
        signals.append(signum)
        if len(signals) > 1:
            os._exit(128 + signum)  # the second signal forces the exit
        server.request_stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        t0 = time.monotonic() if launched is None else launched
        server.start(duration_s)
        while server.control.i8[CT.ticks] == 0 and server.running():
            time.sleep(0.001)
        if progress is not None:
            progress.done()
        out(f"first tick {time.monotonic() - t0:.2f} s after launch")
        for warning in server.warnings:  # what the start could not have as configured (scheduling, memory)
            print(f"omni-server: warning: {warning}", file=sys.stderr)
        parts = server.parts()
        while not server.wait(status_every):
            for part in parts:  # a line per device, named when there are several
                out((f"{part.config.zenoh.device:>8} | " if len(parts) > 1 else "") + status_line(part, part.stats.take_window()))
            if server.failed is None and (failed := server.failure()) is not None:
                server.failed = failed  # a part died: ramp out and stop, then say what
                server.request_stop()
        return server.stop()
    except BaseException:
        server.stop()  # whatever went wrong here, the loop does not outlive the run
        raise
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


#: ``run`` completed, but its recording stopped early (a write error); the file holds what came before.
EXIT_RECORDING_STOPPED = 10


class _Sinks:
    """The sinks of a ``run`` or a ``replay``, from the table (``sinks.SINKS``): the one place
    both choose, make and hand over theirs, and collect what they report."""

    def __init__(self, config: Config, args, first: bool = True):
        """``first``: False for a device after the first of several, which gets no sink that
        serves every device (``Entry.every_device``)."""
        self.config = config
        # Before anything starts: what a sink's arguments refuse (a --record path) stops the command first.
        self.chosen = [(name, entry, entry.arguments(config, args)) for name, entry in sinks.chosen(config, args) if first or entry.every_device]
        self.made: list[tuple[str, sinks.Entry, object]] = []

    def attach(self, host, to) -> None:
        """Make each sink for ``host`` (the ``Server`` or the ``Playback``) and hand it to ``to``:
        ``to.attach(sink, interval_s)`` if it is fed batches, ``to.add_service(sink)`` if it reads
        the ring itself. In the table's order: ``to`` starts them in it."""
        for name, entry, arguments in self.chosen:
            sink = entry.load()(host, **arguments)
            if entry.announce is not None and (line := entry.announce(sink, self.config)) is not None:
                print(line, flush=True)
            if entry.attach == sinks.SERVICE:
                to.add_service(sink)
            else:
                to.attach(sink, interval_s=entry.interval(self.config) if entry.interval is not None else None)
            self.made.append((name, entry, sink))

    def report(self) -> dict:
        """What the sinks report once the command is over, each under its name."""
        return {name: entry.report(sink) for name, entry, sink in self.made if entry.report is not None}


class _Played:
    """What a replay hands its sinks to, in place of a server's attachments: each is called with
    every batch as the recording plays. The playback paces the batches, so a sink's interval,
    a run's, does not apply."""

    def __init__(self):
        self.sinks: list = []

    def attach(self, sink, interval_s: float | None = None) -> None:
        self.sinks.append(sink)

    def start(self) -> None:
        for sink in self.sinks:
            sink.start()

    def __call__(self, batch) -> None:
        for sink in self.sinks:
            sink(batch)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()


def _cmd_run(config: Config, args) -> int:
    from .rig import Rig, device_config
    from .server import Server

    config_dir = Path(args.config).resolve().parent if args.config else None
    if config.devices:  # several devices, one loop: a Server per device, each with its sinks
        server = Rig(config, config_dir=config_dir)
        chosen = [_Sinks(device_config(config, e), args, first=k == 0) for k, e in enumerate(config.device_entries())]
        for part, own in zip(server.parts(), chosen):
            # The leader's bridge and view, made first, opened them.
            part.zenoh_session, part.view_server = server.leader.zenoh_session, server.leader.view_server
            own.attach(part, to=part)
    else:
        server = Server(config, config_dir=config_dir)
        chosen = [_Sinks(config, args)]
        chosen[0].attach(server, to=server)
    summary = run_in_foreground(server, duration_s=args.duration, launched=args.launched, progress=args.progress)
    for own in chosen:
        summary.update(own.report())
    print("loop stats: " + json.dumps(summary))
    # After the statistics: the run has ended, with the force ramped to zero.
    error = server.failed or server.take_error()
    if error is not None:
        raise error
    if "recording_stopped" in summary:
        print(f"omni-server: warning: {summary['recording_stopped']}", file=sys.stderr)
        return EXIT_RECORDING_STOPPED
    return 0


def _run_overrides(args) -> list[str]:
    """The shorthands of run and replay, as --set overrides (they win over --set)."""
    out = _foxglove_overrides(args.foxglove) if getattr(args, "foxglove", None) is not None else []
    if getattr(args, "ros2", None) is not None:
        out += ["ros2.enabled=true"] + ([f"ros2.router={json.dumps(args.ros2)}"] if args.ros2 else [])
    if args.command != "run":
        return out
    pairs = {"scene": "scene.path", "driver": "driver.kind", "script": "driver.sim.script", "operator": "driver.sim.operator", "rate": "servo.rate_hz"}
    return out + [f"{key}={json.dumps(getattr(args, name))}" for name, key in pairs.items() if getattr(args, name, None) is not None]


def _foxglove_overrides(address: str) -> list[str]:
    """``--foxglove [HOST:]PORT`` -> overrides of [foxglove] (what is left out keeps its setting)."""
    host, sep, port = address.rpartition(":")
    out = ["foxglove.enabled=true"]
    if sep and host:
        out.append(f"foxglove.host={json.dumps(host.strip('[]'))}")
    if port:
        if not port.isdigit():
            raise ConfigError("--foxglove", "foxglove.port", f"expected [HOST:]PORT, got {address!r}")
        out.append(f"foxglove.port={port}")
    return out


def _client(config: Config, args):
    import zenoh

    from .transport.session import zenoh_reason

    given = args.zenoh_config
    if given and os.path.exists(given) and not os.path.isfile(given):  # zenoh would wait on a FIFO for good
        raise ConfigError(given, "--zenoh-config", "is not a regular file")
    try:
        return _open_client(config, args)
    except zenoh.ZError as e:  # refused at login, or nobody there
        raise ConfigError("zenoh", _looked_up(config, args)[0], f"no session with the server: {zenoh_reason(e)}") from None


def _looked_up(config: Config, args) -> tuple[str, str]:
    """The option that says where a client looks for the server, and where that is."""
    if args.connect or not args.zenoh_config:
        return "--connect", args.connect or _endpoint(config)
    return "--zenoh-config", args.zenoh_config


def _open_client(config: Config, args):
    from .client import Client

    zc = config.zenoh
    device = args.device or zc.device
    if args.zenoh_config:  # the client's own json5 file: its login, and its endpoints unless --connect
        return Client(args.connect, zc.prefix, device, config_file=args.zenoh_config)
    return Client(args.connect or _endpoint(config), zc.prefix, device)


def _endpoint(config: Config) -> str:
    """Where a client finds the server by default: the router it connects to, else where it listens."""
    zc = config.zenoh
    if not (zc.connect or zc.listen):
        raise ConfigError("zenoh", "--connect", "[zenoh] connect and listen are empty, so name the server's endpoint")
    return zc.connect[0] if zc.connect else zc.listen[0]


def _cmd_echo(config: Config, args) -> int:
    from .transport import wire

    with _client(config, args) as client:
        # A peer's session opens with nobody there: without this, echo would wait in silence.
        if not client.wait_alive(ALIVE_WAIT_S):
            option, where = _looked_up(config, args)
            raise ConfigError("zenoh", option, f"no server is alive at {where} (none answered within {ALIVE_WAIT_S:g} s)")
        key = client.key[args.topic]
        every = 1.0 / args.rate if args.rate else 0.0
        last = [0.0]
        count = [0]

        def show(sample):
            now = time.monotonic()
            if now - last[0] < every or (args.count and count[0] >= args.count):
                return
            last[0] = now
            print(f"{key}: {_describe(args.topic, bytes(sample.payload), wire)}", flush=True)
            count[0] += 1

        sub = client.session.declare_subscriber(key, show)
        deadline = time.monotonic() + args.duration if args.duration else None
        try:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.05)
                if args.count and count[0] >= args.count:
                    break
        finally:
            sub.undeclare()
    return 0


def _describe(topic: str, payload: bytes, wire) -> str:
    """One line for a message: decoded fields for the binary topics, the JSON as it is otherwise."""
    decoders = {"state": (wire.MAGIC_STATE, wire.STATE), "joint_states": (wire.MAGIC_JOINTS, wire.JOINTS), "pose": (wire.MAGIC_POSE, wire.POSE)}
    if topic not in decoders:
        return payload.decode("utf-8", "replace")
    msg = wire.header_ok(payload, *decoders[topic])
    body = msg["record"] if topic == "state" else msg
    fields = [n for n in body.dtype.names if topic == "state" or n not in ("magic", "version", "flags")]
    return json.dumps({n: (body[n].tolist() if hasattr(body[n], "tolist") else body[n]) for n in fields}
                      | {"replay": bool(msg["flags"] & wire.FLAG_REPLAY)})  # fmt: skip


def _cmd_send_force(config: Config, args) -> int:
    with _client(config, args) as client:
        print(json.dumps(client.send_force([args.fx, args.fy, args.fz], ttl=args.ttl)))
    return 0


def _cmd_load_scene(config: Config, args) -> int:
    from .config import read_text

    # Read as `run --scene` reads a scene (a regular file of UTF-8), before any session opens.
    text = read_text(args.file, lambda why: SceneError(args.file, None, None, f"scene file {why}"))
    with _client(config, args) as client:
        print(json.dumps(client.load_scene(text)))
    return 0


def _cmd_info(config: Config, args) -> int:
    from .recording.reader import describe

    print(json.dumps(describe(args.file, args.device), indent=2))
    return 0


def _cmd_recover(config: Config, args) -> int:
    from .recording.recover import recover

    path = Path(args.file)
    out = output_file("--out", args.out or path.with_name(path.stem + ".recovered.mcap"))
    with writing("--out", out):
        result = recover(path, out)
    print(json.dumps(result))
    return 0


def _cmd_analyze(config: Config, args) -> int:
    from .analysis.recording import analyze

    with writing("--out", args.out):
        summary = analyze(args.file, Path(args.out), args.device)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_replay(config: Config, args) -> int:
    if args.resimulate:
        return _resimulate(args)
    from .recording.playback import Playback

    chosen = _Sinks(config, args)
    speed = 1.0 if args.speed is None else args.speed
    playback = Playback(args.file, config.zenoh, speed=speed, t_from=args.t_from, t_to=args.t_to, device=args.device)
    played = _Played()
    chosen.attach(playback, to=played)
    stop: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    passes = 0
    played.start()
    try:
        while not stop:
            playback.play(played, lambda: bool(stop))
            passes += 1
            if not args.loop:
                break
    finally:
        played.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    result = {"file": args.file, "published": playback.published, "passes": passes, "speed": playback.speed}
    print(json.dumps(result | chosen.report()))
    return 0


def _resimulate(args) -> int:
    from tqdm import tqdm

    from .recording.resim import Resimulation, compare
    from .recording.writer import write_records

    record = args.record and output_file("--record", args.record)
    resim = Resimulation(args.file, scene_path=args.scene, overrides=args.overrides, device=args.device)
    for warning in resim.warnings:
        print(f"omni-server: warning: {warning}", file=sys.stderr)
    recorded = resim.recorded
    compile_seconds = resim.compile()
    with tqdm(total=len(recorded), unit="tick", unit_scale=True, file=sys.stderr, desc="re-simulating") as bar:
        t0 = time.perf_counter()
        out = resim.run(progress=lambda done, total: bar.update(done - bar.n), speed=args.speed)
        seconds = time.perf_counter() - t0
    duration = len(recorded) / resim.config.servo.rate_hz  # s of recording
    result = {"file": args.file, "scene": resim.scene.name, **compare(recorded, out), "compile_seconds": compile_seconds,
              "seconds": seconds, "real_time_factor": duration / seconds if seconds > 0 else None}  # fmt: skip
    if record:
        ticks = write_records(record, out, resim.output_metadata(), resim.scene, f"re-simulated from {args.file}")
        result["recording"] = {"path": args.record, "ticks": ticks}
    print(json.dumps(result))
    return 0


def _cmd_router(config: Config, args) -> int:
    """A zenoh router, for two sides of a teleoperation pair (or any clients) on different
    network segments: each connects to it, and it forwards between them."""
    import zenoh

    from .transport.session import session_config, zenoh_reason

    args.listen = args.listen or ["tcp/127.0.0.1:7447"]
    zc = dataclasses.replace(config.zenoh, config_file="", mode="router", listen=tuple(args.listen), connect=(), multicast_scouting=False)
    try:
        session = zenoh.open(session_config(zc, listen=True))
    except zenoh.ZError as e:
        raise ConfigError("command line", "--listen", f"zenoh could not open a router: {zenoh_reason(e)}") from None
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda signum, frame: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"zenoh router on {', '.join(args.listen)}", flush=True)
    try:
        stop.wait(args.duration)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        session.close()
    return 0


def _cmd_compile(config: Config, args) -> int:
    from . import first_start

    seconds = first_start.compile_all(args.workers)
    print(f"compiled the kernels in {seconds['total']:.1f} s; cache {first_start.cache_dir()}")
    return 0


def _cmd_bench(config: Config, args) -> int:
    from . import bench

    print(json.dumps({args.name: bench.load(args.name).run(config, args)}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .bench import BENCHMARKS

    parser = _Parser(prog="omni-server", description="Real-time haptic rendering server for the PHANToM OMNI / Geomagic Touch.")
    parser.add_argument("--version", action="version", version=f"omni-server {__version__}")
    _common(parser, "")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    ws = commands.add_parser("workspace", help="map the reachable workspace and its manipulability (paper section VI)")
    ws.add_argument("--out", default="workspace.png", help="PNG to write (default: %(default)s); '' for none")
    ws.add_argument("--grid", type=_number(int, 2, MAX_GRID), default=41, help="samples per joint axis (default: %(default)s)")
    ws.add_argument("--json", action="store_true", help="also print the summary as JSON")
    ws.set_defaults(handler=_cmd_workspace)

    run = commands.add_parser("run", help="run the haptic server (default: the simulated device on scenes/default.toml)")
    run.add_argument("--scene", help="scene TOML file (sets scene.path)")
    run.add_argument("--driver", help=f"driver: {' or '.join(drivers.names())} (sets driver.kind)")
    run.add_argument("--script", help=f"sim operator script: {', '.join(SCRIPTS)} (sets driver.sim.script)")
    run.add_argument("--operator", help=f"sim operator: {' or '.join(OPERATORS)} (sets driver.sim.operator)")
    run.add_argument("--rate", type=float, help="servo rate in Hz, 500 to 4000 (sets servo.rate_hz)")
    run.add_argument("--duration", type=SECONDS, metavar="S",
                     help=f"stop after S seconds, at most {MAX_SECONDS:g} (default: until SIGINT/SIGTERM)")  # fmt: skip
    run.add_argument("--record", nargs="?", const="", metavar="PATH", help="record every tick to MCAP (default path: [recording] directory)")
    run.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                     help="serve the live view to Foxglove (default: [foxglove], ws://127.0.0.1:8765)")  # fmt: skip
    run.add_argument("--ros2", nargs="?", const="", metavar="ENDPOINT",
                     help="join the ROS 2 graph through the rmw_zenoh router at ENDPOINT (default: [ros2] router, tcp/127.0.0.1:7447)")  # fmt: skip
    run.set_defaults(handler=_cmd_run)

    def client_command(name, help_text, handler):
        sub = commands.add_parser(name, help=help_text)
        sub.add_argument("--connect", help="zenoh endpoint of the server (default: from [zenoh])")
        sub.add_argument("--zenoh-config", metavar="FILE", help="a zenoh json5 file for this client (a secure profile's login)")
        sub.add_argument("--device", metavar="NAME", type=_device_name, help="which device of the server, by its name (default: [zenoh] device, omni0)")
        sub.set_defaults(handler=handler)
        return sub

    from .transport.session import TOPICS

    echo = client_command("echo", "print a topic's messages, decoded", _cmd_echo)
    echo.add_argument("topic", nargs="?", default="state", choices=[t for t in TOPICS if not t.startswith("cmd")])
    echo.add_argument("--rate", type=_number(float, 0.0, 1e6), default=2.0, help="print at most this often (Hz; 0: all)")
    echo.add_argument("--duration", type=SECONDS, metavar="S", help="stop after S seconds")
    echo.add_argument("--count", type=_number(int, 1), metavar="N", help="stop after N messages")
    sf = client_command("send-force", "add a force to the rendered force for a while", _cmd_send_force)
    for axis in ("fx", "fy", "fz"):
        sf.add_argument(axis, type=_number(float), help=f"{axis[1]} component (N)")
    sf.add_argument("--ttl", type=SECONDS, default=0.5, help="how long it lasts (s)")
    ls = client_command("load-scene", "replace the running server's scene", _cmd_load_scene)
    ls.add_argument("file", help="scene TOML file")

    info = commands.add_parser("info", help="describe a recording: channels, duration, rate, gaps, faults")
    info.add_argument("file", help="MCAP recording")
    info.add_argument("--device", metavar="NAME", type=_device_name, help="which device of a recording of several (default: every one)")
    info.set_defaults(handler=_cmd_info)

    rp = commands.add_parser("replay", help="republish a recording over zenoh as if live, or re-simulate it (--resimulate)")
    rp.add_argument("file", help="MCAP recording")
    rp.add_argument("--device", metavar="NAME", type=_device_name, help="which device of a recording of several")
    rp.add_argument("--speed", type=_number(float, 0.0, MAX_SPEED, above=True),
                    help="playback speed (default 1); with --resimulate at most this times real time (default: flat out)")
    rp.add_argument("--loop", action="store_true", help="start over at the end, until SIGINT")
    rp.add_argument("--from", dest="t_from", type=_number(float), metavar="S", help="start S seconds into the recording")
    rp.add_argument("--to", dest="t_to", type=_number(float), metavar="S", help="stop S seconds into the recording")
    rp.add_argument("--resimulate", action="store_true", help="feed the recorded joint angles through the servo kernel again")
    rp.add_argument("--scene", help="with --resimulate: use this scene TOML instead of the recorded one")
    rp.add_argument("--record", metavar="OUT", help="with --resimulate: record the re-simulated ticks to OUT")
    rp.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                    help="serve the replay to Foxglove too (default: [foxglove], ws://127.0.0.1:8765)")  # fmt: skip
    rp.add_argument("--ros2", nargs="?", const="", metavar="ENDPOINT",
                    help="put the replay on the ROS 2 graph through the rmw_zenoh router at ENDPOINT (default: [ros2] router)")  # fmt: skip
    rp.set_defaults(handler=_cmd_replay)

    rc = commands.add_parser("recover", help="rewrite a truncated recording (the recorder was killed) into a valid one")
    rc.add_argument("file", help="truncated MCAP recording")
    rc.add_argument("--out", help="output path (default: FILE's name with .recovered.mcap)")
    rc.set_defaults(handler=_cmd_recover)

    an = commands.add_parser("analyze", help="the paper's figures 7-14 and a summary.json from a recording")
    an.add_argument("file", help="MCAP recording")
    an.add_argument("--device", metavar="NAME", type=_device_name, help="which device of a recording of several")
    an.add_argument("--out", default="analysis", help="output folder (default: %(default)s)")
    an.set_defaults(handler=_cmd_analyze)

    ro = commands.add_parser("router", help="run a zenoh router, for sides of a teleoperation pair on different networks")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")  # fmt: skip
    ro.add_argument("--duration", type=SECONDS, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    ro.set_defaults(handler=_cmd_router)

    co = commands.add_parser("compile", help="compile the kernels into the cache ahead of time, so that the first run starts warm")
    co.add_argument("--workers", type=_number(int, 1, 64), metavar="N",
                    help="processes at a time (default: one per CPU, at most one per kind of loop)")  # fmt: skip
    co.set_defaults(handler=_cmd_compile)

    be = commands.add_parser("bench", help="run a benchmark and print its figures as JSON")
    be.add_argument("name", choices=sorted(BENCHMARKS))
    be.add_argument("--scheduling", action="store_true", help="servo: also compare CPU pinning and SCHED_FIFO")
    be.add_argument("--load", action="store_true", help="servo, zenoh: also run beside two busy processes, and beside a memory- and IO-heavy one")
    be.add_argument("--driver", choices=drivers.names(), default="sim",
                    help="servo: 'openhaptics' times the real device's own scheduler instead")  # fmt: skip
    be.add_argument("--seconds", type=SECONDS, help="soak: how long to run after the warm-up (default 120); ros2: each block (default 10)")
    be.add_argument("--record", action="store_true", help="soak: record to a temporary file meanwhile")
    be.add_argument("--devices", type=int, choices=range(1, 9), default=1, metavar="N",
                    help="servo: one loop ticking N devices on the rock against one device: compute per tick, missed deadlines (with --load, beside two busy processes too)")  # fmt: skip
    be.add_argument("--before", metavar="REV", help="startup: also time the package at git revision REV, side by side")
    be.set_defaults(handler=_cmd_bench)

    for sub in commands.choices.values():
        _common(sub, "command_")
    return parser


def _warnings_as_lines(shown):
    """A ``warnings.showwarning`` that prints the server's own warnings (``OmniWarning``: a config
    key that moved, faces dropped from a mesh) as one line, like the CLI's other warnings, and
    hands every other warning to ``shown``."""

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, OmniWarning):
            print(f"omni-server: warning: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    return show


def main(argv: list[str] | None = None, progress=None, launched: float | None = None) -> int:
    """``progress``: the first start's (first_start.Progress), cleared once the loop has compiled;
    ``launched``: time.monotonic at launch, if earlier than now."""
    launched = time.monotonic() if launched is None else launched
    args = build_parser().parse_args(argv)
    _merge_common(args)
    args.launched, args.progress = launched, progress
    # Config warnings come from any config loaded while the command runs: the one given here, or
    # a recording's (replay --resimulate).
    with warnings.catch_warnings():
        warnings.simplefilter("always", OmniWarning)
        warnings.showwarning = _warnings_as_lines(warnings.showwarning)
        try:
            config = load_config(args.config, [*args.overrides, *_run_overrides(args)])
            return args.handler(config, args)
        except OmniError as e:
            print(f"omni-server: error: {e}", file=sys.stderr)
            return e.exit_code
        except KeyboardInterrupt:
            return 130


if __name__ == "__main__":
    sys.exit(main())
