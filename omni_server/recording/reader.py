"""Reading recordings back: the tick channel as one array, and what ``omni-server info`` prints."""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import FOOTER_SIZE, MAGIC_SIZE, make_reader
from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream

from .. import faults
from ..bounded import excess
from ..errors import OmniError
from ..servo.record import missing_fields
from . import columns, ticks

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(OmniError):
    """A file that is not a readable recording: names the file and the reason."""

    exit_code = 7

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")


def opened(path: Path) -> BinaryIO:
    """``path`` opened to read, if it is a regular file: a FIFO would block its reader, a folder or
    a device is no recording. Opened without blocking and checked once open, so nothing else can be
    swapped in between."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except (OSError, ValueError) as e:  # ValueError: a NUL in the name
        raise RecordingError(path, f"cannot open: {getattr(e, 'strerror', None) or e}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise RecordingError(path, "is not a regular file")
    return open(fd, "rb")


def read(path: str | Path, device: str | None = None):
    """(tick records, {topic: message count}, {metadata name: dict}) of a recording: of
    ``device``, by name, in a recording of several (``device_metadata``)."""
    return read_recording(path, device)[:3]


def device_of(topic: str) -> str:
    """The device a tick channel's topic names: ``/left/ticks`` -> ``left``."""
    return topic.strip("/").split("/")[0]


def _chosen(path: Path, candidates: list, device: str | None):
    """The tick channel of ``device`` among ``candidates``; with no name, the only one. A topic
    written twice (a file another tool rewrote) is its first channel's."""
    firsts = {}
    for c in candidates:
        firsts.setdefault(device_of(c.topic), c)
    names, candidates = list(firsts), list(firsts.values())
    if device is None:
        if len(candidates) > 1:
            raise RecordingError(path, f"holds {len(names)} devices ({', '.join(names)}): choose one with --device")
        return candidates[0]
    if device not in names:
        raise RecordingError(path, f"holds no device {device!r}; it holds {', '.join(names)}")
    return candidates[names.index(device)]


def device_metadata(metadata: dict[str, dict[str, str]], device: str) -> dict[str, dict[str, str]]:
    """One device's metadata out of a recording of several: its ``<name>/`` entries named as a
    one-device recording names them (``config``, ``scene``, ``scene.1``, ...), over the shared
    ones; a one-device recording's as it is. So whatever reads one device's recording (info,
    replay, re-simulation, analyze) reads a device of several the same way."""
    try:
        names = json.loads(metadata.get("omni_server", {}).get("devices", "[]"))
    except ValueError:
        names = []
    if not names:
        return metadata
    prefix = f"{device}/"
    shared = {n: m for n, m in metadata.items() if not any(n.startswith(f"{d}/") for d in names)}
    return shared | {n[len(prefix) :]: m for n, m in metadata.items() if n.startswith(prefix)}


def devices(path: str | Path) -> list[str]:
    """The names of the devices a recording holds, in the order written; none if it is no
    readable recording (``read`` says why)."""
    with opened(Path(path)) as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, ValueError, EOFError, KeyError, OSError, zstandard.ZstdError):
            return []
    if summary is None:
        return []
    return list(dict.fromkeys(device_of(c.topic) for c in _tick_channels(summary) or _column_channels(summary)))


def _tick_channels(summary) -> list:
    return [c for c in summary.channels.values() if c.message_encoding == ticks.MESSAGE_ENCODING
            and summary.schemas.get(c.schema_id) and summary.schemas[c.schema_id].name == ticks.SCHEMA_NAME]  # fmt: skip


def _column_channels(summary) -> list:
    """A recording's from before the tick channel was a ROS 2 message."""
    return [c for c in summary.channels.values() if c.message_encoding == columns.MESSAGE_ENCODING]


