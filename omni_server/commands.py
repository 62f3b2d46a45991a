"""The remote commands a server takes (a scene, parameters) and the description it gives (info):
checked here, with the scene schema's own rules, then carried out by the server. A refused
command raises an ``OmniError`` that names the field and the reason; the run loses nothing.

The force command is checked on the wire (``transport/wire.py decode_force``) and carried out by
``ServerCommands.apply_force``: it is two words of the loop's control array. Remote scene loads wait
their turn in ``SceneLoads``.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from typing import Callable

import numpy as np

from . import __version__
from .config import clipped, shown
from .device import DeviceInfo
from .errors import ConfigError, OmniError, SceneError
from .rendering.layout import MAT
from .rendering.safety import SP
from .scene import load_scene_apart
from .scene.schema import MATERIAL, read_material
from .servo.clock import python_monotonic_ns
from .servo.loop import CT


def checked_scene(server, text: str, source: str, scene_dir, going=lambda: None):
    """A remote scene given as TOML text, loaded in a process of its own and checked against what
    this server holds (objects, effects, triangles); it is not yet swapped in. The load stops
    with ``going()``'s exception as soon as that raises."""
    c, exchange = server.config.control, server.exchange
    limits = dataclasses.replace(server.scene_limits, max_objects=exchange.max_objects)
    scene = load_scene_apart(text, source, scene_dir, server.config.device, allow_unsafe=c.allow_unsafe_scenes,
                             going=going, confined=True, limits=limits)  # fmt: skip
    if len(scene.objects) > exchange.max_objects or len(scene.effects) > exchange.max_effects:
        raise SceneError(source, None, None, f"at most {exchange.max_objects} objects and {exchange.max_effects} effects fit this server")
    if not server.arena.fits(scene.mesh):
        raise SceneError(source, None, None, f"{len(scene.tris)} triangles: at most {server.arena.max_tris} fit this server (scene.max_triangles)")
    return scene


#: Remote scene loads that may wait behind the one in progress; one more is refused at once.
MAX_WAITING = 2
#: What is kept of a client's wait for the answer to travel back to it (s).
ANSWER_S = 0.5
#: How long a shutdown waits for the load in progress to stop (s): it is asked every 0.1 s.
CLOSE_WAIT_S = 2.0


@dataclasses.dataclass(eq=False)
class _Load:
    text: str
    source: str
    wait_s: float
    deadline: float  # time.monotonic(): carried out before this, or not at all
    answer: Callable  # answer(result: dict | None, error: Exception | None), called once
    _settled: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def settle(self, result: dict | None = None, error: Exception | None = None) -> None:
        if self._settled.acquire(blocking=False):  # the first outcome is the answer
            self.answer(result, error)


class SceneLoads:
    """Remote scene loads, carried out one at a time on a thread of their own (``omni-loads``).
    Carried out on zenoh's thread, each held up every later message of its client, and the
    server's shutdown waited for all of them (8 queued loads, up to 600 s each).

    ``submit`` queues a load, or refuses it at once when MAX_WAITING already wait. A load is
    dropped when its client has stopped waiting, and ``close`` (the server stops) answers every
    load not yet carried out; a load in progress then stops within ``loader.POLL_S``."""

    def __init__(self, load: Callable):
        """``load(text, source, check)``: load a scene and swap it in unless ``check()`` raises
        first (``Server.load_scene_text``); returns the scene."""
        self._load = load
        self._cond = threading.Condition()
        self._waiting: collections.deque[_Load] = collections.deque()
        self._current: _Load | None = None
        self._closed: str | None = None  # why no load is carried out any more
        self._thread: threading.Thread | None = None

    def submit(self, text: str, source: str, wait_s: float, answer: Callable) -> None:
        """Queue a load whose client waits ``wait_s`` s; ``answer(result, error)`` is called once,
        from the loads' thread or from ``close``, and must not raise."""
        with self._cond:
            # Counted with the one in progress: the thread may not yet have taken the first.
            if self._closed is None and len(self._waiting) + (self._current is not None) > MAX_WAITING:
                raise OmniError(f"scene not loaded: busy, {MAX_WAITING} loads already wait behind the one in progress; try again later")
            load = _Load(text, source, wait_s, time.monotonic() + wait_s - ANSWER_S, answer)
            self._check(load)
            self._waiting.append(load)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="omni-loads", daemon=True)
                self._thread.start()
            self._cond.notify()

    def close(self, reason: str) -> None:
        """Carry out no load from now on; answer every one not yet carried out with ``reason``."""
        with self._cond:
            self._closed = reason
            dropped = [*self._waiting, *([self._current] if self._current else [])]
            self._waiting.clear()
            self._cond.notify()
        for load in dropped:
            load.settle(error=OmniError(f"scene not loaded: {reason}"))
        if self._thread is not None:  # its loader child is killed, not orphaned by the server's exit
            self._thread.join(CLOSE_WAIT_S)

    def _check(self, load: _Load) -> None:
        """Raise if ``load`` must not be carried out (any more)."""
        if self._closed is not None:
            raise OmniError(f"scene not loaded: {self._closed}")
        if time.monotonic() > load.deadline:
            raise OmniError(f"scene not loaded: its client stopped waiting after {load.wait_s:g} s")

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._waiting and self._closed is None:
                    self._cond.wait()
                if self._closed is not None:
                    return
                load = self._current = self._waiting.popleft()
            try:
                self._check(load)
                outcome = {"result": {"scene": self._load(load.text, load.source, lambda: self._check(load)).summary()}}
            except Exception as e:  # the client's answer; this thread goes on to the next load
                outcome = {"error": e}
            with self._cond:  # the slot is free before the answer goes: a client told may load again at once
                self._current = None
            load.settle(**outcome)


