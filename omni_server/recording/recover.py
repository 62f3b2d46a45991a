"""``omni-server recover``: a recording whose writer died (``kill -9``, power loss) rewritten
into a valid file. Its chunks were handed to the OS as they closed, so every whole one is still
there: read them in order until the first incomplete record, then write them out again with a
summary, statistics and index."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .. import __version__
from .reader import RecordingError, opened
from .writer import CHUNK_BYTES


def recover(path: str | Path, out: str | Path) -> dict:
    """Copy every readable schema, channel, message and metadata record of ``path`` to ``out``."""
    path, out = Path(path), Path(out)
    if path.resolve() == out.resolve():
        raise RecordingError(out, "recover writes a new file; give another output path")
    counts = {"messages": 0, "metadata": 0, "channels": 0}
    # Without blocking: a FIFO nobody reads fails at once (ENXIO) instead of waiting for good.
    fd_flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NONBLOCK | os.O_CLOEXEC
    with opened(path) as src, open(os.open(out, fd_flags, 0o666), "wb") as dst:
        writer = Writer(dst, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        stopped = _copy(src, writer, counts)
        if not counts["messages"]:
            if stat.S_ISREG(os.fstat(dst.fileno()).st_mode):  # not /dev/null
                out.unlink()
            raise RecordingError(path, f"nothing readable to recover ({stopped})")
        writer.finish()
    return {"file": str(path), "out": str(out), **counts, "stopped_at": stopped}


def _copy(src, writer: Writer, counts: dict) -> str:
    """Copy ``src``'s records to ``writer`` up to the first incomplete one, counting them in
    ``counts``; returns where it stopped."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    started = False
    try:
        for record in StreamReader(src, validate_crcs=True).records:
            if not started:  # with the file's profile (ros2), so that ROS 2 tools read it too
                writer.start(profile=record.profile if isinstance(record, Header) else "", library=f"omni_server {__version__} (recovered)")
                started = True
            if isinstance(record, Schema):
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                channels[record.id] = writer.register_channel(record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                                                              record.metadata)  # fmt: skip
                counts["channels"] += 1
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence)
                counts["messages"] += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
                counts["metadata"] += 1
    except (McapError, ValueError, EOFError) as e:  # the first incomplete record: the rest was lost
        return f"{type(e).__name__}: {e}"
    return "end of file"
