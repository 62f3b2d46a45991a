"""Writing recordings (docs/architecture.md): never on the servo thread.

``RecordingWriter`` is one MCAP file and a ROS 2 bag (profile ``ros2``, every channel CDR): the
tick channel ``/<device>/ticks`` (a message a tick, ``recording/ticks.py``), the display channels
at display rate (``recording/ros2.py``: ``/tf``, ``joint_states``, ``pose``, ``wrench``,
``haptics``; ``scene`` on each scene; ``/rosout`` for start, stop, faults and commands) and the
metadata (config, scene text, device, software, start tip). zstd chunks of about
a second, flushed to the OS as they close, so ``kill -9`` loses at most the chunk being built
(``omni-server recover`` rewrites the rest into a whole file).

``Recorder`` runs one for a live server, on its own thread with its own ring reader: an MCAP
chunk flush takes 3-7 ms (measured), and it must hold up neither the loop nor the zenoh publisher.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..errors import describe
from ..kinematics import Arm
from ..notes import Throttle
from ..servo.clock import python_monotonic_ns
from ..servo.scheduling import yield_to_servo
from ..servo.loop import CT, EXIT_MAX_TICKS, EXIT_STOP
from . import ticks
from .display import DISPLAY_HZ, Display, channels

#: Uncompressed bytes per chunk: about 0.6 s of ticks at 1 kHz, with the display channels.
CHUNK_BYTES = 256 * 1024


class RecordingWriter:
    """Writes one recording. ``clock_offset_ns`` turns the loop's CLOCK_MONOTONIC stamps into the
    wall-clock log times Foxglove shows; ``arm`` is the device's, drawn on the display channels."""

    def __init__(self, path: str | Path, device: str, metadata: dict[str, dict[str, str]], clock_offset_ns: int, arm: Arm,
                 display_hz: float = DISPLAY_HZ):  # fmt: skip
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.offset = int(clock_offset_ns)
        self.display = Display(arm, clock_offset_ns, display_hz)
        self.ticks = 0
        self._file = open(self.path, "wb")
        self._mcap = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library=f"omni_server {__version__}")
        self._channels, schemas = {}, {}
        for channel, (topic, typename, definition) in channels(device).items():
            if typename not in schemas:
                schemas[typename] = self._mcap.register_schema(typename, ticks.SCHEMA_ENCODING, definition)
            self._channels[channel] = self._mcap.register_channel(topic, ticks.MESSAGE_ENCODING, schemas[typename])
        self._sequence = dict.fromkeys(self._channels, 0)
        for name, data in metadata.items():
            self._mcap.add_metadata(name, data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._mcap.add_metadata(name, data)

    def _put(self, channel: str, t_ns: int, data: bytes) -> None:
        t = t_ns + self.offset
        self._mcap.add_message(self._channels[channel], log_time=t, data=data, publish_time=t, sequence=self._sequence[channel])
        self._sequence[channel] += 1

    def log(self, t_ns: int, level: str, message: str) -> None:
        self._put(*self.display.log(t_ns, level, message))

    def scene(self, t_ns: int, scene) -> None:
        self._put(*self.display.scene(t_ns, scene))

    def write_ticks(self, batch: np.ndarray) -> None:
        """Records in tick order, each a message at its tick's time; the display channels and
        fault logs follow them."""
        for t_ns, data in zip(batch["t_ns"].tolist(), ticks.payloads(batch)):
            self._put("ticks", t_ns, data)
        self.ticks += len(batch)
        for message in self.display.messages(batch):
            self._put(*message)

    def flush(self) -> None:
        """Hand what is written to the OS: a killed process then loses only the open chunk."""
        self._file.flush()

    def finish(self) -> None:
        """The summary, statistics and index."""
        self._mcap.finish()
        self._file.close()


def run_metadata(config, scene, driver: dict, start_tip, clock_offset_ns: int) -> dict[str, dict[str, str]]:
    """What a recording keeps about the run that made it: enough to re-simulate it (the start
    tip in exact hex floats)."""
    return {
        "omni_server": {"software": f"omni_server {__version__}", "device": config.device.model, "rate_hz": repr(config.servo.rate_hz),
                        "driver": json.dumps(driver), "start_tip": " ".join(float(v).hex() for v in start_tip),
                        "clock_offset_ns": str(clock_offset_ns)},  # fmt: skip
        "config": {"json": json.dumps(dataclasses.asdict(config))},
        "scene": {"name": scene.name, "source": scene.source, "toml": scene.text},
    }


def write_records(path, records: np.ndarray, metadata: dict, scene, note: str) -> int:
    """A whole recording from tick records already in hand (a re-simulation's); returns its ticks."""
    config = json.loads(metadata["config"]["json"])
    offset = int(metadata["omni_server"].get("clock_offset_ns", 0))
    arm = Arm(*(config["device"][k] for k in ("L1", "L2", "L3", "A")))
    writer = RecordingWriter(path, config["zenoh"]["device"], metadata, offset, arm)
    t0 = int(records["t_ns"][0]) if len(records) else 0
    writer.scene(t0, scene)
    writer.log(t0, "info", note)
    for i in range(0, len(records), 1000):  # an hour's messages at once would take gigabytes
        writer.write_ticks(records[i : i + 1000])
    writer.finish()
    return writer.ticks


class Recorder:
    """Records every tick of ``server`` to the MCAP file at ``path``, and its notes and scenes.

    It reads the ring on its own, so a write error (a full disk) stops only the recording: the
    servo runs on, ``error`` says why, and the file is finished as far as it can be."""

    component = "recorder"
    critical = False  # the server runs on without it

    def __init__(self, server, path: str | Path):
        self.server = server
        self.reader = server.ring.reader(start=0)
        self.path = Path(path)
        self.writer: RecordingWriter | None = None  # opened at start, when the device is open
        self.error: BaseException | None = None
        self._changes = {"scene": 0, "params": 0}
        self._notes = None  # the server's notes for this recording, from start
        self._throttle = Throttle()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omni-recorder", daemon=True)

    @property
    def ticks(self) -> int:
        return self.writer.ticks if self.writer else 0

    def start(self) -> None:
        s = self.server
        offset = s.clock_offset_ns
        metadata = run_metadata(s.config, s.scene, s.driver_description(), s.start_tip, offset)
        self.writer = RecordingWriter(self.path, s.config.zenoh.device, metadata, offset, s.config.device.arm)
        now = python_monotonic_ns()
        self.writer.scene(now, s.scene)
        self.writer.log(now, "info", f"started: scene {s.scene.name!r}, driver {s.driver.name}, {1e9 / s.period_ns:g} Hz")
        self._notes = s.notes.reader()
        self._thread.start()

    def close(self) -> None:
        """Write what is left and finish the file (summary, statistics, index). After a write
        error, only try to finish it: if that fails too, ``omni-server recover`` reads it."""
        if self.writer is None:
            return
        self._stop.set()
        self._thread.join(timeout=60.0)
        if self.error is not None:
            try:
                self.writer.finish()
            except Exception as e:
                self.error = OSError(f"{describe(self.error)}; the file was left unfinished ({describe(e)}): "
                                     f"run omni-server recover {self.path}")  # fmt: skip
            return
        self._step()
        exit_code = int(self.server.control.i8[CT.exit])
        why = {EXIT_MAX_TICKS: "duration reached", EXIT_STOP: "stop requested"}.get(exit_code, "loop ended")
        self.writer.log(python_monotonic_ns(), "info", f"stopped: {why} after {self.writer.ticks} ticks")
        self.writer.finish()

    def _run(self) -> None:
        yield_to_servo()
        try:
            while not self._stop.is_set():
                self._step()
                time.sleep(0.02)
        except Exception as e:  # reported in the status line and the summary; the servo runs on
            self.error = e
            self.server.notes.leave(self._notes)

    def _step(self) -> None:
        self.writer.write_ticks(self.reader.drain())
        while self._notes:
            self._note(*self._notes.popleft())
        self.writer.flush()

    def _change(self, kind: str, data: dict) -> None:
        """A mid-run change, kept as metadata too (a re-simulation warns about it)."""
        self._changes[kind] += 1
        self.writer.add_metadata(f"{kind}.{self._changes[kind]}", {k: str(v) for k, v in data.items()})

    def _note(self, t_ns: int, kind: str, level: str, text: str, data: dict | None) -> None:
        if kind == "params" and data is not None:
            self._change("params", {"json": json.dumps(data)})
        if kind == "scene" and data is not None:  # every scene loaded, however quickly the next came
            scene = data["scene"]
            self._change("scene", {"name": scene.name, "source": scene.source, "toml": scene.text})
            self.writer.scene(t_ns, scene)
        if (line := self._throttle.text(t_ns, kind, text)) is not None:
            self.writer.log(t_ns, level, line)
