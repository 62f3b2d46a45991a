"""``omni-server recover``: a recording whose writer died (``kill -9``, power loss) rewritten
into a valid file. Its chunks were handed to the OS as they closed, so every whole one is still
there: read them in order until the first incomplete record, then write them out again with a
summary, statistics and index."""

from __future__ import annotations

from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .. import __version__
from .reader import RecordingError
from .writer import CHUNK_BYTES


def recover(path: str | Path, out: str | Path) -> dict:
    """Copy every readable schema, channel, message and metadata record of ``path`` to ``out``."""
    path, out = Path(path), Path(out)
    if path.resolve() == out.resolve():
        raise RecordingError(out, "recover writes a new file; give another output path")
    try:
        src = open(path, "rb")
    except OSError as e:
        raise RecordingError(path, f"cannot open: {e.strerror}") from None
    counts = {"messages": 0, "metadata": 0, "channels": 0}
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    stopped = "end of file"
    with src, open(out, "wb") as dst:
        writer = Writer(dst, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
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
            stopped = f"{type(e).__name__}: {e}"
        if not counts["messages"]:
            raise RecordingError(path, f"nothing readable to recover ({stopped})")
        writer.finish()
    return {"file": str(path), "out": str(out), **counts, "stopped_at": stopped}
