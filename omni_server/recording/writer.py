"""Writing recordings (docs/architecture.md): never on the servo thread.

``RecordingWriter`` is one MCAP file and a ROS 2 bag (profile ``ros2``, every channel CDR): the
tick channel ``/<device>/ticks`` (a message a tick, ``recording/ticks.py``), the display channels
at display rate (``recording/ros2.py``: ``/tf``, ``joint_states``, ``pose``, ``wrench``,
``haptics``; ``scene`` on each scene; ``/rosout`` for start, stop, faults and commands) and the
metadata (config, scene text, device, software, start tip). A recording of several devices
holds each one's channels under its name (``/left/ticks``) and its metadata too (``left/config``),
``/tf`` and ``/rosout`` shared. zstd chunks of about
a second, flushed to the OS as they close, so ``kill -9`` loses at most the chunk being built
(``omni-server recover`` rewrites the rest into a whole file).

``Recorder`` runs one for a live server (and the devices it leads), on its own thread with its
own ring readers: an MCAP
chunk flush takes 3-7 ms (measured), and it must hold up neither the loop nor the zenoh publisher.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import threading
import time
import warnings
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..config import ConfigWarning, config_from_table
from ..errors import describe
from ..kinematics import Arm
from ..notes import Throttle
from ..servo.clock import python_monotonic_ns
from ..servo.scheduling import yield_to_servo
from ..servo.loop import CT, EXIT_MAX_TICKS, EXIT_STOP
from . import ticks
from .display import DISPLAY_HZ, Display, Shown, channels, shown

#: Uncompressed bytes per chunk: about 0.6 s of ticks at 1 kHz, with the display channels.
CHUNK_BYTES = 256 * 1024


class RecordingWriter:
    """Writes one recording of ``devices`` (Shown), the first device's metadata first.
    ``clock_offset_ns`` turns the loop's CLOCK_MONOTONIC stamps into the wall-clock log times
    Foxglove shows. ``/tf`` and ``/rosout`` are every device's."""

    def __init__(self, path: str | Path, devices: list[Shown], metadata: dict[str, dict[str, str]], clock_offset_ns: int,
                 display_hz: float = DISPLAY_HZ):  # fmt: skip
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.offset = int(clock_offset_ns)
        self.names = [d.name for d in devices]
        self.displays = [Display(d.arm, clock_offset_ns, display_hz, d.frames, d.label) for d in devices]
        self.ticks = [0] * len(devices)
        self._file = open(self.path, "wb")
        self._mcap = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library=f"omni_server {__version__}")
        self._channels, schemas, topics = {}, {}, {}
        for k, d in enumerate(devices):
            for channel, (topic, typename, definition) in channels(d.name).items():
                if typename not in schemas:
                    schemas[typename] = self._mcap.register_schema(typename, ticks.SCHEMA_ENCODING, definition)
                if topic not in topics:
                    topics[topic] = self._mcap.register_channel(topic, ticks.MESSAGE_ENCODING, schemas[typename])
                self._channels[k, channel] = topics[topic]
        self._sequence = dict.fromkeys(topics.values(), 0)
        for name, data in metadata.items():
            self._mcap.add_metadata(name, data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._mcap.add_metadata(name, data)

    def _put(self, device: int, channel: str, t_ns: int, data: bytes) -> None:
        t, ident = t_ns + self.offset, self._channels[device, channel]
        self._mcap.add_message(ident, log_time=t, data=data, publish_time=t, sequence=self._sequence[ident])
        self._sequence[ident] += 1

    def log(self, t_ns: int, level: str, message: str, device: int = 0) -> None:
        self._put(device, *self.displays[device].log(t_ns, level, message))

    def scene(self, t_ns: int, scene, device: int = 0) -> None:
        self._put(device, *self.displays[device].scene(t_ns, scene))

    def write_ticks(self, batch: np.ndarray, device: int = 0) -> None:
        """Records in tick order, each a message at its tick's time; the display channels and
        fault logs follow them."""
        for t_ns, data in zip(batch["t_ns"].tolist(), ticks.payloads(batch)):
            self._put(device, "ticks", t_ns, data)
        self.ticks[device] += len(batch)
        for message in self.displays[device].messages(batch):
            self._put(device, *message)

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


def rig_metadata(runs: list[tuple[str, dict]], clock_offset_ns: int) -> dict[str, dict[str, str]]:
    """The metadata of a recording of ``runs``, (device name, its run_metadata) each: one device's
    as it is; several's each under its name (``left/config``; reader.device_metadata reads one
    back as a recording of its own), and ``omni_server`` naming them."""
    if len(runs) == 1:
        return runs[0][1]
    names = [name for name, _ in runs]
    head = {"software": f"omni_server {__version__}", "devices": json.dumps(names), "clock_offset_ns": str(clock_offset_ns)}
    return {"omni_server": head} | {f"{name}/{key}": value for name, metadata in runs for key, value in metadata.items()}


def write_records(path, records: np.ndarray, metadata: dict, scene, note: str) -> int:
    """A whole recording of one device from tick records already in hand (a re-simulation's);
    returns its ticks."""
    with warnings.catch_warnings():  # a recording's own keys in an older layout are not the user's to fix
        warnings.simplefilter("ignore", ConfigWarning)
        config = config_from_table(json.loads(metadata["config"]["json"]), str(path))
    offset = int(metadata["omni_server"].get("clock_offset_ns", 0))
    writer = RecordingWriter(path, [shown(config)], metadata, offset)
    t0 = int(records["t_ns"][0]) if len(records) else 0
    writer.scene(t0, scene)
    writer.log(t0, "info", note)
    for i in range(0, len(records), 1000):  # an hour's messages at once would take gigabytes
        writer.write_ticks(records[i : i + 1000])
    writer.finish()
    return writer.ticks[0]


class Recorder:
    """Records every tick of ``server`` to the MCAP file at ``path``, and its notes and scenes;
    and those of every device it leads (a rig's, ``Server.devices``): one file, each device's
    channels under its name.

    It reads the rings on its own, so a write error (a full disk) stops only the recording: the
    servo runs on, ``error`` says why, and the file is finished as far as it can be."""

    component = "recorder"
    critical = False  # the server runs on without it

    def __init__(self, server, path: str | Path):
        self.server = server
        self.servers = server.devices()
        self.readers = [s.ring.reader(start=0) for s in self.servers]
        self.reader = self.readers[0]
        self.path = Path(path)
        self.writer: RecordingWriter | None = None  # opened at start, when the devices are open
        self.error: BaseException | None = None
        self._changes = [{"scene": 0, "params": 0} for _ in self.servers]
        self._notes = []  # each server's notes for this recording, from start
        self._throttles = [Throttle() for _ in self.servers]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omni-recorder", daemon=True)

    @property
    def ticks(self) -> int:
        """The first device's ticks recorded (every device's: ``writer.ticks``)."""
        return self.writer.ticks[0] if self.writer else 0

    @property
    def ticks_by_device(self) -> dict[str, int]:
        """Each device's ticks recorded, by name, when it records several (else empty)."""
        if self.writer is None or len(self.servers) == 1:
            return {}
        return dict(zip(self.writer.names, self.writer.ticks))

    def start(self) -> None:
        offset = self.server.clock_offset_ns
        runs = [(s.config.zenoh.device, run_metadata(s.config, s.scene, s.driver_description(), s.start_tip, offset)) for s in self.servers]
        try:
            self.writer = RecordingWriter(self.path, [shown(s.config, len(self.servers) > 1) for s in self.servers], rig_metadata(runs, offset), offset)
            now = python_monotonic_ns()
            for k, s in enumerate(self.servers):
                self.writer.scene(now, s.scene, k)
                self.writer.log(now, "info", f"started: scene {s.scene.name!r}, driver {s.driver.name}, {1e9 / s.period_ns:g} Hz", k)
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise  # no file to write to: the run does not start
            self.error = e  # a full disk from the first bytes on: the recording stops, the run goes on
            return
        self._notes = [s.notes.reader() for s in self.servers]
        self._thread.start()

    def close(self) -> None:
        """Write what is left and finish the file (summary, statistics, index). After a write
        error, only try to finish it: if that fails too, ``omni-server recover`` reads it."""
        if self.writer is None:
            return
        self._stop.set()
        if self._thread.ident is not None:  # it never started if the disk was full at once
            self._thread.join(timeout=60.0)
        if self.error is not None:
            try:
                self.writer.finish()
            except Exception as e:
                self.error = OSError(f"{describe(self.error)}; the file was left unfinished ({describe(e)}): "
                                     f"run omni-server recover {self.path}")  # fmt: skip
            return
        self._step()
        for k, s in enumerate(self.servers):
            exit_code = int(s.control.i8[CT.exit])
            why = {EXIT_MAX_TICKS: "duration reached", EXIT_STOP: "stop requested"}.get(exit_code, "loop ended")
            self.writer.log(python_monotonic_ns(), "info", f"stopped: {why} after {self.writer.ticks[k]} ticks", k)
        self.writer.finish()

    def _run(self) -> None:
        yield_to_servo()
        try:
            while not self._stop.is_set():
                self._step()
                time.sleep(0.02)
        except Exception as e:  # reported in the status line and the summary; the servo runs on
            self.error = e
            for s, notes in zip(self.servers, self._notes):
                s.notes.leave(notes)

    def _step(self) -> None:
        for k, (reader, notes) in enumerate(zip(self.readers, self._notes)):
            self.writer.write_ticks(reader.drain(), k)
            while notes:
                self._note(k, *notes.popleft())
        self.writer.flush()

    def _change(self, k: int, kind: str, data: dict) -> None:
        """A mid-run change, kept as metadata too (a re-simulation warns about it)."""
        self._changes[k][kind] += 1
        name = f"{kind}.{self._changes[k][kind]}"
        if len(self.servers) > 1:
            name = f"{self.writer.names[k]}/{name}"
        self.writer.add_metadata(name, {key: str(v) for key, v in data.items()})

    def _note(self, k: int, t_ns: int, kind: str, level: str, text: str, data: dict | None) -> None:
        if kind == "params" and data is not None:
            self._change(k, "params", {"json": json.dumps(data)})
        if kind == "scene" and data is not None:  # every scene loaded, however quickly the next came
            scene = data["scene"]
            self._change(k, "scene", {"name": scene.name, "source": scene.source, "toml": scene.text})
            self.writer.scene(t_ns, scene, k)
        if (line := self._throttles[k].text(t_ns, kind, text)) is not None:
            self.writer.log(t_ns, level, line, k)
