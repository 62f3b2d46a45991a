"""Reading recordings back: the tick channel as one array, and what ``omni-server info`` prints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream

from .. import faults
from ..errors import OmniError
from . import columns, ticks


class RecordingError(OmniError):
    """A file that is not a readable recording: names the file and the reason."""

    exit_code = 7

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")


def read(path: str | Path):
    """(tick records, {topic: message count}, {metadata name: dict}) of a recording."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise RecordingError(path, f"cannot open: {e.strerror}") from None
    if size == 0:
        raise RecordingError(path, "empty file")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(path, "not an MCAP file (bad magic)")
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise ValueError("no summary or statistics at the end of the file")
            channels = summary.channels
            counts = {channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
            # Only the tick channel is decoded: the display channels hold most of the messages.
            tick = [c.id for c in channels.values() if c.message_encoding == ticks.MESSAGE_ENCODING
                    and summary.schemas.get(c.schema_id) and summary.schemas[c.schema_id].name == ticks.SCHEMA_NAME]  # fmt: skip
            old = [c.topic for c in channels.values() if c.message_encoding == columns.MESSAGE_ENCODING]
            if tick:
                batches = _tick_messages(f, reader, summary, tick[0])
            else:  # a recording from before the tick channel was a ROS 2 message
                batches = [columns.decode(message.data) for _, _, message in reader.iter_messages(topics=old)] if old else []
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, ValueError, EOFError, KeyError, zstandard.ZstdError) as e:
            raise RecordingError(path, f"corrupt or truncated ({type(e).__name__}: {e}); if the recorder was killed, "
                                       f"`omni-server recover {path}` rewrites what is readable into a valid file") from None  # fmt: skip
    if not batches:
        raise RecordingError(path, "holds no tick channel")
    return np.concatenate(batches), counts, metadata


def _tick_messages(f, reader, summary, channel: int) -> list[np.ndarray]:
    """The tick channel's records, chunk by chunk in file order (the order written)."""
    if not summary.chunk_indexes:  # an unchunked file (another tool's): message by message
        return [ticks.records_of(b"".join(m.data[len(ticks.CDR_LE) :] for _, c, m in reader.iter_messages(log_time_order=False) if c.id == channel))]
    batches = []
    for index in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset):
        if channel not in index.message_index_offsets:
            continue  # a chunk of display messages only
        f.seek(index.chunk_start_offset + 9)  # past the record's opcode and length
        stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(f)), validate_crc=True)
        batches.append(ticks.scan_chunk(stream.read(size), channel))
    return batches


def describe(path: str | Path) -> dict:
    """Channels and counts, duration, achieved tick rate, gaps and faults."""
    records, counts, metadata = read(path)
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
        "metadata": sorted(metadata),
    }
