"""Configuration: one TOML file (tomllib) plus ``--set key=value`` overrides -> frozen dataclasses.

Every section is a frozen dataclass whose fields carry their own range checks (see ``setting``).
Loading rejects unknown keys, wrong types and out-of-range values with a ``ConfigError`` that
names the file (or ``--set``), the dotted key and the reason. The defaults here are the
documented ``config.toml`` at the repository root; a test keeps the two equal.

Sections may nest: ``[driver]`` holds ``kind`` and one table per driver, ``[driver.sim]``,
``[driver.openhaptics]``, whose dataclasses the drivers declare (``drivers.settings``, listed in
``drivers.DRIVERS``). Keys of an older layout (``MOVED``: ``[driver] script`` and the rest, before
each driver had its own table) still load, each with one ``ConfigWarning`` saying where it moved.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import reprlib
import stat
import sys
import tomllib
import typing
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable

from . import drivers
from .arm import Arm
from .device import MODELS, DeviceModel
from .bounded import MAX_DEPTH, excess
from .drivers.settings import OpenHapticsSettings, SimSettings
from .errors import ConfigError, OmniWarning, describe
from .setting import setting

DEFAULTS_SOURCE = "<built-in defaults>"
SET_SOURCE = "--set"


class ConfigWarning(OmniWarning):
    """A config that loads but should be changed: it uses a key that moved (``MOVED``)."""


_OMNI = MODELS["omni"]


@dataclass(frozen=True)
class DeviceConfig:
    """``[device]``: which device, its arm geometry (m), joint limits (rad) and safe limits."""

    model: str = setting("omni", choices=tuple(MODELS), doc="device model")
    L1: float = setting(_OMNI.arm.L1, gt=0.0, le=0.5, doc="upper arm length (m)")
    L2: float = setting(_OMNI.arm.L2, gt=0.0, le=0.5, doc="forearm length (m)")
    L3: float = setting(_OMNI.arm.L3, ge=-0.5, le=0.5, doc="vertical offset of the base frame (m)")
    A: float = setting(_OMNI.arm.A, ge=-0.5, le=0.5, doc="depth offset of the base frame (m)")
    waist: tuple[float, float] = setting(_OMNI.arm.waist, doc="theta1 limits (rad)")
    shoulder: tuple[float, float] = setting(_OMNI.arm.shoulder, doc="theta2 limits (rad)")
    elbow: tuple[float, float] = setting(_OMNI.arm.elbow, doc="theta3 - theta2 limits (rad)")
    max_force: float = setting(_OMNI.max_force, gt=0.0, doc="force limit (N), at most the model's")
    max_stiffness: float = setting(_OMNI.max_stiffness, gt=0.0, doc="stiffness limit (N/m), at most the model's")
    max_damping: float = setting(_OMNI.max_damping, ge=0.0, doc="damping limit (N s/m), at most the model's")
    max_continuous_force: float = setting(_OMNI.max_continuous_force, gt=0.0, doc="RMS force limit (N) over thermal_time_s, at most the model's")
    thermal_time_s: float = setting(60.0, gt=0.0, le=3600.0, doc="time constant of the continuous force's RMS filter (s)")

    @staticmethod
    def defaults_for(table: dict) -> dict:
        """A model's arm and nominal limits are the defaults of the fields the table leaves out."""
        model = table.get("model", "omni")
        m = MODELS.get(model) if isinstance(model, str) else None  # a wrong type is refused with the field
        if m is None:
            return {}
        a = m.arm
        return {"L1": a.L1, "L2": a.L2, "L3": a.L3, "A": a.A, "waist": a.waist, "shoulder": a.shoulder, "elbow": a.elbow,
                "max_force": m.max_force, "max_stiffness": m.max_stiffness, "max_damping": m.max_damping,
                "max_continuous_force": m.max_continuous_force}  # fmt: skip

    def problems(self) -> list[tuple[str, str]]:
        """Checks across fields: (field, reason) pairs, empty when the section is sound."""
        found = []
        for name in ("waist", "shoulder", "elbow"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                found.append((name, f"lower limit {lo} must be below upper limit {hi}"))
        m = self.device_model
        for name in ("max_force", "max_stiffness", "max_damping", "max_continuous_force"):
            if getattr(self, name) > getattr(m, name):
                found.append((name, f"{getattr(self, name)} exceeds the {m.label}'s nominal {getattr(m, name)}"))
        return found

    @property
    def device_model(self) -> DeviceModel:
        return MODELS[self.model]

    @property
    def arm(self) -> Arm:
        return Arm(self.L1, self.L2, self.L3, self.A, self.waist, self.shoulder, self.elbow)



@dataclass(frozen=True)
class ServoConfig:
    """``[servo]``: the real-time loop."""

    rate_hz: float = setting(1000.0, ge=500.0, le=4000.0, doc="servo rate (Hz)")
    mode: str = setting("sleep", choices=("busy", "sleep"), doc="sleep then spin to each deadline, or busy-wait (SCHED_OTHER only)")
    spin_us: float = setting(600.0, ge=0.0, le=2000.0, doc="sleep mode: busy-wait this long before each deadline, at most 80 % of the period (us)")
    ramp_in_s: float = setting(0.5, ge=0.0, le=10.0, doc="force ramp-in after start or a fault (s)")
    ramp_out_s: float = setting(0.05, ge=0.0, le=1.0, doc="force ramp-out on shutdown (s)")
    max_velocity: float = setting(1.5, gt=0.0, le=10.0, doc="software velocity limit: faster zeroes the force (m/s)")
    velocity_filter_hz: float = setting(80.0, gt=0.0, le=2000.0, doc="cut-off of the joint velocity filter (Hz)")
    overrun_streak: int = setting(5, ge=1, le=1000, doc="this many late ticks in a row zero the force")
    edge_interval_us: float = setting(5000.0, ge=50.0, le=20000.0, doc="the edge thread (statistics, the watchdog's feed) drains the ring this often (us)")
    edge_timeout_ms: float = setting(2000.0, ge=0.0, le=60000.0, doc="edge thread silent this long zeroes the force; 0 off (ms)")
    passivity: bool = setting(False, doc="time-domain passivity controller (Hannaford & Ryu 2002)")
    ring_size: int = setting(1 << 16, ge=1024, le=1 << 24, doc="tick records held for the edge")
    sched_fifo: bool = setting(True, doc="run the loop thread SCHED_FIFO where permitted (else one warning: README, 'Real-time scheduling')")
    priority: int = setting(80, ge=1, le=99, doc="the loop thread's SCHED_FIFO priority")
    lock_memory: bool = setting(True, doc="lock the process's pages in RAM as they are touched (mlockall)")
    keep_cpu_busy: bool = setting(True, doc="sleep mode: a lowest-priority process spins on the servo's CPU so it never idles")
    pin: bool = setting(True, doc="pin the loop thread to one CPU and keep the other threads off it")
    cpu: int = setting(-1, ge=-1, le=1023, doc="the CPU to pin to; -1: the last one available")

    @property
    def realtime(self) -> bool:
        """SCHED_FIFO is asked for, and the loop sleeps: a real-time thread that never sleeps
        is throttled by the kernel (sched_rt_runtime_us) for 50 ms each second."""
        return self.sched_fifo and self.mode == "sleep"

    @property
    def keeper(self) -> bool:
        """A keeper process spins on the servo's CPU while the loop sleeps (when it has one)."""
        return self.keep_cpu_busy and self.mode == "sleep"


@dataclass(frozen=True)
class DriverConfig:
    """``[driver]``: which driver talks to the device; each driver's own settings in ``[driver.<name>]``.

    One field per driver with settings in ``drivers.DRIVERS``, of that entry's settings class (a
    test keeps the two in step); ``kind`` chooses among the table's selectable drivers.
    """

    kind: str = setting("sim", choices=drivers.names(), doc=f"driver name: {', '.join(drivers.names())}")
    sim: SimSettings = field(default_factory=SimSettings)
    openhaptics: OpenHapticsSettings = field(default_factory=OpenHapticsSettings)


@dataclass(frozen=True)
class SceneConfig:
    """``[scene]``: what to touch, and how the loop is told which objects are near."""

    path: str = setting("scenes/default.toml", doc="scene file; relative paths from the config file's folder, else the repo")
    local_radius: float = setting(0.05, gt=0.0, le=0.5, doc="the scene thread names the objects this near the proxy (m); past it the loop renders on every object")
    max_triangles: int = setting(400_000, ge=1000, le=4_000_000, doc="most triangles in a scene; the loop holds two scenes this large")
    max_mesh_mb: float = setting(32.0, gt=0.0, le=4096.0, doc="largest mesh file read (MB); larger ones are refused unread")
    refresh_hz: float = setting(500.0, ge=20.0, le=5000.0, doc="scene thread refresh rate (Hz)")


@dataclass(frozen=True)
class ZenohConfig:
    """``[zenoh]``: how the server meets its clients. Loopback only unless told otherwise."""

    enabled: bool = setting(True, doc="publish over zenoh and accept commands")
    prefix: str = setting("omni", doc="first part of every key expression")
    device: str = setting("omni0", doc="this device's name in key expressions")
    mode: str = setting("peer", choices=("peer", "client", "router"), doc="zenoh session mode")
    listen: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), doc="endpoints to listen on")
    connect: tuple[str, ...] = setting((), doc="endpoints to connect to (e.g. a router)")
    multicast_scouting: bool = setting(False, doc="discover peers by multicast (off: loopback stays private)")
    config_file: str = setting("", doc="a standard zenoh json5 config (routers, TLS, access control); overrides the above")
    stats_hz: float = setting(10.0, gt=0.0, le=100.0, doc="rate of the stats topic (Hz)")
    accept_timeout_s: float = setting(3.0, gt=0.0, le=60.0, doc="an incoming connection that has not opened a session in this long is closed (s)")
    accept_pending: int = setting(100, ge=1, le=10000, doc="most incoming connections in their handshake at once; more are closed at once")
    max_sessions: int = setting(64, ge=1, le=10000, doc="most zenoh sessions at once; more are refused")

    def problems(self) -> list[tuple[str, str]]:
        bad = [(k, "must not be empty, start or end with '/', or hold wildcards") for k in ("prefix", "device")
               if not getattr(self, k) or getattr(self, k).startswith("/") or getattr(self, k).endswith("/")
               or any(c in getattr(self, k) for c in "*$?#")]  # fmt: skip
        return bad