class ServerCommands:
    """The commands of a live server, from any thread (the zenoh bridge's, the CLI's): a remote
    force, a scene load, new parameters, and a note for the logs. A mixin of ``server.Server``,
    whose words, scene thread and limits they change."""

    def note(self, kind: str, level: str, text: str, data: dict | None = None) -> None:
        """Something for the logs of the recording and the live view (``level``: info, warning or error)."""
        self.notes.post(kind, level, text, data)

    def apply_force(self, force, ttl: float) -> None:
        """Add ``force`` (3,) N to the rendered force for ``ttl`` s; the safety kernel still clamps."""
        ctl = self.control
        ctl.i8[CT.ext_expiry_ns] = 0.0  # never a moment with the new force and the old expiry
        ctl.f8[CT.ext_force : CT.ext_force + 3] = force
        ctl.i8[CT.ext_expiry_ns] = python_monotonic_ns() + ttl * 1e9
        self.note("force", "info", f"remote force {np.round(force, 3).tolist()} N for {ttl:g} s")

    def load_scene_text(self, text: str, source: str = "<remote scene>", check=lambda: None):
        """Check a scene given as TOML text (``checked_scene``) and swap it in at the next
        refresh, unless ``check()`` raises while it loads or once it is loaded (its client gave up
        meanwhile, or the server stops: ``SceneLoads``); returns it."""
        scene = checked_scene(self, text, source, self.scene_dir, check)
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
            scene, own = self.scene, self.params.device.reports_limits
            rows = changed_materials(self.feed.materials_of(scene), scene, materials or {}, self.limits, own)
            max_force = checked_max_force(max_force, self.limits, own)
            if max_force is not None:
                self.safety[SP.max_force] = max_force
            self.feed.set_materials(rows, scene)
            result = {"max_force": float(self.safety[SP.max_force]),
                      "materials": {o.name: rows[i].tolist() for i, o in enumerate(scene.objects)}}  # fmt: skip
            changed = f", materials of {', '.join(sorted(materials))}" if materials else ""
            self.note("params", "info", f"parameters set: max_force {result['max_force']:g} N{changed}", result)
            return result


def _params_error(field: str | None, reason: str) -> ConfigError:
    return ConfigError("params", field or "", reason)


def changed_materials(rows, scene, materials: dict, limits: DeviceInfo, own_limits: bool):
    """``rows`` (n_objects, N_MATERIAL), a copy of the scene's material rows, with ``materials``
    (object name -> {field: value}) applied, each object's material checked as a scene's is
    (scene/schema.py MATERIAL) against the stiffness and damping ``limits`` in force."""
    names = {o.name: i for i, o in enumerate(scene.objects)}
    whose = "the lower of the configuration's and the device's own limit" if own_limits else "the configuration's limit"
    bounds = {"max_stiffness": limits.max_stiffness, "max_damping": limits.max_damping}
    for name, change in materials.items():
        if name not in names:
            raise ConfigError("params", f"materials.{clipped(name)}", f"no object {shown(name)} in scene {scene.name!r}")
        if not isinstance(change, dict):
            raise ConfigError("params", f"materials.{name}", "must be an object of material fields")
        row = rows[names[name]]
        current = {key: float(row[getattr(MAT, key)]) for key in MATERIAL}
        m = read_material(current | change, _params_error, bounds, f"materials.{name}.", f"{whose}; a remote client cannot lift it")
        row[:] = m.row()
    return rows


def checked_max_force(max_force, limits: DeviceInfo, own_limits: bool) -> float | None:
    """A new force limit (N): above zero and never above the limit in force."""
    if max_force is None:
        return None
    whose = " (the lower of the configuration's and the device's own limit)" if own_limits else ""
    if isinstance(max_force, bool) or not isinstance(max_force, (int, float)) or not 0 < max_force <= limits.max_force:
        raise ConfigError("params", "max_force", f"must be in (0, {limits.max_force:g}] N{whose}, got {shown(max_force)}")
    return float(max_force)


def info(host, keys: dict, replay: bool) -> dict:
    """What a client is told of the server (or replay) it reached."""
    device = host.config.device
    return {
        "software": f"omni_server {__version__}",
        "replay": replay,
        "device": {"model": device.model, "label": device.device_model.label, **dataclasses.asdict(host.limits),
                   "max_force": float(host.safety[SP.max_force])},  # as lowered by set_params
        "driver": host.driver_description(),
        "rate_hz": 1e9 / host.period_ns,
        "keys": keys,
        "scene": host.scene.summary(),
        "config": dataclasses.asdict(host.config),
        "remote_control": host.config.control.allow_remote,
    }  # fmt: skip
