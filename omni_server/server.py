"""The daemon: Config -> load (scene, driver, shared memory) -> Server.run.

Threads: the servo loop (one nogil numba call), the scene feed (which objects are near) and the edge
(ring -> sinks); the CLI's main thread handles signals and prints the status line (cli.py).
Stopping always goes the same way: the force ramps to zero, the loop stops, the edge drains, the
driver closes.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numba
import numpy as np

from . import commands
from . import kinematics as kin
from .config import Config
from .drivers import driver_class
from .errors import ComponentError, OmniError, SceneError, describe
from .notes import Notes
from .rendering.safety import SP
from .scene import SceneLimits, load_scene
from .servo import clock, scheduling
from .servo import loop as L
from .servo.edge import Edge, Feeder, Sink, Stats
from .servo.feed import SceneFeed
from .servo.scheduled import ScheduledLoop
from .servo.params import hold_to_limits, limits_in_force, material_limits, servo_arrays
from .servo.shared import FB, FEEDBACK, Geometry, GeometryExchange, MeshArena, Ring, Shared, every_object

REPO = Path(__file__).resolve().parents[1]
#: How long a thread may hold the GIL while another waits for it (s), while a server runs.
GIL_SWITCH_S = 0.0005


def resolve(path: str, config_dir: Path | None) -> Path:
    """A relative path from the config file's folder, the working directory or the repository."""
    p = Path(path)
    if p.is_absolute():
        return p
    for base in ([config_dir] if config_dir else []) + [Path.cwd(), REPO]:
        if (base / p).exists():
            return base / p
    return p


