"""``omni-server replay``: a recording republished over zenoh with its original timing.

``Playback`` stands where a ``Server`` stands for the zenoh bridge (config, scene, period, safety,
driver, notes), so a replay publishes on the same keys, in the same formats, as a live server;
the bridge's replay flag marks every message, and commands are refused (remote control is off).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ..config import ZenohConfig
from ..errors import ComponentError
from ..notes import Notes
from .reader import RecordingError, read

#: Records are handed to the publisher this often (s), like the live edge.
STEP = 0.002


class Playback:
    """A recording played back in real time (``speed`` times) over zenoh, between ``t_from``
    and ``t_to`` s. It offers the zenoh bridge what a live ``Server`` does (the transport's
    ``BridgeHost``), so a replay publishes on the same keys in the same formats; commands that
    would change a live run are refused."""

    def __init__(self, path: str | Path, zenoh: ZenohConfig, *, speed: float = 1.0, t_from: float | None = None, t_to: float | None = None,
                 device: str | None = None):  # fmt: skip
        """``device``: which device of a recording of several, by name; it plays under that name."""
        self.path = str(path)
        records, _, metadata = read(path, device)
        if not speed > 0:
            raise RecordingError(path, f"--speed must be > 0, got {speed}")
        # Here: the scene's and the loop's imports take a second, and a bad file is told at once.
        from ..servo.params import assemble
        from .resim import recorded_config, recorded_device, recorded_driver, recorded_scene

        self.speed = speed
        # The recorded device and scene, on this machine's zenoh settings; commands are refused.
        self.config = dataclasses.replace(recorded_config(metadata, self.path, ["control.allow_remote=false"]),
                                          zenoh=dataclasses.replace(zenoh, device=device) if device else zenoh)  # fmt: skip
        self.scene = recorded_scene(metadata, self.path, self.config)
        self.period_ns = int(round(1e9 / self.config.servo.rate_hz))
        self.recorded_driver = recorded_driver(metadata)
        params = assemble(self.config, recorded_device(metadata))
        self.limits, self.safety = params.limits, params.safety
        t = (records["t_ns"] - records["t_ns"][0]) * 1e-9
        keep = (t >= (t_from if t_from is not None else -np.inf)) & (t <= (t_to if t_to is not None else np.inf))
        if not keep.any():
            raise RecordingError(path, f"no ticks between --from {t_from} and --to {t_to} (the recording lasts {t[-1]:.3f} s)")
        self.records = records[keep]
        self.clock_offset_ns = int(metadata.get("omni_server", {}).get("clock_offset_ns", 0))  # the recorded run's wall clock
        self.notes = Notes()
        self.zenoh_session = self.view_server = None  # a replay's bridge and view open their own
        self.several = False  # it plays one device
        self.dropped_records = 0
        self.published = 0

    def driver_description(self) -> dict:
        return {"kind": "replay", "file": self.path, "recorded_driver": self.recorded_driver, "speed": self.speed}

    # A replay changes nothing: the bridge refuses commands first ([control] allow_remote is off).
    def apply_force(self, force, ttl: float) -> None:
        raise ComponentError("replay", "a replay takes no commands")

    def load_scene_text(self, text: str, source: str = "<remote scene>"):
        raise ComponentError("replay", "a replay takes no commands")

    def set_params(self, max_force: float | None = None, materials: dict | None = None) -> dict:
        raise ComponentError("replay", "a replay takes no commands")

    def note(self, kind: str, level: str, text: str, data: dict | None = None) -> None:
        self.notes.post(kind, level, text, data)

    def play(self, sink, should_stop=lambda: False) -> int:
        """Hand the records to ``sink`` in batches, each when its time comes; returns how many."""
        rec = self.records
        offsets = (rec["t_ns"] - rec["t_ns"][0]) / self.speed  # ns after the start
        start = time.perf_counter_ns()
        i = 0
        while i < len(rec) and not should_stop():
            due = int(np.searchsorted(offsets, time.perf_counter_ns() - start, side="right"))
            if due > i:
                sink(rec[i:due])
                self.published += due - i
                i = due
            time.sleep(STEP)
        return i