@dataclass(frozen=True)
class ControlConfig:
    """``[control]``: what remote clients may change."""

    allow_remote: bool = setting(False, doc="accept force, scene and parameter commands over zenoh")
    allow_unsafe_scenes: bool = setting(False, doc="let a remote scene set allow_unsafe_stiffness and lift the device's limits")
    scene_dir: str = setting("scenes", doc="a remote scene's meshes must lie in this folder (relative: from the config file's folder, else the repo)")
    force_ttl_max: float = setting(1.0, gt=0.0, le=10.0, doc="longest a remote force may last (s)")


@dataclass(frozen=True)
class RecordingConfig:
    """``[recording]``: where ``run --record`` writes its MCAP files."""

    directory: str = setting("recordings", doc="folder for recordings named by their start time")


@dataclass(frozen=True)
class FoxgloveConfig:
    """``[foxglove]``: the live view, served to Foxglove over its WebSocket protocol."""

    enabled: bool = setting(False, doc="serve the live view (run --foxglove, replay --foxglove)")
    host: str = setting("127.0.0.1", doc="address to listen on (beyond loopback, anyone who reaches it watches the device)")
    port: int = setting(8765, ge=0, le=65535, doc="TCP port (0: any free one, said at start)")
    tick_hz: float = setting(250.0, gt=0.0, le=4000.0, doc="rate of the tick channel, every tick's fields for plots (Hz)")
    display_hz: float = setting(60.0, ge=1.0, le=250.0, doc="rate of the 3D view's channels (Hz)")
    max_clients: int = setting(8, ge=1, le=256, doc="most viewers at once; beyond them, those longest without data are closed")
    handshake_timeout_s: float = setting(5.0, gt=0.0, le=60.0, doc="a connection that has not completed its WebSocket handshake in this long is closed (s)")
    stall_timeout_s: float = setting(10.0, gt=0.0, le=600.0, doc="a viewer that has taken no data for this long while some waits for it is closed (s)")