class Server:
    """The daemon for one device: it loads the scene and the driver, builds the memory the loop
    shares with the shell (docs/architecture.md), and owns the threads: the servo loop, the
    scene feed, the edge and whatever is attached (the zenoh bridge, a recorder).

    ``start()`` opens the device and starts them all, or none; ``stop()`` ramps the force out,
    stops the loop and closes everything, and returns the run's summary. Commands
    (``apply_force``, ``load_scene_text``, ``set_params``) may come from any thread.
    """

    def __init__(self, config: Config, *, config_dir: Path | None = None, scene=None, driver=None, sinks: list[Sink] = ()):
        self.config = config
        c = config.servo
        self.period_ns = int(round(1e9 / c.rate_hz))
        self.config_dir = config_dir
        self.scene_limits = SceneLimits(max_triangles=config.scene.max_triangles, max_mesh_bytes=int(config.scene.max_mesh_mb * 1e6))
        self.scene = scene if scene is not None else load_scene(resolve(config.scene.path, config_dir), config.device, self.scene_limits)
        self.driver = driver if driver is not None else driver_class(config.driver.kind).from_config(config, self.scene)
        self.arm = config.device.arm
        self.servo_cpu = self.pinned_cpu(config)
        self.control, self.safety = servo_arrays(config, pinned=self.servo_cpu is not None)
        self.limits = limits_in_force(config, {})  # the device's own join them once it is open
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
        self._affinity: set[int] | None = None  # the calling thread's, while start() has it off the servo's CPU
        self._switch_s: float | None = None  # the process's GIL switch interval before start()
        self.ticks = 0
        self.attachments: list = []  # things with start() and close(), e.g. the zenoh bridge
        self.warnings: list[str] = []
        self.notes = Notes()  # commands and refusals, for a recording's log and a live view's
        # The loop's clock (CLOCK_MONOTONIC) to wall-clock time, as a recording and a view stamp messages.
        self.clock_offset_ns = time.time_ns() - clock.python_monotonic_ns()
        self._commands = threading.Lock()  # scene loads and parameter changes, one at a time
        self.loop_error: BaseException | None = None
        self.failed: OmniError | None = None  # the failure that stopped the run, if one did
        self._started: list = []  # the attachments started so far, to close on the way out
        self._opened = False  # the driver is open: close it on the way out
        self.policy_applied = threading.Event()  # the servo thread is pinned and scheduled
        self.realtime = False  # the servo thread runs SCHED_FIFO
        self.servo_tid: int | None = None
        self.keeper = None  # the process that keeps the servo's CPU from idling (servo.keep_cpu_busy)
        self.servo_switches: dict[str, float] = {}  # the servo thread's context switches per second
        self._thread = threading.Thread(target=self._loop, name="omni-servo", daemon=True)

    def attach(self, sink_and_service, interval_s: float | None = None) -> None:
        """Add a sink that also has start() and close() (a publisher). It gets the ticks on its own
        thread from its own reader of the ring (servo/edge.py ``Feeder``), so however slow it is,
        it holds up nothing else: each tick as it comes, or what came every ``interval_s``."""
        self.attachments.append(Feeder(self.ring, sink_and_service, self.period_ns, interval_s))

    def add_service(self, service) -> None:
        """Add something with start() and close() that reads the ring on its own (a recorder)."""
        self.attachments.append(service)

    # -- the loop ------------------------------------------------------------------------------

    def _args(self) -> L.LoopArgs:
        geometry = Geometry(self.exchange.shared, self.exchange.private, self.arena.slots, every_object(self.exchange.max_objects))
        return L.LoopArgs(self.driver.io, self.arm.params, Shared(self.control, self.safety, self.feedback), geometry,
                          self.ring.arrays, self.loop_state)  # fmt: skip

    def compile(self) -> float:
        """Compile (or load from cache) the loop for these arguments; returns the seconds it took."""
        t0 = time.perf_counter()
        L.run_loop.compile((numba.typeof(self._args()),))
        return time.perf_counter() - t0

    def _loop(self) -> None:
        c = self.config.servo
        try:
            self.servo_tid = scheduling.current_tid()
            scheduling.name_thread()
            if self.servo_cpu is not None and (warning := scheduling.pin_thread(self.servo_cpu)):
                self.warnings.append(warning)
            warning = scheduling.make_realtime(c.priority) if c.realtime else None
            self.realtime = c.realtime and warning is None
            if warning:
                self.warnings.append(warning)
            scheduling.tight_timer()
            self.policy_applied.set()
            args = self._args()
            before, t0 = scheduling.status(self.servo_tid), time.monotonic()
            self.ticks = self.driver.run_scheduled(ScheduledLoop(args)) if self.driver.owns_clock else L.run_loop(args)
            after, seconds = scheduling.status(self.servo_tid), time.monotonic() - t0
            self.servo_switches = {key: (after[key] - before[key]) / max(seconds, 1e-9) for key in ("voluntary", "involuntary")}
        except BaseException as e:
            self.loop_error = e
        finally:
            self.policy_applied.set()

    # -- lifecycle -----------------------------------------------------------------------------

    @staticmethod
    def pinned_cpu(config: Config) -> int | None:
        """The CPU the loop will be pinned to, or None."""
        c = config.servo
        cpus = sorted(scheduling.PROCESS_CPUS)
        if not c.pin or len(cpus) < 2:
            return None
        return c.cpu if c.cpu >= 0 else cpus[-1]

    def start(self, duration_s: float | None = None) -> None:
        """Open the device and start the threads and attachments. If a part fails to start, what
        did start is stopped again (the force ramps out) and a ComponentError names the part."""
        scheduling.SERVO_CPU[:] = [] if self.servo_cpu is None else [self.servo_cpu]
        if self.servo_cpu is not None and self._affinity is None:
            # Threads and processes made from here on (the feed, the edge, zenoh's) inherit the
            # creating thread's CPU affinity: keep them all off the servo's CPU.
            self._affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(scheduling.PROCESS_CPUS) - {self.servo_cpu})
        if self._switch_s is None:
            # A thread that wants the GIL waits for the holder to let go, by default up to 5 ms: the
            # zenoh feeder's latency is at stake while the live view or the recorder holds it.
            # (bench view: the state's p99 beside a served view 1025 -> 787 us, with a viewer 2514 -> 1398 us.)
            self._switch_s = sys.getswitchinterval()
            sys.setswitchinterval(GIL_SWITCH_S)
        c = self.config.servo
        if c.lock_memory and (warning := scheduling.lock_memory()):
            self.warnings.append(warning)
        self.ring.prefault()
        if duration_s is not None:
            self.control.i8[L.CT.max_ticks] = int(round(duration_s * 1e9 / self.period_ns))
        part = "servo loop"
        try:  # from here on a failure undoes all of the above too: the keeper, the CPUs, the locks
            self.compile()
            part = "device"
            self.driver.open()
            self._opened = True
            self._device_limits()
            # The first cover is centred on the tip as the device reports it once open.
            self.start_tip = kin.forward(self.driver.initial_q(), self.arm)  # (3,) m, kept in recordings
            self.feedback.f8[FB.tip : FB.tip + 3] = self.feedback.f8[FB.proxy : FB.proxy + 3] = self.start_tip
            part = "scene thread"
            self.feed.start()
            part = "edge thread"
            self.edge.start()
            for a in self.attachments:  # before the first tick, so a publisher's first message is not late
                part = component(a)
                a.start()
                self._started.append(a)
            part = "servo loop"
            self._thread.start()
            self.policy_applied.wait(10.0)
            if c.keeper and self.servo_cpu is not None and self.keeper is None:  # its policy follows the servo's
                self.keeper = scheduling.start_keeper(self.servo_cpu, beside_fifo=self.realtime)
            # Every other thread, those made before the server (zenoh's, numba's) too.
            scheduling.clear_cpu(self.servo_cpu, keep=self.servo_tid, reset_policy=not self.driver.owns_clock)
        except BaseException as e:
            self._shutdown()
            if isinstance(e, OmniError):
                raise
            raise ComponentError(part, f"could not start: {describe(e)}") from None

    def _device_limits(self) -> None:
        """Use the lower of the device's own limits and the configuration's, from now on: scenes
        loaded later and parameters set later are held to them too."""
        self.limits = limits_in_force(self.config, self.driver.limits)
        hold_to_limits(self.limits, self.control, self.safety)
        self.feed.hold_materials_to(*material_limits(self.driver.limits))

    def request_stop(self) -> None:
        """Ask the loop to ramp the force out and stop."""
        self.control.i8[L.CT.stop] = 1.0

    def running(self) -> bool:
        return self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self) -> dict:
        """Ramp out, stop the loop, drain the edge, stop the feed, close the driver; returns the summary."""
        self._shutdown()
        return self.summary()

    def _shutdown(self) -> None:
        """Stop whatever runs, in order, whatever failed before: the force ramps out first.
        Safe to call again, and before everything started."""
        self.request_stop()
        if self._thread.is_alive():
            self.wait(10.0)
        self.edge.stop()
        for a in self._started:
            try:
                a.close()
            except Exception as e:  # one part's failure must not keep the others open
                self.warnings.append(f"{component(a)} did not close cleanly: {describe(e)}")
        self._started = []
        self.feed.stop()
        if self._opened:
            self._opened = False
            self.driver.close()
        if self._affinity is not None:
            os.sched_setaffinity(0, self._affinity)
            self._affinity = None
        if self._switch_s is not None:
            sys.setswitchinterval(self._switch_s)
            self._switch_s = None
        scheduling.SERVO_CPU[:] = []  # helpers made from now on may use every CPU again
        if self.config.servo.lock_memory:
            scheduling.unlock_memory()
        if self.keeper is not None:
            self.keeper.kill()
            self.keeper.wait()
            self.keeper = None

    def failure(self) -> OmniError | None:
        """The first failed part that must stop the run, or None. The recorder is not one: a
        recording that stops leaves the servo running (``recording_stopped`` in the summary)."""
        if self.loop_error is not None:
            e = self.loop_error
            return e if isinstance(e, OmniError) else ComponentError("servo loop", describe(e))
        if self.feed.error is not None:
            return ComponentError("scene thread", describe(self.feed.error))
        if self.edge.errors:
            return ComponentError("edge thread", self.edge.errors[0])
        for a in self.attachments:
            if getattr(a, "error", None) is not None and getattr(a, "critical", True):
                return ComponentError(component(a), describe(a.error))
        return None

    def recording_stopped(self) -> str | None:
        """Why a recorder stopped early, or None."""
        for a in self.attachments:
            if getattr(a, "error", None) is not None and not getattr(a, "critical", True):
                return f"{component(a)} stopped: {describe(a.error)}"
        return None

    def driver_description(self) -> dict:
        return self.driver.describe()

    @property
    def dropped_records(self) -> int:
        """Records the edge lost to the ring wrapping before it read them."""
        return self.edge.reader.missed

    def summary(self) -> dict:
        s = self.stats.summary()
        s["dropped_records"] = self.dropped_records
        for a in self.attachments:
            if isinstance(a, Feeder):  # what a slow consumer lost to the ring, its own loss alone
                s.setdefault("dropped_by", {})[a.component] = a.missed
        s["scene_refreshes"] = self.feed.refreshes
        if self.servo_switches:
            s["servo_context_switches_per_s"] = self.servo_switches
        if (error := self.driver.take_error()) is not None:
            s["driver_error"] = str(error)
        s["exit"] = {L.EXIT_MAX_TICKS: "duration reached", L.EXIT_STOP: "stop requested"}.get(int(self.control.i8[L.CT.exit]), "not stopped")
        if self.edge.errors:
            s["edge_errors"] = self.edge.errors
        self.failed = self.failed or self.failure()
        if self.failed is not None:
            s["failed"] = str(self.failed)
        if (stopped := self.recording_stopped()) is not None:
            s["recording_stopped"] = stopped
        if self.warnings:
            s["warnings"] = self.warnings
        return s

    # -- commands (from any thread) -----------------------------------------------------------

    def note(self, kind: str, level: str, text: str, data: dict | None = None) -> None:
        """Something for the logs of the recording and the live view (``level``: info, warning or error)."""
        self.notes.post(kind, level, text, data)

    def apply_force(self, force, ttl: float) -> None:
        """Add ``force`` (3,) N to the rendered force for ``ttl`` s; the safety kernel still clamps."""
        ctl = self.control
        ctl.i8[L.CT.ext_expiry_ns] = 0.0  # never a moment with the new force and the old expiry
        ctl.f8[L.CT.ext_force : L.CT.ext_force + 3] = force
        ctl.i8[L.CT.ext_expiry_ns] = clock.python_monotonic_ns() + ttl * 1e9
        self.note("force", "info", f"remote force {np.round(force, 3).tolist()} N for {ttl:g} s")

    def load_scene_text(self, text: str, source: str = "<remote scene>", check=lambda: None):
        """Check a scene given as TOML text (``commands.checked_scene``) and swap it in at the
        next refresh, unless ``check()`` raises while it loads or once it is loaded (its client
        gave up meanwhile, or the server stops: ``commands.SceneLoads``); returns it."""
        scene = commands.checked_scene(self, text, source, resolve(self.config.control.scene_dir, self.config_dir), check)
        with self._commands:  # a set_params meanwhile sees one scene with its own materials
            check()
            self.feed.swap(scene)
            self.scene = scene
            self.note("scene", "info", f"scene {scene.name!r} loaded from {source}", {"scene": scene})
        return scene

    def set_params(self, max_force: float | None = None, materials: dict | None = None) -> dict:
        """Lower the force limit (never above the limits in force) and change materials by object
        name, each checked as a scene's material is, within the limits in force."""
        with self._commands:
            scene, own = self.scene, bool(self.driver.limits)
            rows = commands.changed_materials(self.feed.materials_of(scene), scene, materials or {}, self.limits, own)
            max_force = commands.checked_max_force(max_force, self.limits, own)
            if max_force is not None:
                self.safety[SP.max_force] = max_force
            self.feed.set_materials(rows, scene)
            result = {"max_force": float(self.safety[SP.max_force]),
                      "materials": {o.name: rows[i].tolist() for i, o in enumerate(scene.objects)}}  # fmt: skip
            changed = f", materials of {', '.join(sorted(materials))}" if materials else ""
            self.note("params", "info", f"parameters set: max_force {result['max_force']:g} N{changed}", result)
            return result


def component(part) -> str:
    """What a part of the server calls itself in errors (its ``component``, else its class)."""
    return getattr(part, "component", type(part).__name__)
