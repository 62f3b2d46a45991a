"""The daemon: Config -> load (scene, driver, shared memory) -> Server.start / stop.

Threads: the servo loop (one nogil numba call, servo/thread.py), the scene feed (which objects
are near) and the edge (ring -> sinks); the CLI's main thread handles signals and prints the
status line (cli.py). A server goes through a lifecycle of named states (lifecycle.py): configure
(place the process around the servo, compile the loop), activate (open the device, start the
threads and sinks, the loop last), then deactivate and shutdown undo them in reverse order, so
stopping always goes the same way: the force ramps to zero, the loop stops, the sinks close, the
edge drains, the driver closes.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np

from . import kinematics as kin
from . import first_start, outcome
from .outcome import component
from .commands import ServerCommands
from .config import Config
from .drivers import driver_class
from .errors import ConfigError, OmniError, SceneError
from .lifecycle import Lifecycle, Step
from .notes import Notes
from .scene import SceneLimits, load_scene
from .rendering.coupling import ARCHITECTURES, CP, LOCAL, ROLES, coupling_params, coupling_state, peer_link
from .servo import clock
from .servo import loop as L
from .servo.edge import Edge, Feeder, Sink, Stats
from .servo.feed import SceneFeed
from .servo.params import assemble
from .servo.scheduled import ScheduledLoop, scheduled_tick
from .servo.scheduling import Placement
from .servo.shared import FB, FEEDBACK, Geometry, GeometryExchange, MeshArena, Ring, every_object
from .servo.thread import ServoThread

REPO = Path(__file__).resolve().parents[1]


def resolve(path: str, config_dir: Path | None) -> Path:
    """A relative path from the config file's folder, the working directory or the repository."""
    p = Path(path)
    if p.is_absolute():
        return p
    for base in ([config_dir] if config_dir else []) + [Path.cwd(), REPO]:
        if (base / p).exists():
            return base / p
    return p


def teleop_coupling(config: Config) -> np.ndarray:
    """The coupling of ``[teleop]`` (rendering/coupling.py PARAMS), by the devices' indices; a
    remote side's own device is index 0, its peer -1."""
    t = config.teleop
    if t.remote:
        master, slave = (0, -1) if t.role == "master" else (-1, 0)
        remote = {"role": ROLES[t.role], "timeout": t.timeout_ms * 1e-3, "ramp": t.ramp_s, "tdpa": t.tdpa}
    elif t.master:
        names = [e.name for e in config.device_entries()]
        master, slave, remote = names.index(t.master), names.index(t.slave), {}
    else:
        return coupling_params()
    return coupling_params(master, slave, ARCHITECTURES[t.architecture], t.stiffness, t.damping, t.position_scale, t.force_scale,
                           t.clutch_button, **remote)  # fmt: skip