@dataclass(frozen=True)
class Ros2Config:
    """``[ros2]``: the device as a node on a ROS 2 graph over rmw_zenoh; no ROS is needed here."""

    enabled: bool = setting(False, doc="publish to ROS 2 and take its forces (run --ros2, replay --ros2)")
    router: str = setting("tcp/127.0.0.1:7447", doc="the rmw_zenoh router to join (rmw_zenohd's own endpoint)")
    domain_id: int = setting(-1, ge=-1, le=232, doc="ROS_DOMAIN_ID (-1: the environment's ROS_DOMAIN_ID, else 0)")
    namespace: str = setting("", doc="the node's namespace (empty: /<zenoh.device>, e.g. /omni0)")
    node: str = setting("omni_server", doc="the node's name")
    force_ttl_s: float = setting(0.1, gt=0.0, le=1.0, doc="a force from ROS lasts this long unless a new one comes (s)")
    tf_hz: float = setting(50.0, gt=0.0, le=1000.0, doc="rate of /tf (Hz)")
    router_wait_s: float = setting(3.0, gt=0.0, le=60.0, doc="how long to wait for the router at start (s)")

    def problems(self) -> list[tuple[str, str]]:
        bad = []
        if self.namespace and (not self.namespace.startswith("/") or self.namespace.endswith("/") or not NAME.match(self.namespace[1:])):
            bad.append(("namespace", "a ROS namespace: /, then names of letters, digits and _ separated by /"))
        if not NAME.match(self.node) or "/" in self.node:
            bad.append(("node", "a ROS node name: letters, digits and _, not starting with a digit"))
        return bad


#: A ROS name's tokens (design.ros2.org, "Topic and Service name mapping"): alphanumerics and
#: underscores, not starting with a digit, separated by slashes.
NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


