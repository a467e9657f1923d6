"""MCAP logs: writing is the Rust :class:`McapLogger` (re-exported here); reading uses the
official ``mcap`` reader (``pip install elasticflow[mcap]``).

A log whose writer was killed before ``close()`` (SIGKILL, power loss after the OS wrote it) is
still a valid MCAP file: the writer ends the file with a provisional footer after every flush,
so every reader (``mcap`` streaming or seeking, Foxglove) reads every message up to the last
flush. Only the summary section (the index and statistics) is missing; :func:`read_log` returns
such a file with ``complete=False``, and :func:`recover_log` (``elasticflow recover-log KILLED
OUT``) rewrites it as a complete file with its summary.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from elasticflow._core import McapLogger

__all__ = ["LogContents", "LogMessage", "McapLogger", "read_log", "recover_log"]


@dataclass(frozen=True)
class LogMessage:
    """One logged message: its topic, log time (ns) and decoded JSON payload."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass
class LogContents:
    """Messages (in file order), metadata records and whether the file was closed properly
    (``complete``: it ends with the writer's summary section, not a provisional footer)."""

    messages: list[LogMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)

    def topic(self, name: str) -> list[LogMessage]:
        """The messages of one topic, in file order."""
        return [m for m in self.messages if m.topic == name]


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> LogContents:
    """Reads an MCAP file written by :class:`McapLogger` with the official ``mcap`` reader.

    Streams the records in file order (chunks decompressed, CRCs checked), so a file whose
    writer was killed yields every message up to its last flush (``complete=False``), and a
    file truncated by other means everything in its complete chunks.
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
                    out.complete = record.summary_start != 0  # 0: the provisional footer
        except (McapError, struct.error, EOFError):
            pass  # a truncated tail (the writer was killed): keep what was complete
    return out


def recover_log(src: str | Path, dst: str | Path, compression: str | None = "zstd") -> int:
    """Rewrites the log ``src`` (typically one whose writer was killed) as a complete MCAP file
    ``dst`` with its summary and index: the same messages, log times, topics, schemas and
    metadata. Returns the number of messages. ``dst`` must be a new path (never ``src``)."""
    from elasticflow.checks import InputError
    from elasticflow.outputs import check_output

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise FileNotFoundError(f"log: {src} is not a file")
    if dst.exists() or dst.is_symlink():
        raise InputError(f"out: {dst} exists; recover-log writes a new file only")
    check_output("out", dst, inputs=[src])
    with open(src, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise InputError(f"log: {src} is not an MCAP file (no MCAP magic)")
    contents = read_log(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.partial")
    log = McapLogger(tmp, compression=compression)
    try:
        for name, entries in contents.metadata.items():
            log.add_metadata(name, entries)
        for m in contents.messages:
            log.log(m.topic, m.log_time_ns, m.data)
        log.close()
        tmp.replace(dst)
    except BaseException:
        log.close()
        tmp.unlink(missing_ok=True)
        raise
    return len(contents.messages)


def main(argv: list[str] | None = None) -> int:
    """``elasticflow recover-log KILLED.mcap OUT.mcap``; returns the exit code."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="elasticflow recover-log",
        description="Rewrite an MCAP log whose writer was killed (no summary section) as a "
        "complete file with its index. The input is only read.",
    )
    ap.add_argument("log", help="the log to recover")
    ap.add_argument("out", help="the new, complete MCAP file")
    args = ap.parse_args(argv)
    try:
        n = recover_log(args.log, args.out)
    except (ValueError, OSError, ImportError) as e:
        print(f"elasticflow recover-log: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({n} messages, with summary)")
    return 0