class Server(ServerCommands):
    """The daemon for one device: it loads the scene and the driver, builds the memory the loop
    shares with the shell (docs/architecture.md), and owns the threads: the servo loop, the
    scene feed, the edge and whatever is attached (the zenoh bridge, a recorder).

    ``start()`` configures and activates it: the device opens and every part starts, or none
    does. ``stop()`` undoes both: the force ramps out, the loop stops, everything closes; it
    returns the run's summary. Commands (commands.ServerCommands) may come from any thread.
    """

    def __init__(self, config: Config, *, config_dir: Path | None = None, scene=None, driver=None, sinks: list[Sink] = ()):
        if config.devices:
            # Refused, never dropped: a server that ran [device] instead would feel like the wrong limits.
            raise ConfigError("config", "devices", "a Server runs one device: several are a rig.Rig's")
        if config.driver.sim.script_file:  # found as a scene is: from the config file's folder first
            sim = replace(config.driver.sim, script_file=str(resolve(config.driver.sim.script_file, config_dir)))
            config = replace(config, driver=replace(config.driver, sim=sim))
        self.config = config
        self.scene_dir = resolve(config.control.scene_dir, config_dir)  # where remote scenes' meshes may come from
        c = config.servo
        self.period_ns = int(round(1e9 / c.rate_hz))
        self.scene_limits = SceneLimits(max_triangles=config.scene.max_triangles, max_mesh_bytes=int(config.scene.max_mesh_mb * 1e6))
        self.scene = scene if scene is not None else load_scene(resolve(config.scene.path, config_dir), config.device, self.scene_limits)
        self.driver = driver if driver is not None else driver_class(config.driver.kind).from_config(config, self.scene)
        self.arm, self.placement = config.device.arm, Placement(c)
        self.base_pose = config.base.pose()  # where the device sits in the scene (kinematics.BASE_POSE)
        self.servo_cpu = self.placement.cpu
        # The device's own limits join the configuration's once it is open (``_open_device``).
        self.params = assemble(config, self.driver.device_info(), pinned=self.servo_cpu is not None)
        self.control, self.safety = self.params.control, self.params.safety
        self.feedback = FEEDBACK.new()  # the tip and proxy are set at start, once the device is open
        self.feedback.i8[FB.tick] = -1
        self.loop_state = L.loop_state()
        self.ring = Ring(c.ring_size)
        max_objects = max(64, len(self.scene.objects))
        self.exchange = GeometryExchange(max_objects, max(16, len(self.scene.effects)))
        self.arena = MeshArena(config.scene.max_triangles, max_objects)
        if not self.arena.fits(self.scene.mesh):
            raise SceneError(self.scene.source, None, None, f"{len(self.scene.tris)} triangles: more than scene.max_triangles ({self.arena.max_tris})")
        self.feed = SceneFeed(self.scene, self.exchange, self.arena, self.feedback, config.scene.local_radius, config.scene.refresh_hz)
        self.stats = Stats(self.period_ns)
        self.edge = Edge(self.ring, self.control, [self.stats, *sinks], interval_s=c.edge_interval_us * 1e-6)
        self.servo = ServoThread(self._run_loop, self.servo_cpu, c)
        self.lifecycle = Lifecycle()
        self.attachments: list = []  # things with start() and close(), e.g. the zenoh bridge
        self.notes = Notes()  # commands and refusals, for a recording's log and a live view's
        # The loop's clock (CLOCK_MONOTONIC) to wall-clock time, as a recording and a view stamp messages.
        self.clock_offset_ns = time.time_ns() - clock.python_monotonic_ns()
        self._commands = threading.Lock()  # scene loads and parameter changes, one at a time
        self.failed: OmniError | None = None  # the failure that stopped the run, if one did
        self._followers: list[Server] = []  # servers of other devices whose loops this one's runs (lead)
        self._groups = None
        self.coupling_state = coupling_state()
        self.link = peer_link()  # a remote teleoperation peer's samples (transport/teleop.py)
        # A remote side's coupling is its own; a local pair's is set by the rig (lead).
        if config.teleop.remote and self.driver.owns_clock:
            raise ConfigError("config", "teleop.role", f"the {self.driver.name} driver's device cannot be coupled yet: its scheduler runs it")
        self.lead([], np.zeros(1, dtype=np.int64), teleop_coupling(config) if config.teleop.remote else None)
        self.several = False  # one of several devices of one loop (lead): shown under its name
        self.zenoh_session = None  # a session to share, set by a rig: the leading device's bridge's
        self.view_server = None  # the same for the Foxglove view (transport/foxglove.py ViewServer)

    @property
    def limits(self):
        """The limits in force and the device's capabilities (device.DeviceInfo)."""
        return self.params.limits

    def attach(self, sink_and_service, interval_s: float | None = None) -> None:
        """Add a sink with start() and close() (a publisher), fed on a thread and ring reader of its
        own (servo/edge.py ``Feeder``): each tick as it comes, or what came every ``interval_s``."""
        self.attachments.append(Feeder(self.ring, sink_and_service, self.period_ns, interval_s))

    def add_service(self, service) -> None:
        """Add something with start() and close() that reads the ring on its own (a recorder)."""
        self.attachments.append(service)

    def _args(self) -> L.LoopArgs:
        geometry = Geometry(self.exchange.shared, self.exchange.private, self.arena.slots, every_object(self.exchange.max_objects))
        servo = L.Servo(self.driver.io, L.arm_params(self.arm), self.base_pose, self.control, self.safety, self.loop_state)
        return L.LoopArgs(servo, self.feedback, geometry, self.ring.arrays)

    def lead(self, followers: list["Server"], groups, coupling=None) -> None:
        """Run the loops of ``followers`` (servers of other devices, ``follow``-started) in this
        one's servo loop (loop.run_rig), with ``groups`` (n,) int64 the fault group of each device,
        this one first (rig.py), and ``coupling`` (rendering/coupling.py PARAMS) coupling two of
        them, if given. A driver that keeps its own clock runs them all in its scheduler's one
        callback instead."""
        self._followers, self._groups = followers, groups
        self._coupling = coupling_params() if coupling is None else coupling.copy()
        self._coupled = coupling is not None
        if self.remote:  # the channel's damper is held to the device's own bound
            self._coupling[CP.max_damping] = self.control.f8[L.CT.max_damping]
        for server in self.devices():
            server.several = len(followers) > 0

    def follow(self, duration_s: float | None = None) -> None:
        """Start as a follower: open the device and start every thread but the loop, which the
        leading server's servo thread runs (``lead``)."""
        self._limit_duration(duration_s)
        self.lifecycle.run("configure", [Step("servo loop", self.ring.prefault)])
        self.lifecycle.run("activate", self._activation())

    @property
    def remote(self) -> bool:
        """Whether this server's device is one side of a remote teleoperation pair."""
        return self._coupling[CP.role] != LOCAL

    def _rig(self) -> tuple:
        return (self._args(), *(f._args() for f in self._followers))

    def _rig_args(self) -> tuple:
        """run_rig's arguments; a rig without a coupling compiles without its code."""
        return self._rig(), self._groups, self._coupling if self._coupled else None, self.coupling_state, self.link

    def _run_loop(self) -> int:
        """The loop, on the servo thread: on the device's own clock or the loop's, with the
        devices it leads; the ticks run."""
        if self.driver.owns_clock:
            return self.driver.run_scheduled([(s.driver, ScheduledLoop(s._args())) for s in self.devices()], self._groups)
        return L.run_rig(*self._rig_args())

    def compile(self) -> float:
        """Compile (or load from cache) the loop for these arguments; returns the seconds it took."""
        t0 = time.perf_counter()
        if self.driver.owns_clock:
            scheduled_tick()
        else:
            L.run_rig.compile(tuple(numba.typeof(a) for a in self._rig_args()))
        first_start.mark_warm()
        return time.perf_counter() - t0


    def start(self, duration_s: float | None = None) -> None:
        """Configure and activate: open the device and start the threads and attachments. If a
        step fails, what did start is undone (the force ramps out) and the error names the step."""
        self._limit_duration(duration_s)
        self.lifecycle.run("configure", [
            Step("scheduling", self.placement.take, self.placement.undo, undo_failed=True),
            Step("servo loop", self.ring.prefault),
            Step("servo loop", self.compile)])  # fmt: skip
        self.lifecycle.run("activate", [
            *self._activation(),
            Step("servo loop", self.servo.start, self._stop_loop),
            Step("keeper", lambda: self.placement.settle(self.servo.tid, self.servo.realtime, self.driver.owns_clock),
                 self.placement.unsettle)])  # fmt: skip

    def _limit_duration(self, duration_s: float | None) -> None:
        if duration_s is not None:
            self.control.i8[L.CT.max_ticks] = int(round(duration_s * 1e9 / self.period_ns))

    def _activation(self) -> list[Step]:
        """Activation up to the loop: the device, the scene and edge threads, the attachments."""
        return [
            Step("device", self._open_device, self.driver.close),
            Step("scene thread", self.feed.start, self.feed.stop),
            Step("edge thread", self.edge.start, self.edge.stop),
            # Before the first tick, so a publisher's first message is not late.
            *(Step(component(a), a.start, a.close) for a in self.attachments)]  # fmt: skip

    def _open_device(self) -> None:
        """Open the device; from now on its own limits bound every scene and parameter too."""
        self.driver.open()
        self.params.hold_to(self.driver.device_info())
        self.feed.hold_materials_to(*self.params.material_limits)
        self.start_tip = kin.to_scene(self.base_pose, kin.forward(self.driver.initial_q(), self.arm))  # (3,) m, kept in recordings
        self.feedback.f8[FB.tip : FB.tip + 3] = self.feedback.f8[FB.proxy : FB.proxy + 3] = self.start_tip

    def _stop_loop(self) -> None:
        self.request_stop()
        self.servo.join(10.0)

    def request_stop(self) -> None:
        """Ask the loop to ramp the force out and stop, the devices it leads' too."""
        self.control.i8[L.CT.stop] = 1
        for follower in self._followers:
            follower.request_stop()

    def running(self) -> bool:
        return self.servo.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        self.servo.join(timeout)
        return not self.servo.is_alive()

    def stop(self) -> dict:
        """Deactivate and shut down (the force ramps out first); returns the summary. Safe to
        call again, and before everything started."""
        self.request_stop()
        self.lifecycle.deactivate()
        self.lifecycle.shutdown()
        return self.summary()


    def devices(self) -> list["Server"]:
        """The servers of the devices this one's loop runs: itself, then those it leads."""
        return [self, *self._followers]

    def parts(self) -> list["Server"]:
        """The servers of the devices run: this one (a rig.Rig has several)."""
        return [self]

    def take_error(self) -> OmniError | None:
        """The driver's error that ended the run, if one did."""
        return self.driver.take_error()

    def failure(self) -> OmniError | None:
        """The first failed part that must stop the run, or None (outcome.failure)."""
        return outcome.failure(self)

    def recording_stopped(self) -> str | None:
        """Why a recorder stopped early, or None (outcome.recording_stopped)."""
        return outcome.recording_stopped(self)

    def driver_description(self) -> dict:
        """The driver's description and the limits its device reported (a re-simulation keeps to them)."""
        return {**self.driver.describe(), "limits": self.driver.device_info().limits()}

    @property
    def dropped_records(self) -> int:
        """Records the edge lost to the ring wrapping before it read them."""
        return self.edge.reader.missed

    @property
    def warnings(self) -> list[str]:
        return [*self.placement.warnings, *self.servo.warnings, *self.lifecycle.warnings]

    def summary(self) -> dict:
        """What the run came to (outcome.summary); it keeps the failure in ``failed``."""
        return outcome.summary(self)