@dataclass(frozen=True)
class TeleopConfig:
    """``[teleop]``: a master device the hand holds coupled to a slave it moves
    (rendering/coupling.py). Local: both devices of this server's ``[devices]``, named by
    ``master`` and ``slave``, coupled inside the servo tick with no delay. Remote: this server's
    one device is the ``role`` side, its ``peer`` a device of another server, and each tick's
    sample goes over a zenoh session of the link's own (transport/teleop.py), through a router
    when ``connect`` names one; the channel is kept passive (``tdpa``)."""

    master: str = setting("", doc="local: the master device's name, of [devices] (empty: no coupling)")
    slave: str = setting("", doc="local: the slave device's name, of [devices]")
    role: str = setting("", choices=("", "master", "slave"), doc="remote: this server's device's side (empty: not remote)")
    peer: str = setting("", doc="remote: the other side's device name, its [zenoh] device (keys <prefix>/<peer>/teleop)")
    mode: str = setting("peer", choices=("peer", "client"), doc="remote: the link's zenoh session mode (client: all through the router)")
    listen: tuple[str, ...] = setting((), doc="remote: endpoints the link listens on (the side the other connects to)")
    connect: tuple[str, ...] = setting((), doc="remote: endpoints the link connects to: the peer's listen, or a router")
    timeout_ms: float = setting(100.0, gt=0.0, le=10000.0, doc="remote: no sample this long and the coupling ramps out (ms)")
    ramp_s: float = setting(0.5, ge=0.0, le=10.0, doc="remote: the coupling ramps in and out over this long (s)")
    tdpa: bool = setting(True, doc="remote: the channel's time-domain passivity controller (off only to compare)")
    architecture: str = setting("position-position", choices=("position-position", "position-force"),
                                doc="position-position: the master feels the coupling spring; position-force: the slave's environment force")  # fmt: skip
    stiffness: float = setting(150.0, ge=0.0, doc="the coupling spring (N/m), at most both devices' max_stiffness")
    damping: float = setting(0.5, ge=0.0, doc="the coupling damper (N s/m), at most both devices' max_damping")
    position_scale: float = setting(1.0, gt=0.0, le=10.0, doc="slave motion per master motion")
    force_scale: float = setting(1.0, ge=0.0, le=10.0, doc="master force per slave force")
    clutch_button: int = setting(2, ge=0, le=3, doc="the master's buttons that decouple while held, as bits (1 grey, 2 white; 0: none)")

    @property
    def remote(self) -> bool:
        return bool(self.role)


@dataclass(frozen=True)
class BaseConfig:
    """``[base]``, and ``[devices.<name>.base]`` for each of several: where a device's base frame
    sits in the scene, so two arms can face each other across one table. The scene's frame is
    that of a device at the default, the origin: Y up, Z toward its user. The tick renders, and
    records the tip, proxy and force, in the scene's frame (servo/loop.py)."""

    position: tuple[float, float, float] = setting((0.0, 0.0, 0.0), doc="the base frame's origin in the scene (m)")
    yaw: float = setting(0.0, ge=-2 * math.pi, le=2 * math.pi, doc="the base frame's turn about the scene's Y axis (rad); pi faces the default device")

    @property
    def placed(self) -> bool:
        """Whether the base is anywhere but the scene's origin."""
        return self != BaseConfig()

    def pose(self):
        """(12,) kinematics.BASE_POSE, as the servo loop takes it."""
        from .kinematics import base_pose  # the kernels' module: a command that runs none loads no compiler

        return base_pose(self.position, self.yaw)

    def problems(self) -> list[tuple[str, str]]:
        if max(abs(v) for v in self.position) > MAX_BASE_M:
            return [("position", f"must be within {MAX_BASE_M:g} m of the scene's origin, got {list(self.position)}")]
        return []


#: How far from the scene's origin a device's base may sit (m): two arms across a wide table.
MAX_BASE_M = 2.0


@dataclass(frozen=True)
class DeviceEntry:
    """``[devices.<name>]``: one device of several, named by its table (the zenoh keys
    ``omni/<name>/...``, the ROS 2 namespace ``/<name>`` and the recording's topics). Its
    ``device`` and ``driver`` tables take the keys of ``[device]`` and ``[driver]``, whose values
    are its defaults."""

    name: str = setting("omni0", doc="the device's name")
    device: DeviceConfig = field(default_factory=DeviceConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    base: BaseConfig = field(default_factory=BaseConfig)
    scene: str = setting("", doc="the scene this device renders, a TOML path (empty: [scene] path, every device's)")
    group: str = setting("", doc="devices of one group stop together: a fault that zeroes one's force zeroes all of theirs (empty: a group of its own)")

    def problems(self) -> list[tuple[str, str]]:
        if not DEVICE_NAME.match(self.name):
            return [("name", f"a device's name is letters, digits and _, not starting with a digit, got {shown(self.name)}")]
        if self.group and not DEVICE_NAME.match(self.group):
            return [("group", f"a group's name is letters, digits and _, not starting with a digit, got {shown(self.group)}")]
        return []


#: A device's name: one zenoh key chunk and one ROS name token.
DEVICE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,62}$")
#: The most devices one server runs: one servo tick works them all.
MAX_DEVICES = 8


