"""Re-simulation: a recording's joint angles fed back through the servo kernel.

The live loop's only inputs that do not come from the device are time-dependent: the watchdogs'
faults and a remote client's force. Each tick's record keeps both (the ENVIRONMENT bits of
``flags``, ``f_ext``), so the re-simulation runs ``servo_tick`` on the same inputs. Which objects
the live loop rendered on (the scene thread's near ones, or every one) does not change a tick
(rendering/force.py covered), so here the scene's every object serves. With the recorded scene
and parameters the result equals the recording bit for bit; with another scene or ``--set`` it
shows what that change would have done to the same hand motion.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from .. import faults
from ..config import Config, ConfigWarning, config_from_table
from ..device import DeviceInfo
from ..drivers.base import READ_ERROR
from ..errors import SceneError
from ..drivers.replay import ReplayDriver
from ..rendering.layout import COVER, N_EFFECT
from ..scene import load_scene, load_scene_text
from ..servo.params import assemble
from ..servo import loop as L
from ..servo import record as R
from ..servo.shared import GEOMETRY_META, GM, RingArrays, SceneView, every_object
from .reader import RecordingError, read
from .writer import run_metadata

#: Ticks per numba call: the progress bar moves between calls.
CHUNK = 20_000


class Recorded(NamedTuple):
    """What a recording says of each tick's environment: ``env`` (N,) the ENVIRONMENT bits,
    ``ext`` (N, 3) N the remote force."""

    env: np.ndarray
    ext: np.ndarray


@njit(cache=True, nogil=True)
def resimulate(servo, recorded, scene, out, begin, end):
    """Run ticks begin..end-1 of a recording through ``servo`` (loop.Servo) into rows of ``out``
    (f8 and i8 views of the records). ``recorded`` is the ticks' environment (Recorded); ``scene``
    a SceneView whose ``near`` is every object of the scene, in a cover without bound."""
    for tick in range(begin, end):
        L.servo_tick(servo, scene, tick, recorded.env[tick], recorded.ext[tick], out, tick)


def recorded_config(metadata: dict, source: str, overrides=()) -> Config:
    """The configuration a recording was made with, with ``--set`` overrides on top."""
    try:
        table = json.loads(metadata["config"]["json"])
    except (KeyError, ValueError) as e:
        raise RecordingError(source, f"holds no readable config metadata ({e})") from None
    with warnings.catch_warnings():  # a recording's own keys in an older layout are not the user's to fix
        warnings.simplefilter("ignore", ConfigWarning)
        return config_from_table(table, f"{source} (recorded config)", overrides)


def recorded_scene(metadata: dict, source: str, config: Config):
    """The scene a recording started with, rebuilt from the TOML text it carries."""
    try:
        scene = metadata["scene"]
        text, scene_source = scene["toml"], scene["source"]
    except (KeyError, TypeError) as e:
        raise RecordingError(source, f"holds no scene metadata ({e})") from None
    try:
        return load_scene_text(text, scene_source, Path(scene_source).parent, config.device)
    except SceneError as e:  # its meshes moved since, say: the recording is what was asked for
        raise RecordingError(source, f"its scene cannot be rebuilt: {e}") from None


def recorded_driver(metadata: dict) -> dict:
    """What the recording says of the driver that made it (older recordings: nothing)."""
    try:
        return json.loads(metadata["omni_server"]["driver"])
    except (KeyError, ValueError):
        return {}


def recorded_device(metadata: dict) -> DeviceInfo:
    """The limits the recorded device reported of itself (none: the configuration's alone)."""
    return DeviceInfo.from_limits(recorded_driver(metadata).get("limits", {}))


def start_tip(metadata: dict, source: str) -> np.ndarray:
    try:
        return np.array([float.fromhex(v) for v in metadata["omni_server"]["start_tip"].split()])
    except (KeyError, ValueError) as e:
        raise RecordingError(source, f"holds no start_tip metadata, so it cannot be re-simulated ({e})") from None


class Resimulation:
    """A recording ready to re-simulate: ``run()`` returns the new tick records."""

    def __init__(self, path: str | Path, *, scene_path: str | None = None, overrides=(), device: str | None = None):
        """``device``: which device of a recording of several, by name."""
        self.path = str(path)
        self.recorded, self.counts, self.metadata = read(path, device)
        ticks = self.recorded["tick"]
        if len(ticks) and (ticks[0] != 0 or np.any(np.diff(ticks) != 1)):
            raise RecordingError(path, "ticks are missing (dropped records), so the run cannot be re-simulated")
        self.config = recorded_config(self.metadata, self.path, overrides)
        self.scene = load_scene(scene_path, self.config.device) if scene_path else recorded_scene(self.metadata, self.path, self.config)
        self.warnings = [f"the recording changed {name} mid-run; the re-simulation keeps the starting one throughout"
                         for name in sorted(self.metadata) if name.startswith(("scene.", "params."))]  # fmt: skip
        rec = self.recorded
        status = np.where(rec["flags"] & faults.DRIVER_ERROR, READ_ERROR, 0)
        # What the device measured besides the angles comes back as it was: the stylus pose and
        # the one flag a driver's read adds itself.
        self.driver = ReplayDriver(rec["q"], rec["buttons"], status, rec["flags"] & faults.MODEL_MISMATCH,
                                   np.concatenate([rec["gimbal"], rec["orientation"]], axis=1))  # fmt: skip
        # The live server held the configuration to the device's own limits; so does this.
        self.params = assemble(self.config, recorded_device(self.metadata))
        self.materials = self.params.materials(self.scene)
        self.env = (rec["flags"] & L.ENVIRONMENT).astype(np.int64)
        self.ext = np.ascontiguousarray(rec["f_ext"])
        self.start_center = start_tip(self.metadata, self.path)

    def compile(self) -> float:
        """Compile (or load from numba's cache) the kernel; returns the seconds it took."""
        t0 = time.perf_counter()
        self.run(ticks=0)
        return time.perf_counter() - t0

    def run(self, progress=None, speed: float | None = None, ticks: int | None = None) -> np.ndarray:
        """Re-simulate the first ``ticks`` ticks (default: all), as fast as it goes or at most
        ``speed`` times real time; ``progress(done, total)`` is called between chunks."""
        n = len(self.recorded) if ticks is None else ticks
        out = np.zeros(n, dtype=R.TICK_DTYPE)
        raw = out.view(np.int64).reshape(n, R.WORDS)
        out_f8 = raw.view(np.float64)
        scene, c, d = self.scene, self.config, self.driver
        meta = GEOMETRY_META.new()
        n_objects = len(scene.objects)
        meta.i8[GM.n_near], meta.i8[GM.n_objects], meta.i8[GM.n_effects] = n_objects, n_objects, len(scene.effects)
        meta.i8[GM.version], meta.i8[GM.source] = 1, -1
        meta.f8[GM.cover + COVER.radius] = np.inf
        effects = np.zeros((max(1, len(scene.effects)), N_EFFECT))
        effects[: len(scene.effects)] = scene.effects_array
        every = every_object(n_objects)
        view = SceneView(meta, scene.mesh, every, every, self.materials, effects)
        recorded = Recorded(self.env, self.ext)
        servo = L.Servo(d.io, L.arm_params(c.device.arm), c.base.pose(), self.params.control, self.params.safety, L.loop_state())
        chunk = CHUNK if speed is None else 100
        t_rec = (self.recorded["t_ns"] - self.recorded["t_ns"][0]) * 1e-9 if n else np.zeros(0)
        start = time.perf_counter()
        for begin in range(0, max(n, 1), chunk):
            end = min(n, begin + chunk)
            if speed is not None and n:
                time.sleep(max(0.0, t_rec[begin] / speed - (time.perf_counter() - start)))
            resimulate(servo, recorded, view, RingArrays(out_f8, raw, np.zeros(1, dtype=np.int64)), begin, end)
            if progress is not None:
                progress(end, n)
        # The clock's fields come from the recording: they describe when, not what; so does the
        # scene thread's cover (``geometry``), which changes no tick.
        out["t_ns"], out["period_error_ns"] = self.recorded["t_ns"][:n], self.recorded["period_error_ns"][:n]
        out["geometry"] = self.recorded["geometry"][:n]
        return out

    def output_metadata(self) -> dict[str, dict[str, str]]:
        """The metadata of a recording of this re-simulation (itself re-simulable)."""
        offset = int(self.metadata.get("omni_server", {}).get("clock_offset_ns", 0))
        return run_metadata(self.config, self.scene, {"kind": "replay", "resimulated_from": self.path}, self.start_center, offset)


def compare(recorded: np.ndarray, resimulated: np.ndarray) -> dict:
    """How far a re-simulation is from the recording: exact-match counts and the largest force gap."""
    same = np.all(recorded["force"] == resimulated["force"], axis=1)
    first = int(np.argmin(same)) if not same.all() else None
    return {
        "ticks": int(len(recorded)),
        "forces_identical": int(np.count_nonzero(same)),
        "first_difference_tick": first,
        "max_force_difference_n": float(np.abs(recorded["force"] - resimulated["force"]).max()) if len(recorded) else 0.0,
        "bit_exact": bool(same.all() and np.array_equal(recorded["tau"], resimulated["tau"])
                          and np.array_equal(recorded["proxy"], resimulated["proxy"])),  # fmt: skip
    }
