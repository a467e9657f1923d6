"""MCAP logs: writing is the Rust :class:`McapLogger` (re-exported here); reading uses the
official ``mcap`` reader (``pip install elasticflow[mcap]``).

:func:`read_log` also reads a log whose writer was killed before ``close()``: such a file has no
summary or footer, and every message of its complete chunks (everything up to the last flush)
is returned, with ``complete=False``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from elasticflow._core import McapLogger

__all__ = ["LogContents", "LogMessage", "McapLogger", "read_log"]


@dataclass(frozen=True)
class LogMessage:
    """One logged message: its topic, log time (ns) and decoded JSON payload."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass
class LogContents:
    """Messages (in file order), metadata records and whether the file was closed properly."""

    messages: list[LogMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)

    def topic(self, name: str) -> list[LogMessage]:
        """The messages of one topic, in file order."""
        return [m for m in self.messages if m.topic == name]


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> LogContents:
    """Reads an MCAP file written by :class:`McapLogger` with the official ``mcap`` reader.

    Streams the records in file order (chunks decompressed, CRCs checked), so a file without a
    footer (writer killed) yields everything in its complete chunks.
    """
    try:
        from mcap.exceptions import McapError
        from mcap.records import Channel, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading MCAP logs needs the 'mcap' package: pip install 'elasticflow[mcap]'"
        ) from e
    wanted = None if topics is None else set(topics)
    out = LogContents()
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    schema = schemas.get(record.schema_id)
                    if schema is not None and schema.encoding == "jsonschema":
                        out.schemas[record.topic] = json.loads(schema.data)
                elif isinstance(record, Message):
                    topic = channels[record.channel_id].topic
                    if wanted is None or topic in wanted:
                        out.messages.append(
                            LogMessage(topic, record.log_time, json.loads(record.data))
                        )
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    out.complete = True
        except (McapError, struct.error, EOFError):
            pass  # a truncated tail (the writer was killed): keep what was complete
    return out