def read_recording(path: str | Path, device: str | None = None):
    """``read``'s three, then the fields of the record that the file does not hold (an older
    version's; they read as ``servo.record.MISSING``)."""
    path = Path(path)
    with opened(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise RecordingError(path, "empty file")
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(path, "not an MCAP file (bad magic)")
        f.seek(0)
        try:
            if size < 2 * MAGIC_SIZE + FOOTER_SIZE:
                raise EOFError(f"{size} bytes, too few for an MCAP file's magic and footer")
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise ValueError("no summary or statistics at the end of the file")
            channels = summary.channels
            counts = {channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
            # Only the tick channel is decoded: the display channels hold most of the messages.
            tick, old = _tick_channels(summary), _column_channels(summary)
            if not (tick or old):
                raise RecordingError(path, "holds no tick channel")
            channel = _chosen(path, tick or old, device)
            if tick:
                found = ticks.layout(summary.schemas[channel.schema_id].data)
                batches = _tick_messages(f, reader, summary, channel.id, found)
            else:  # a recording from before the tick channel was a ROS 2 message
                found = columns.DTYPE
                batches = [columns.decode(message.data) for _, _, message in reader.iter_messages(topics=[channel.topic])]
            metadata = device_metadata({m.name: dict(m.metadata) for m in reader.iter_metadata()}, device_of(channel.topic))
        except ticks.UnknownLayout as e:
            raise RecordingError(path, f"its {ticks.SCHEMA_NAME} definition is not one this version reads: {e}") from None
        except (McapError, ValueError, EOFError, KeyError, zstandard.ZstdError) as e:
            raise RecordingError(path, f"corrupt or truncated ({type(e).__name__}: {e}); if the recorder was killed, "
                                       f"`omni-server recover {path}` rewrites what is readable into a valid file") from None  # fmt: skip
    if not sum(len(b) for b in batches):
        raise RecordingError(path, "holds no ticks")
    records = np.concatenate(batches)
    _check_metadata(path, metadata)
    return records, counts, metadata, missing_fields(found)


def _json_object(text: str) -> None:
    if (why := excess(text)) is not None:
        raise ValueError(f"not accepted as JSON: {why}")
    try:
        value = json.loads(text)
    except ValueError:
        raise ValueError("not JSON") from None
    if not isinstance(value, dict):
        raise ValueError(f"a JSON {type(value).__name__}, not an object")


def _rate(text: str) -> None:
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError("not a rate in Hz")


def _integer(text: str) -> None:
    try:
        int(text)
    except ValueError:
        raise ValueError("not an integer") from None


#: The metadata values this version reads, each with how it is checked (raises ValueError): so
#: that what reads them (info, replay, re-simulation, analyze) finds them whole, and a file with
#: one of them broken is refused in one line.
METADATA = {("config", "json"): _json_object, ("omni_server", "driver"): _json_object, ("omni_server", "rate_hz"): _rate,
            ("omni_server", "clock_offset_ns"): _integer}  # fmt: skip


def _check_metadata(path: Path, metadata: dict[str, dict[str, str]]) -> None:
    for (name, key), check in METADATA.items():
        text = metadata.get(name, {}).get(key)
        if text is None:  # an older recording's, or none: each reader says what it needs
            continue
        try:
            check(text)
        except ValueError as e:
            raise RecordingError(path, f"metadata {name}.{key} is broken: {e}") from None


def _tick_messages(f, reader, summary, channel: int, found: np.dtype) -> list[np.ndarray]:
    """The tick channel's records, chunk by chunk in file order (the order written); ``found``:
    the layout of their messages (ticks.layout)."""
    if not summary.chunk_indexes:  # an unchunked file (another tool's): message by message
        messages = reader.iter_messages(log_time_order=False)
        bodies = b"".join(m.data[len(ticks.CDR_LE) :] for _, c, m in messages if c.id == channel)
        return [ticks.records_of(bodies, found)]
    batches = []
    for index in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset):
        if channel not in index.message_index_offsets:
            continue  # a chunk of display messages only
        f.seek(index.chunk_start_offset + 9)  # past the record's opcode and length
        stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(f)), validate_crc=True)
        batches.append(ticks.scan_chunk(stream.read(size), channel, found))
    return batches


def describe(path: str | Path, device: str | None = None) -> dict:
    """Channels and counts, duration, achieved tick rate, gaps, faults and the record's fields
    the file does not hold; of every device of a recording of several, each under its name,
    unless ``device`` names one."""
    if device is None and len(names := devices(path)) > 1:
        return {"file": str(path), "devices": {name: describe(path, name) for name in names}}
    records, counts, metadata, missing = read_recording(path, device)
    t = records["t_ns"].astype(np.int64)
    duration = (t[-1] - t[0]) * 1e-9
    rate = float(metadata.get("omni_server", {}).get("rate_hz", 0.0)) or None
    period = 1e9 / rate if rate else float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    tick_gaps = np.flatnonzero(np.diff(records["tick"]) != 1)
    late = records["period_error_ns"] > period
    fault_counts = {name: int(np.count_nonzero(records["flags"] & bit)) for bit, name in faults.NAMES.items()
                    if np.any(records["flags"] & bit)}  # fmt: skip
    return {
        "file": str(path),
        "channels": counts,
        "ticks": int(len(records)),
        "duration_s": duration,
        "tick_rate_hz": (len(records) - 1) / duration if duration > 0 else 0.0,
        "configured_rate_hz": rate,
        "gaps": {"missing_records": [int(records["tick"][i]) + 1 for i in tick_gaps], "late_ticks": int(np.count_nonzero(late))},
        "faults": fault_counts,
        "missing_fields": missing,
        "metadata": sorted(metadata),
    }
