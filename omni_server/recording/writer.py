"""The recorder: its own thread and its own ring reader, so an MCAP chunk flush (3-7 ms, measured)
never holds up the servo loop or the zenoh publisher.

Channels so far: ``/omni0/ticks``, every tick, in batches (``recording/ticks.py``), zstd-compressed
chunks. The config, the scene text, the device and the software version go in as metadata.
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
from ..servo.clock import yield_to_servo
from . import ticks

#: Records per tick message: 100 ms at 1 kHz.
BATCH = 100
#: Uncompressed bytes per chunk: at 264 bytes a tick, about one second of ticks at 1 kHz.
CHUNK_BYTES = 256 * 1024


class Recorder:
    """Records every tick of ``server`` to the MCAP file at ``path``."""

    def __init__(self, server, path: str | Path):
        self.server, self.path = server, Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.reader = server.ring.reader(start=0)
        self.ticks = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omni-recorder", daemon=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"omni_server {__version__}")
        schema = self._writer.register_schema(ticks.SCHEMA_NAME, ticks.SCHEMA_ENCODING, ticks.schema())
        self._channel = self._writer.register_channel(f"/{server.config.zenoh.device}/ticks", ticks.MESSAGE_ENCODING, schema)
        self._sequence = 0
        self._pending: list[np.ndarray] = []
        config = server.config
        self._writer.add_metadata("omni_server", {"software": f"omni_server {__version__}", "device": config.device.model,
                                                  "rate_hz": str(1e9 / server.period_ns)})  # fmt: skip
        self._writer.add_metadata("config", {"json": json.dumps(dataclasses.asdict(config))})
        self._writer.add_metadata("scene", {"name": server.scene.name, "source": server.scene.source, "toml": server.scene.text})

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Write what is left and finish the file (summary, statistics, index)."""
        self._stop.set()
        self._thread.join(timeout=60.0)
        self._write(self.reader.drain(), final=True)
        self._writer.finish()
        self._file.close()

    def _run(self) -> None:
        yield_to_servo()
        try:
            while not self._stop.is_set():
                self._write(self.reader.drain(), final=False)
                time.sleep(0.02)
        except BaseException as e:  # reported in the server summary
            self.error = e

    def _write(self, batch, final: bool) -> None:
        """Write whole batches of BATCH records (and, when final, the rest)."""
        if len(batch):
            self._pending = [*self._pending, batch]
        pending = np.concatenate(self._pending) if self._pending else batch[:0]
        while len(pending) >= BATCH or (final and len(pending)):
            part, pending = pending[:BATCH], pending[BATCH:]
            t = int(part["t_ns"][0])
            self._writer.add_message(self._channel, log_time=t, data=ticks.encode(part), publish_time=t, sequence=self._sequence)
            self._sequence += 1
            self.ticks += len(part)
        self._pending = [pending] if len(pending) else []
