"""The scene thread: tells the loop which objects are near the proxy, and swaps scenes.

Every refresh it reads where the loop's proxy last was, asks FCL which objects have surface within
a margin of it, and publishes them with that sphere (the cover) through the seqlock exchange. The
answer is a hint the loop's force never waits on: while the proxy's reach stays in the cover the
loop renders on those objects, past it on every object, with the same result (a late refresh
costs the loop a few microseconds, never the force). The loop holds each scene's whole mesh in one
of two arena slots. A swap writes the new mesh into the slot the loop is not using (once the loop
says it has left it) and then names it: the loop sees the new version on its next tick and keeps
its proxy where it was, without missing a deadline.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..rendering.layout import limit_materials
from .clock import python_monotonic_ns
from .scheduling import yield_to_servo
from .shared import FB, FEEDBACK, GeometryExchange, MeshArena, feedback_snapshot


class SceneFeed:
    """The scene thread. ``margin`` (m): the cover's radius; ``refresh_hz``: how often it refreshes."""

    def __init__(self, scene, exchange: GeometryExchange, arena: MeshArena, feedback, margin: float,
                 refresh_hz: float):  # fmt: skip
        self.exchange, self.arena, self.feedback = exchange, arena, feedback
        self.margin, self.period = margin, 1.0 / refresh_hz
        self._seen = FEEDBACK.new()
        self.version = 0
        self.refreshes = 0
        self._stop = threading.Event()
        self._resume = threading.Event()
        self._resume.set()
        self._pending = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="omni-scene", daemon=True)
        self.material_limits = (np.inf, np.inf)  # N/m, N s/m: the device's, once it is open
        self.slot = 0  # the arena slot of the scene in use
        arena.write(self.slot, scene.mesh)
        self._install(scene)
        self.error: BaseException | None = None

    def _install(self, scene, materials=None) -> None:
        self.scene = scene
        self.materials = limit_materials(scene.materials if materials is None else materials, *self.material_limits)
        self.version += 1

    def set_materials(self, materials: np.ndarray, scene=None) -> None:
        """New material rows for ``scene`` (default: the current one), the current or the pending
        one; they reach the loop with the next refresh that renders it."""
        rows = limit_materials(materials, *self.material_limits)
        with self._lock:
            if self._pending is not None and scene is self._pending[0]:
                self._pending = (scene, rows)
            elif scene is None or scene is self.scene:
                self.materials = rows

    def materials_of(self, scene) -> np.ndarray:
        """A copy of the material rows that ``scene`` (current or pending) renders with."""
        with self._lock:
            if self._pending is not None and scene is self._pending[0]:
                return self._pending[1].copy()
            return (self.materials if scene is self.scene else limit_materials(scene.materials, *self.material_limits)).copy()

    def hold_materials_to(self, max_stiffness: float, max_damping: float) -> None:
        """Limit every scene's stiffness (N/m) and damping (N s/m), this one's and later ones'."""
        self.material_limits = (max_stiffness, max_damping)
        self.set_materials(self.materials)

    def swap(self, scene) -> None:
        """Replace the scene (its mesh must fit the arena); takes effect at the next refresh on
        which the loop has left the spare slot."""
        with self._lock:
            self._pending = (scene, limit_materials(scene.materials, *self.material_limits))

    def stall(self) -> None:
        """Stop refreshing (for fault-injection tests) until ``resume``."""
        self._resume.clear()

    def resume(self) -> None:
        self._resume.set()

    def refresh(self) -> None:
        while not feedback_snapshot(self.feedback, self._seen):
            pass  # the loop is mid-write: it takes well under a microsecond
        with self._lock:  # a swap or a material change waits the few ms of the copy
            if self._pending is not None and self._seen.i8[FB.slot] == self.slot:  # the loop is on this slot: the other is free
                scene, materials = self._pending
                self._pending = None
                self.slot = 1 - self.slot
                self.arena.write(self.slot, scene.mesh)
                self._install(scene, materials)
            materials, scene = self.materials, self.scene
        center = self._seen.f8[FB.proxy : FB.proxy + 3].copy()
        near = scene.broadphase.objects_near(center, self.margin)
        # The source tick lets a re-simulation rebuild this very cover (recording/resim.py).
        self.exchange.publish(near, [*center, self.margin], materials, scene.effects_array, self.version, self.slot,
                              python_monotonic_ns(), int(self._seen.i8[FB.tick]))  # fmt: skip
        self.refreshes += 1

    def start(self) -> None:
        self.refresh()  # the loop starts with fresh geometry
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._resume.set()
        if self._thread.ident is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        next_t = time.monotonic()
        # Not niced: at niceness 5 a remote swap beside two busy processes took 152 ms to publish,
        # and a fresh cover keeps the loop on the few near objects.
        yield_to_servo(niceness=0)
        try:
            while not self._stop.is_set():
                self._resume.wait()
                if self._stop.is_set():
                    break
                self.refresh()
                next_t += self.period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_t = time.monotonic()
        except BaseException as e:  # the shell reports it and stops the server
            self.error = e