@dataclass(frozen=True)
class Config:
    """The whole configuration; one attribute per TOML table.

    A sink's section is the attribute of its name in ``sinks.SINKS`` (``zenoh``, ``recording``,
    ``foxglove``, ``ros2``), of that entry's settings class; a test keeps the two in step.
    ``devices`` holds the ``[devices.<name>]`` tables, in the file's order; with none, the server
    owns one device, ``[device]`` and ``[driver]``, named ``zenoh.device`` (``device_entries``).
    """

    device: DeviceConfig = field(default_factory=DeviceConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    base: BaseConfig = field(default_factory=BaseConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    devices: tuple[DeviceEntry, ...] = ()

    def problems(self) -> list[tuple[str, str]]:
        if self.devices and self.base.placed:
            return [("base", "places the one device: with [devices], each has its own [devices.<name>.base]")]
        return self._teleop_problems()

    def _teleop_problems(self) -> list[tuple[str, str]]:
        t = self.teleop
        if t.remote:
            return self._remote_teleop_problems()
        if t.peer:
            return [("teleop.peer", "names a remote side's peer: set teleop.role too, master or slave")]
        if not (t.master or t.slave):
            return []
        entries = {e.name: e for e in self.devices}
        for key, name in (("teleop.master", t.master), ("teleop.slave", t.slave)):
            if name not in entries:
                return [(key, f"names no device of [devices]: {shown(name)} (they are {', '.join(entries) or 'none'})")]
        if t.master == t.slave:
            return [("teleop.slave", "a device cannot be its own slave")]
        return self._gain_problems((entries[t.master].device, entries[t.slave].device), "the coupled devices'")

    def _remote_teleop_problems(self) -> list[tuple[str, str]]:
        t = self.teleop
        if t.master or t.slave:
            return [("teleop.role", "a remote side couples this server's one device: leave teleop.master and teleop.slave empty")]
        if self.devices:
            return [("teleop.role", "a remote side is this server's one device: not with [devices]")]
        if not t.peer or t.peer == self.zenoh.device or any(c in t.peer for c in "/*$?#"):
            return [("teleop.peer", f"must name the other side's device, not this one ({shown(self.zenoh.device)}), without '/' or wildcards, got {shown(t.peer)}")]
        if not (t.listen or t.connect):
            return [("teleop.connect", "the link needs an endpoint: connect to the peer's listen or to a router, or listen for the peer")]
        return self._gain_problems((self.device,), "the device's")

    def _gain_problems(self, devices, whose: str) -> list[tuple[str, str]]:
        t = self.teleop
        for key, value, limit in (("teleop.stiffness", t.stiffness, "max_stiffness"), ("teleop.damping", t.damping, "max_damping")):
            bound = min(getattr(d, limit) for d in devices)
            if value > bound:
                return [(key, f"{value:g} exceeds {whose} {limit}, {bound:g}")]
        return []

    def device_entries(self) -> tuple[DeviceEntry, ...]:
        """Every device this server owns: the ``[devices]`` tables, or the one default device."""
        return self.devices or (DeviceEntry(self.zenoh.device, self.device, self.driver, self.base),)


# --- what a user gives: files, TOML text, numbers; and how errors quote it back -----------------

#: The most characters of a user's value or key an error quotes: enough to recognise it, and a
#: refusal stays one short line whatever was sent.
QUOTE_CHARS = 80


class _Short(reprlib.Repr):
    def repr_int(self, x, level):
        # repr() raises past 4,300 digits, which a TOML hex literal reaches in 3,600 characters.
        return repr(x) if x.bit_length() <= 64 else f"<an integer of {x.bit_length()} bits>"


_SHORT = _Short()
_SHORT.maxstring = _SHORT.maxother = QUOTE_CHARS


def clipped(text: str, limit: int = QUOTE_CHARS) -> str:
    """``text`` as one line of at most ``limit`` characters: a quote in an error, a note."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def shown(value) -> str:
    """repr(value) of a value a user gave, at most QUOTE_CHARS characters, for an error line."""
    return clipped(_SHORT.repr(value))


def finite_number(value, refuse: Callable[[str], Exception]) -> float:
    """A TOML number (not a bool) as a finite float, else ``refuse(reason)`` is raised."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise refuse(f"must be a number, got {shown(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond any float
        number = math.inf
    if not math.isfinite(number):
        raise refuse(f"must be finite, got {shown(value)}")
    return number


#: The largest config or scene file read (bytes): far beyond any real one.
MAX_TOML_BYTES = 16_000_000

#: What a path may be instead of a regular file, each refused unread: a FIFO blocks its reader
#: until somebody writes, a device may never end.
_NOT_REGULAR = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
                (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device"))  # fmt: skip


def read_regular(path, fail: Callable[[str], Exception], max_bytes: int, bound: str) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` (``bound`` says whose limit).

    Anything else is refused: checked before it is opened, then opened without blocking and checked
    again (it may have been swapped meanwhile). Each refusal is ``fail(reason)``, raised; a reason
    never repeats the path, so a remote scene learns nothing of the server's file system.
    """

    def checked(st: os.stat_result) -> None:
        if not stat.S_ISREG(st.st_mode):
            kind = next((name for test, name in _NOT_REGULAR if test(st.st_mode)), "not a file")
            raise fail(f"is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise fail(f"is {st.st_size / 1e6:.1f} MB, more than the {max_bytes / 1e6:g} MB {bound}")

    try:
        checked(os.stat(path))
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise fail("not found") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL in the name
        raise fail(f"cannot be read: {getattr(e, 'strerror', None) or describe(e)}") from None
    with open(fd, "rb") as f:
        checked(os.fstat(fd))
        # In pieces, up to one past the bound: the file may grow meanwhile, and /proc's say size 0.
        chunks, size = [], 0
        while size <= max_bytes and (chunk := f.read(1 << 20)):
            chunks.append(chunk)
            size += len(chunk)
    if size > max_bytes:
        raise fail(f"is more than the {max_bytes / 1e6:g} MB {bound}")
    return b"".join(chunks)


def read_text(path, fail: Callable[[str], Exception], max_bytes: int = MAX_TOML_BYTES, bound: str = "a TOML file may be") -> str:
    """A config, scene or script file's text: a regular file (``read_regular``) of UTF-8."""
    data = read_regular(path, fail, max_bytes, bound)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise fail(f"is not UTF-8 text: byte {e.start} (line {line}) is 0x{data[e.start]:02x}") from None


def toml_table(text: str, fail: Callable[[str], Exception], *, lenient: bool = False) -> dict | None:
    """TOML ``text`` (a config, a ``--set`` value, a scene) as its table, within ``bounded``'s limits.

    The limits are checked on the text, then on the table: a dotted key nests without brackets,
    and a string can hide brackets from the text's scan. Every failure is ``fail(reason)``, raised,
    with tomllib's line where it gives one. ``lenient``: None for text that is not TOML (a
    ``--set`` value, then read as text); the limits still hold.
    """
    if (why := excess(text)) is not None:
        raise fail(f"not accepted as TOML: {why}")
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        if lenient:
            return None
        raise fail(f"not valid TOML: {e}") from None
    except RecursionError:
        raise fail(f"not accepted as TOML: nested more than {MAX_DEPTH} deep") from None
    except ValueError:  # tomllib's only other one: int() past Python's int_max_str_digits
        raise fail(f"not accepted as TOML: an integer of more than {sys.get_int_max_str_digits()} digits") from None
    if _nested_deeper(table, MAX_DEPTH):
        raise fail(f"not accepted as TOML: nested more than {MAX_DEPTH} deep")
    return table


def _nested_deeper(table: dict, limit: int) -> bool:
    """Whether tables and arrays nest more than ``limit`` deep in ``table`` (walked without
    recursion: that is what it guards)."""
    stack = [(table, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > limit:
            return True
        items = node.values() if isinstance(node, dict) else node
        stack.extend((v, depth + 1) for v in items if isinstance(v, (dict, list)))
    return False


# --------------------------------------------------------------------------------------------


def load_config(path: str | Path | None = None, overrides: typing.Iterable[str] = ()) -> Config:
    """Read ``path`` (or the built-in defaults when None) and apply ``key=value`` overrides."""
    if path is None:
        source, table = DEFAULTS_SOURCE, {}
    else:
        source = str(path)
        fail = partial(ConfigError, source, "")
        table = toml_table(read_text(path, lambda why: fail(f"file {why}")), fail)
    return config_from_table(table, source, overrides)


def config_from_table(table: dict, source: str, overrides: typing.Iterable[str] = ()) -> Config:
    """A Config from a TOML-shaped table (a file's, or a recording's), with ``key=value`` overrides.

    Keys of the older layout (``MOVED``) are moved to their place first, in the table and in the
    overrides each on its own, so an override still wins over the file whichever layout each uses.
    """
    _move_old_keys(table, source)
    parsed = [parse_override(item) for item in overrides]
    overridden = set()
    for key, value in _moved_overrides(parsed):
        _set_dotted(table, key, value)
        overridden.add(key)

    def source_of(key: str) -> str:
        return SET_SOURCE if key in overridden else source

    return _build(Config, table, "", source_of)


def parse_override(item: str) -> tuple[str, Any]:
    """``device.max_force=2.0`` -> ("device.max_force", 2.0); the value is read as TOML, else as text."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(SET_SOURCE, clipped(item), "expected KEY=VALUE with a dotted key, e.g. device.max_force=2.0")
    table = toml_table(f"v = {text}", partial(ConfigError, SET_SOURCE, clipped(key)), lenient=True)
    return key, text.strip() if table is None else table["v"]


#: Keys of an older layout -> where they are now. Before each driver had its own table, ``[driver]``
#: held every driver's settings side by side. A file, a recording or a ``--set`` that still uses
#: one loads as if it used the new key, with one ``ConfigWarning`` per key; using both is an error.
MOVED = {
    f"driver.{name}": f"driver.{driver}.{name}"
    for driver, names in (
        ("sim", ("script", "operator", "script_file", "press_force", "hand_stiffness", "hand_damping")),
        ("openhaptics", ("library", "device_name", "position_tolerance")),
    )
    for name in names
}


#: Keys an older version read and this one has no use for -> why. They load with one
#: ``ConfigWarning`` each and are dropped, so older files and recordings still load.
RETIRED = {"servo.stale_geometry_ms": "the loop no longer waits on the scene thread (docs/rendering.md)"}


def _retired(source: str, key: str) -> None:
    warnings.warn(f"{source}: {key} is no longer used: {RETIRED[key]} (ignored)", ConfigWarning, stacklevel=4)


def _moved(source: str, old: str, new: str) -> None:
    warnings.warn(f"{source}: {old} moved to {new} (accepted)", ConfigWarning, stacklevel=4)


def _both(source: str, old: str, new: str) -> ConfigError:
    return ConfigError(source, old, f"set both as {old} and as {new}: keep only {new}")


def _move_old_keys(table: dict, source: str) -> None:
    """Move the ``MOVED`` keys of one source's table to their new place, in place."""
    for old, new in MOVED.items():
        *old_parents, old_leaf = old.split(".")
        *new_parents, new_leaf = new.split(".")
        holder = _table_at(table, old_parents)
        if holder is None or old_leaf not in holder:
            continue
        target = table
        for i, part in enumerate(new_parents):
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                where = ".".join(new_parents[: i + 1])
                raise ConfigError(source, where, f"must be a table, got {type(target).__name__}")
        if new_leaf in target:
            raise _both(source, old, new)
        target[new_leaf] = holder.pop(old_leaf)
        _moved(source, old, new)
    for key in RETIRED:
        *parents, leaf = key.split(".")
        holder = _table_at(table, parents)
        if holder is not None and leaf in holder:
            del holder[leaf]
            _retired(source, key)


def _table_at(table: dict, parts: list[str]) -> dict | None:
    node = table
    for part in parts:
        node = node.get(part) if isinstance(node, dict) else None
    return node if isinstance(node, dict) else None


def _moved_overrides(parsed: list[tuple[str, Any]]) -> list[tuple[str, Any]]:
    """The ``--set`` overrides with the ``MOVED`` keys renamed: one warning per key, however often set."""
    keys = {key for key, _ in parsed}
    renamed, warned = [], set()
    for key, value in parsed:
        if key in RETIRED:
            if key not in warned:
                _retired(SET_SOURCE, key)
                warned.add(key)
            continue
        if key in MOVED:
            if MOVED[key] in keys:
                raise _both(SET_SOURCE, key, MOVED[key])
            if key not in warned:
                _moved(SET_SOURCE, key, MOVED[key])
                warned.add(key)
            key = MOVED[key]
        renamed.append((key, value))
    return renamed


def _set_dotted(table: dict, key: str, value) -> None:
    *parents, leaf = key.split(".")
    node = table
    for i, part in enumerate(parents):
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(SET_SOURCE, clipped(".".join(parents[: i + 1])), "is a value, not a table")
    node[leaf] = value


def _build(cls, table, prefix: str, source_of):
    def dotted(name: str) -> str:
        return f"{prefix}.{name}" if prefix else name

    if not isinstance(table, dict):
        raise ConfigError(source_of(prefix), prefix, f"must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in table:
        if key not in fields:
            raise ConfigError(source_of(dotted(key)), clipped(dotted(key)), f"unknown key (expected one of: {', '.join(fields)})")
    defaults = cls.defaults_for(table) if hasattr(cls, "defaults_for") else {}
    values = {}
    for name, f in fields.items():
        key = dotted(name)
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            values[name] = _build(kind, table.get(name, {}), key, source_of)
            continue
        if kind == tuple[DeviceEntry, ...]:
            values[name] = _devices(table, source_of)
            continue
        if name in table:
            values[name] = _coerce(table[name], kind, f.metadata, key, source_of(key))
        elif name in defaults:
            values[name] = defaults[name]
    obj = cls(**values)
    for name, reason in obj.problems() if hasattr(obj, "problems") else ():
        raise ConfigError(source_of(dotted(name)), dotted(name), reason)
    return obj


def _devices(table: dict, source_of) -> tuple[DeviceEntry, ...]:
    """The ``[devices.<name>]`` tables of the config ``table``, each built over the config's own
    ``[device]`` and ``[driver]``. A recording keeps them as a list of tables with a ``name``."""
    given = table.get("devices", {})
    if isinstance(given, (list, tuple)):  # as dataclasses.asdict wrote them, and JSON kept them
        if not all(isinstance(t, dict) and isinstance(t.get("name"), str) for t in given):
            raise ConfigError(source_of("devices"), "devices", "a list of device tables must give each a name")
        given = {t["name"]: {k: v for k, v in t.items() if k != "name"} for t in given}
    if not isinstance(given, dict):
        raise ConfigError(source_of("devices"), "devices", f"must be a table of device tables ([devices.<name>]), got {shown(given)}")
    if len(given) > MAX_DEVICES:
        raise ConfigError(source_of("devices"), "devices", f"at most {MAX_DEVICES} devices, got {len(given)}")
    entries = []
    for name, own in given.items():
        key = f"devices.{clipped(str(name))}"
        if not isinstance(own, dict):
            raise ConfigError(source_of(key), key, f"must be a table, got {shown(own)}")
        if "name" in own and not isinstance(table.get("devices"), (list, tuple)):
            raise ConfigError(source_of(f"{key}.name"), f"{key}.name", "a device is named by its table, [devices.<name>]")
        merged = {**own, **{part: _merged(table.get(part, {}), own.get(part, {})) for part in ("device", "driver")}}
        entries.append(_build(DeviceEntry, {"name": name, **merged}, key, source_of))
    _check_apart(entries, source_of)
    return tuple(entries)


def _merged(under: dict, over: dict) -> dict:
    """``over`` on top of ``under``, table by table (a device's ``[driver.sim]`` over the config's)."""
    if not isinstance(under, dict) or not isinstance(over, dict):
        return over
    return {**under, **{k: _merged(under.get(k, {}), v) if isinstance(v, dict) else v for k, v in over.items()}}


def _check_apart(entries: list[DeviceEntry], source_of) -> None:
    """Refuse two devices that would be one (one OpenHaptics device opened twice), and devices of
    two driver kinds: one loop runs them all, and its code is built for one kind."""
    seen: dict[str, str] = {}
    for e in entries:
        if e.driver.kind != entries[0].driver.kind:
            key = f"devices.{e.name}.driver.kind"
            raise ConfigError(source_of(key), key, f"{e.driver.kind!r}, but device {entries[0].name!r} is {entries[0].driver.kind!r}: the devices of one server share a driver kind")
        if e.driver.kind != "openhaptics":
            continue
        key = f"devices.{e.name}.driver.openhaptics.device_name"
        other = seen.setdefault(e.driver.openhaptics.device_name, e.name)
        if other != e.name:
            raise ConfigError(source_of(key), key, f"device {other!r} opens {e.driver.openhaptics.device_name!r} already: two devices cannot share one")


def _coerce(value, kind, meta, key: str, source: str):
    def fail(reason: str):
        raise ConfigError(source, key, reason)

    origin = typing.get_origin(kind)
    if origin is tuple and typing.get_args(kind)[-1] is Ellipsis:
        item = typing.get_args(kind)[0]
        if not isinstance(value, (list, tuple)):
            fail(f"must be a list, got {shown(value)}")
        return tuple(_coerce(v, item, {}, key, source) for v in value)
    if origin is tuple:
        items = typing.get_args(kind)
        if not isinstance(value, (list, tuple)) or len(value) != len(items):
            fail(f"must be a list of {len(items)} numbers, got {shown(value)}")
        return tuple(_coerce(v, t, {}, key, source) for v, t in zip(value, items))
    if kind is bool:
        if not isinstance(value, bool):
            fail(f"must be true or false, got {shown(value)}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"must be an integer, got {shown(value)}")
    elif kind is float:
        value = finite_number(value, partial(ConfigError, source, key))
    elif kind is str:
        if not isinstance(value, str):
            fail(f"must be a string, got {shown(value)}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        fail(f"must be one of {', '.join(map(repr, meta['choices']))}, got {shown(value)}")
    if meta.get("gt") is not None and not value > meta["gt"]:
        fail(f"must be greater than {meta['gt']}, got {shown(value)}")
    if meta.get("ge") is not None and not value >= meta["ge"]:
        fail(f"must be at least {meta['ge']}, got {shown(value)}")
    if meta.get("le") is not None and not value <= meta["le"]:
        fail(f"must be at most {meta['le']}, got {shown(value)}")
    return value
