"""MCAP logs: writing is the Rust :class:`McapLogger` (re-exported here); reading and recovery
are this module's own bounded reader (decompression needs ``pip install elasticflow[mcap]``).

A log whose writer was killed before ``close()`` (SIGKILL, power loss after the OS wrote it), or
whose disk filled up, is still a valid MCAP file: the writer ends the file with a provisional
footer after every flush, and puts it back after a failed write, so every reader (``mcap``
streaming or seeking, Foxglove) reads every message up to the last flush. Only the summary
section (the index and statistics) is missing; :func:`read_log` returns such a file with
``complete=False``, and :func:`recover_log` (``elasticflow recover-log KILLED OUT``) rewrites it
as a complete file with its summary.

The reader trusts nothing in the file: every length is checked against the file before it is
read (a record claiming a huge length allocates nothing), decompression stops at the size a
chunk declares, CRCs are checked, and a payload must be a JSON object nested at most as deep as
the writer allows. Every structural surprise is one line naming where it is, ``byte OFFSET
(record N): what``. A damaged chunk or record is skipped and counted; after a record whose
length cannot be trusted, reading resumes at the next intact chunk (its CRC checked).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from elasticflow._core import McapLogger
from elasticflow.checks import InputError
from elasticflow.outputs import OutputError, check_output, temp_path, writing

__all__ = [
    "LogContents",
    "LogError",
    "LogMessage",
    "McapLogger",
    "NothingRecoverable",
    "RecoveryReport",
    "read_log",
    "recover_log",
]

MAGIC = b"\x89MCAP0\r\n"
#: Largest record, and largest uncompressed chunk, the reader reads (bytes). The writer's
#: chunks are about 1 MiB; a record claiming more is skipped, never allocated.
MAX_RECORD_BYTES = 256 << 20
#: Deepest nesting of a payload's JSON: the writer's limit (64 levels below the payload).
MAX_PAYLOAD_DEPTH = 65
_MAX_SCHEMA_DEPTH = 2 * MAX_PAYLOAD_DEPTH + 2  # a schema nests "properties" / "items"
#: Most problems kept word for word in :attr:`LogContents.damage` (the counters count all).
MAX_DAMAGE_LINES = 1000

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_METADATA, _DATA_END = 0x0C, 0x0F
_NAMES = {
    0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
    0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
    0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
    0x0E: "summary offset", 0x0F: "data end",
}  # fmt: skip
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 8  # times, sizes, CRC, compression length, records length
_WINDOW = 1 << 20  # bytes searched at a time for the next intact chunk


class LogError(InputError):
    """A log that cannot be read as asked: one line naming the file and, for damage, the byte
    offset and the record (counted from 1 after the magic)."""


class NothingRecoverable(LogError):
    """:func:`recover_log` found no message it could keep; nothing was written."""


class _Bad(Exception):
    """A structural surprise inside one record; its text says what (no location)."""


@dataclass(frozen=True)
class LogMessage:
    """One logged message: its topic, log time (ns) and decoded JSON payload."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass
class LogContents:
    """Messages (in file order), metadata records and whether the file was closed properly
    (``complete``: it ends with the writer's summary section, not a provisional footer).

    What could not be read is listed in ``damage`` (one line each, ``byte OFFSET (record N):
    what``) and counted: ``chunks_skipped`` (damaged chunks), ``records_skipped`` (other
    records), ``messages_skipped`` (messages inside readable chunks: an undefined channel, a
    payload that is not a JSON object) and ``bytes_lost`` (of the file's ``size``).
    """

    messages: list[LogMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    damage: list[str] = field(default_factory=list)
    chunks_skipped: int = 0
    records_skipped: int = 0
    messages_skipped: int = 0
    bytes_lost: int = 0
    size: int = 0

    def topic(self, name: str) -> list[LogMessage]:
        """The messages of one topic, in file order."""
        return [m for m in self.messages if m.topic == name]

    def losses(self) -> str:
        """What was lost, in words: ``2 damaged chunks, 1 other record, 3 messages, 4,096 of
        90,112 bytes``, or ``nothing``."""
        parts = [
            _count(self.chunks_skipped, "damaged chunk"),
            _count(self.records_skipped, "other record"),
            _count(self.messages_skipped, "message"),
        ]
        said = [p for p in parts if not p.startswith("0 ")]
        if self.bytes_lost:
            said.append(f"{self.bytes_lost:,} of {self.size:,} bytes")
        return ", ".join(said) or "nothing"


def _count(n: int, what: str) -> str:
    return f"{n:,} {what}{'' if n == 1 else 's'}"


class _Fields:
    """A bounds-checked cursor over one record's body: every length is checked against what
    is left before anything is read."""

    __slots__ = ("buf", "pos")

    def __init__(self, buf: bytes) -> None:
        self.buf, self.pos = buf, 0

    def take(self, n: int) -> bytes:
        left = len(self.buf) - self.pos
        if n > left:
            raise _Bad(f"a field claims {n:,} bytes, {left:,} are left in the record")
        self.pos += n
        return self.buf[self.pos - n : self.pos]

    def uint(self, size: int) -> int:
        return int.from_bytes(self.take(size), "little")

    def text(self) -> str:
        try:
            return self.take(self.uint(4)).decode("utf-8")
        except UnicodeDecodeError:
            raise _Bad("a string is not UTF-8") from None

    def strings(self) -> dict[str, str]:
        inner = _Fields(self.take(self.uint(4)))
        out: dict[str, str] = {}
        while inner.pos < len(inner.buf):
            key = inner.text()
            out[key] = inner.text()
        return out

    def rest(self) -> bytes:
        return self.take(len(self.buf) - self.pos)


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def _json_depth_ok(data: bytes, limit: int) -> bool:
    """Whether the JSON text ``data`` nests at most ``limit`` arrays / objects (brackets inside
    strings do not count): checked before decoding, so no decoder recursion is deep. A text
    the decoder would refuse may count deeper than it is, never shallower."""
    if data.count(b"{") + data.count(b"[") <= limit:
        return True
    a = np.frombuffer(_STRING.sub(b"", data), dtype=np.uint8)
    step = ((a == 0x7B) | (a == 0x5B)).astype(np.int64) - ((a == 0x7D) | (a == 0x5D))
    return step.size == 0 or int(np.cumsum(step).max()) <= limit


def _finite_float(text: str) -> float:
    v = float(text)
    if v in (float("inf"), float("-inf")):
        raise ValueError(f"number {text[:20]} is out of range")
    return v


def _no_constant(text: str) -> Any:
    raise ValueError(f"{text} is not a JSON number")


def _json(data: bytes, limit: int, what: str) -> Any:
    """``data`` decoded as strict JSON nested at most ``limit`` deep; :class:`_Bad` if not."""
    if not _json_depth_ok(data, limit):
        raise _Bad(f"its {what} is nested deeper than {limit} levels")
    try:
        return json.loads(data, parse_float=_finite_float, parse_constant=_no_constant)
    except (ValueError, RecursionError) as e:
        raise _Bad(f"its {what} is not JSON ({str(e)[:80]})") from None


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """A chunk's records: ``data`` decompressed, never past ``size`` + 1 bytes."""
    if compression == "":
        return data
    try:
        if compression == "zstd":
            import zstandard

            try:
                with zstandard.ZstdDecompressor().stream_reader(data) as r:
                    return r.read(size + 1)
            except zstandard.ZstdError as e:
                raise _Bad(f"its zstd data is corrupt ({e})") from None
        if compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]

            try:
                out: bytes = lz4.frame.LZ4FrameDecompressor().decompress(data, size + 1)
                return out
            except RuntimeError as e:
                raise _Bad(f"its lz4 data is corrupt ({e})") from None
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"reading {compression} MCAP chunks needs {e.name}: pip install 'elasticflow[mcap]'"
        ) from None
    raise _Bad(f"unknown compression {compression[:40]!r}")


@dataclass(frozen=True)
class _Meta:
    """A metadata record."""

    name: str
    entries: dict[str, str]


#: What the scanner yields: a message or a metadata record, and where it is in the file.
_Item = tuple[LogMessage | _Meta, str]


def _kind(obj: Any) -> str:
    """The JSON name of a decoded value's type."""
    if isinstance(obj, list):
        return "array"
    if isinstance(obj, str):
        return "string"
    if isinstance(obj, bool):
        return "boolean"
    return "null" if obj is None else "number"


class _Scanner:
    """Reads a log front to back, one record at a time, trusting no length in it.

    :meth:`items` yields every readable message and metadata record with where it is. Every
    surprise is noted in ``out`` (:class:`LogContents`); with ``strict`` the first one that is
    not a cut-off end (what a killed writer or a log still being written leaves) raises
    :class:`LogError` instead.
    """

    def __init__(
        self, path: Path, f: IO[bytes], size: int, wanted: set[str] | None, strict: bool
    ) -> None:
        self.path, self.f, self.size, self.wanted, self.strict = path, f, size, wanted, strict
        self.out = LogContents(size=size)
        self.problems = 0  # all noted, also those past MAX_DAMAGE_LINES
        self.record = 0
        self.in_summary = False
        self.schemas: dict[int, tuple[str, bytes]] = {}  # id -> (encoding, data)
        self.channels: dict[int, tuple[str, str]] = {}  # id -> (topic, message encoding)
        self.noted_channels: set[int] = set()
        st = os.fstat(f.fileno())
        self.stamp = (st.st_size, st.st_mtime_ns)

    def read_at(self, offset: int, n: int) -> bytes:
        """Up to ``n`` bytes at ``offset`` (fewer at the end of the file)."""
        try:
            self.f.seek(offset)
            return self.f.read(n)
        except OSError as e:
            raise LogError(f"log: cannot read {self.path}: {e.strerror or e}") from None

    def note(
        self, where: str, what: str, lost: int = 0, *, tail: bool = False, action: str = ""
    ) -> None:
        """Notes one surprise at ``where`` (``lost`` bytes of the file lost with it; ``action``:
        what the reader did about it, e.g. ``skipped``)."""
        line = f"{where}: {what}"
        if self.strict and not tail and not self.changed():
            raise LogError(f"log: {self.path}: {line}")
        self.problems += 1
        if len(self.out.damage) < MAX_DAMAGE_LINES:
            self.out.damage.append(f"{line} ({action})" if action else line)
        self.out.bytes_lost += lost

    def changed(self) -> bool:
        """Whether the file changed since it was opened: a log still being written, whose end
        may be read half overwritten (its damage is noted, not raised)."""
        try:
            st = os.fstat(self.f.fileno())
        except OSError:
            return False
        return (st.st_size, st.st_mtime_ns) != self.stamp

    def skipped(self, op: int) -> None:
        if op == _CHUNK:
            self.out.chunks_skipped += 1
        else:
            self.out.records_skipped += 1

    def items(self) -> Iterator[_Item]:
        """Every readable message and metadata record, in file order, with its place."""
        self.prefill_from_summary()
        pos = len(MAGIC)
        while pos < self.size:
            pos, items, done = self.top(pos)
            yield from items
            if done:
                return

    def top(self, pos: int) -> tuple[int, list[_Item], bool]:
        """The record at ``pos``: (where the next one starts, its items, whether it ended the
        file)."""
        self.record += 1
        where = f"byte {pos} (record {self.record})"
        head = self.read_at(pos, 9)
        if len(head) < 9:
            what = f"the file ends {len(head)} bytes into a record header (cut off)"
            self.note(where, what, self.size - pos, tail=True)
            return self.size, [], True
        op, n = head[0], int.from_bytes(head[1:], "little")
        name, left = _NAMES.get(op), self.size - pos - 9
        if name is None:
            return self.lost_framing(pos, where, f"unknown record opcode 0x{op:02x}", False)
        if n > left:
            what = f"a {name} record claims {n:,} bytes, {left:,} are left in the file"
            # a write cut off by a kill claims no more than a record can be: a huge claim is not
            return self.lost_framing(pos, where, what, n <= MAX_RECORD_BYTES)
        end = pos + 9 + n
        if self.in_summary and op != _FOOTER:
            return end, [], False  # the index and statistics: rebuilt, not read
        if n > MAX_RECORD_BYTES:
            self.skipped(op)
            what = f"a {name} record of {n:,} bytes, more than the limit of {MAX_RECORD_BYTES:,}"
            self.note(where, what, 9 + n, action="skipped")
            return end, [], False
        body = self.read_at(pos + 9, n)
        if len(body) < n:  # the file shrank while it was read
            self.note(where, f"the {name} record is cut off", self.size - pos, tail=True)
            return self.size, [], True
        try:
            items = self.record_items(op, body, where)
        except _Bad as e:
            self.skipped(op)
            kind = "damaged chunk" if op == _CHUNK else f"unreadable {name} record"
            self.note(where, f"{kind}: {e}", 9 + n, action="skipped")
            return end, [], False
        if op == _FOOTER:
            if self.read_at(end, len(MAGIC)) != MAGIC:
                self.note(where, "the footer is not followed by the closing magic", tail=True)
            return self.size, items, True
        return end, items, False

    def lost_framing(
        self, pos: int, where: str, what: str, cut: bool
    ) -> tuple[int, list[_Item], bool]:
        """After a record whose length cannot be trusted: resumes at the next intact chunk.
        ``cut``: the record may be the end of a file cut off (not damage when nothing follows)."""
        self.out.records_skipped += 1
        q = self.next_chunk(pos + 1)
        if q is None:
            self.note(where, f"{what}; nothing after it can be read", self.size - pos, tail=cut)
            return self.size, [], True
        self.note(where, f"{what}; reading resumes at the next intact chunk, byte {q}", q - pos)
        return q, [], False

    def next_chunk(self, start: int) -> int | None:
        """The offset of the first intact chunk (whole, CRC checked) at or after ``start``."""
        pos = start
        while pos < self.size:
            window = self.read_at(pos, _WINDOW)
            if not window:
                return None
            i = window.find(b"\x06")
            while i != -1:
                if self.intact_chunk(pos + i):
                    return pos + i
                i = window.find(b"\x06", i + 1)
            pos += len(window)
        return None

    def intact_chunk(self, q: int) -> bool:
        """Whether a whole chunk record with a CRC that matches starts at ``q``."""
        head = self.read_at(q, 9 + 8 + 8 + 8 + 4 + 4)
        if len(head) < 41:
            return False
        n, size = int.from_bytes(head[1:9], "little"), int.from_bytes(head[25:33], "little")
        crc, clen = int.from_bytes(head[33:37], "little"), int.from_bytes(head[37:41], "little")
        if n > min(self.size - q - 9, MAX_RECORD_BYTES) or size > MAX_RECORD_BYTES:
            return False
        if crc == 0 or clen > 8 or n < _CHUNK_FIXED + clen:
            return False
        tail = self.read_at(q + 41, clen + 8)
        if len(tail) < clen + 8 or tail[:clen] not in (b"", b"zstd", b"lz4"):
            return False
        if int.from_bytes(tail[clen:], "little") != n - _CHUNK_FIXED - clen:
            return False
        try:
            self.chunk_records(_Fields(self.read_at(q + 9, n)))
        except _Bad:
            return False
        return True

    def record_items(self, op: int, body: bytes, where: str) -> list[_Item]:
        """The items of one top-level record; :class:`_Bad` if it cannot be read."""
        f = _Fields(body)
        if op == _CHUNK:
            items: list[_Item] = []
            for at, inner_op, inner in self.chunk_records(f):
                item = self.inner(inner_op, _Fields(inner), f"{where}, byte {at} of the chunk")
                if item is not None:
                    items.append(item)
            return items
        if op == _FOOTER:
            summary_start = f.uint(8)
            f.uint(8), f.uint(4)
            self.out.complete = summary_start != 0  # 0: the provisional footer
        elif op == _DATA_END:
            self.in_summary = True
        elif op == _HEADER:
            f.text(), f.text()
        else:
            item = self.inner(op, f, where)
            return [] if item is None else [item]
        return []

    def chunk_records(self, f: _Fields) -> list[tuple[int, int, bytes]]:
        """A chunk's records as (offset in its records, opcode, body), decompressed and CRC
        checked; :class:`_Bad` if any of that fails."""
        f.uint(8), f.uint(8)  # message start and end times
        size, crc, compression = f.uint(8), f.uint(4), f.text()
        data = f.take(f.uint(8))
        if size > MAX_RECORD_BYTES:
            limit = f"the limit of {MAX_RECORD_BYTES:,}"
            raise _Bad(f"it claims {size:,} bytes uncompressed, more than {limit}")
        raw = _decompress(compression, data, size)
        if len(raw) != size:
            raise _Bad(f"its records are {len(raw):,} bytes, its header says {size:,}")
        if crc and zlib.crc32(raw) != crc:
            raise _Bad(f"its CRC does not match (stored {crc:#010x}, computed "
                       f"{zlib.crc32(raw):#010x})")  # fmt: skip
        out, at = [], 0
        while at < size:
            if size - at < 9:
                raise _Bad(f"a record header at byte {at} of its records is cut off")
            n = int.from_bytes(raw[at + 1 : at + 9], "little")
            if n > size - at - 9:
                left = size - at - 9
                raise _Bad(
                    f"a record at byte {at} of its records claims {n:,} bytes, {left:,} left"
                )
            out.append((at, raw[at], raw[at + 9 : at + 9 + n]))
            at += 9 + n
        return out

    def inner(self, op: int, f: _Fields, where: str) -> _Item | None:
        """A schema, channel, message or metadata record (others are indexes: skipped)."""
        if op == _SCHEMA:
            sid = f.uint(2)
            f.text()
            encoding = f.text()
            self.schemas[sid] = (encoding, f.take(f.uint(4)))
        elif op == _CHANNEL:
            cid, sid, topic, encoding = f.uint(2), f.uint(2), f.text(), f.text()
            f.strings()
            self.channels[cid] = (topic, encoding)
            self.schema_of(topic, sid, where)
        elif op == _MESSAGE:
            return self.message(f, where)
        elif op == _METADATA:
            name = f.text()
            return _Meta(name, f.strings()), where
        return None

    def schema_of(self, topic: str, sid: int, where: str) -> None:
        """Keeps the JSON schema ``sid`` as the schema of ``topic`` (read_log's ``schemas``)."""
        encoding, data = self.schemas.get(sid, ("", b""))
        if encoding != "jsonschema":
            return
        try:
            schema = _json(data, _MAX_SCHEMA_DEPTH, "schema")
        except _Bad as e:
            self.note(where, f"the schema of {topic[:80]!r}: {e}", action="skipped")
            return
        if isinstance(schema, dict):
            self.out.schemas[topic] = schema

    def message(self, f: _Fields, where: str) -> _Item | None:
        """A message record: its item, or None (noted and counted) if it cannot be kept."""
        cid, _, t_ns, _ = f.uint(2), f.uint(4), f.uint(8), f.uint(8)
        data = f.rest()
        channel = self.channels.get(cid)
        if channel is None:
            what = f"a message on channel {cid}, which no earlier record defines"
            self.drop(where, what, cid)
            return None
        topic, encoding = channel
        if self.wanted is not None and topic not in self.wanted:
            return None
        if encoding != "json":
            what = f"a message on {topic[:80]!r} encoded as {encoding[:20]!r}, not json"
            self.drop(where, what, cid)
            return None
        try:
            obj = _json(data, MAX_PAYLOAD_DEPTH, "payload")
        except _Bad as e:
            self.drop(where, f"a message on {topic[:80]!r}: {e}")
            return None
        if not isinstance(obj, dict):
            what = f"its payload is a JSON {_kind(obj)}, not an object"
            self.drop(where, f"a message on {topic[:80]!r}: {what}")
            return None
        return LogMessage(topic, t_ns, obj), where

    def drop(self, where: str, what: str, channel: int | None = None) -> None:
        """Counts a skipped message; notes it (once per channel when the channel is why)."""
        self.out.messages_skipped += 1
        if channel is None:
            self.note(where, what, action="skipped")
        elif channel not in self.noted_channels:
            self.note(where, what, action="skipped, and any later one on that channel")
        if channel is not None:
            self.noted_channels.add(channel)

    def prefill_from_summary(self) -> None:
        """The schemas and channels of a closed file's summary section, read first: a message
        then keeps its topic even when the chunk that defined its channel is damaged. A summary
        that cannot be read is ignored (the data section is read anyway)."""
        foot = self.size - len(MAGIC) - 29
        head = self.read_at(foot, 29 + len(MAGIC)) if foot > len(MAGIC) else b""
        if len(head) < 37 or head[0] != _FOOTER or head[29:] != MAGIC:
            return
        pos = int.from_bytes(head[9:17], "little")
        records: list[tuple[int, bytes]] = []
        while len(MAGIC) <= pos < foot:
            h = self.read_at(pos, 9)
            n = int.from_bytes(h[1:9], "little") if len(h) == 9 else foot
            if pos + 9 + n > foot or n > MAX_RECORD_BYTES:
                return
            if h[0] in (_SCHEMA, _CHANNEL):
                records.append((h[0], self.read_at(pos + 9, n)))
            pos += 9 + n
        strict, self.strict = self.strict, False
        problems, damage = self.problems, list(self.out.damage)
        try:
            for op, body in records:
                self.inner(op, _Fields(body), "summary")
        except _Bad:
            pass
        finally:  # only the data section's problems are reported
            self.strict, self.problems, self.out.damage = strict, problems, damage
            self.out.bytes_lost = 0


@contextlib.contextmanager
def _open_log(path: Path) -> Iterator[tuple[IO[bytes], int]]:
    """The log at ``path`` opened for reading, and its size, after its magic was checked; a
    path that is not a regular MCAP file is a :class:`LogError` (a FIFO is never opened)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise LogError(f"log: {path} is not a file (it does not exist)") from None
    except OSError as e:
        raise LogError(f"log: cannot read {path}: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise LogError(f"log: {path} is not a file (it is a directory)")
    if not stat.S_ISREG(st.st_mode):
        raise LogError(f"log: {path} is not a regular file (a device, FIFO or socket?)")
    try:
        f = open(path, "rb")  # closed below
    except OSError as e:
        raise LogError(f"log: cannot read {path}: {e.strerror or e}") from None
    with f:
        try:
            magic = f.read(len(MAGIC))
            size = os.fstat(f.fileno()).st_size
        except OSError as e:
            raise LogError(f"log: cannot read {path}: {e.strerror or e}") from None
        if magic != MAGIC:
            raise LogError(f"log: {path} is not an MCAP file (no MCAP magic at byte 0)")
        yield f, size


def read_log(
    path: str | Path,
    topics: Iterable[str] | None = None,
    *,
    damaged: Literal["raise", "skip"] = "raise",
) -> LogContents:
    """Reads an MCAP file written by :class:`McapLogger`, in file order (chunks decompressed,
    CRCs checked), in memory bounded by :data:`MAX_RECORD_BYTES` plus what it returns.

    A file whose writer was killed, or whose disk filled up, yields every message up to its
    last flush (``complete=False``); so does a log still being written, or one cut off at any
    byte (its cut-off end is listed in ``damage``). Any other damage (a chunk whose CRC does
    not match, a record that cannot be read, a message on an undefined channel, a payload that
    is not a JSON object) raises :class:`LogError` naming the byte offset and the record, or,
    with ``damaged="skip"``, is skipped, listed and counted (see :class:`LogContents`). A
    path that is not an MCAP file is a :class:`LogError` either way.
    """
    if damaged not in ("raise", "skip"):
        raise ValueError(f"damaged: expected 'raise' or 'skip', got {damaged!r}")
    p = Path(path)
    with _open_log(p) as (f, size):
        scan = _Scanner(p, f, size, None if topics is None else set(topics), damaged == "raise")
        for item, _ in scan.items():
            if isinstance(item, LogMessage):
                scan.out.messages.append(item)
            else:
                scan.out.metadata[item.name] = dict(item.entries)
    return scan.out


@dataclass
class RecoveryReport:
    """What :func:`recover_log` kept: ``messages`` on ``topics`` topics and ``metadata``
    records; what it lost is in ``contents`` (its counters and ``damage``; its message list
    is empty, the messages went to the output), ``problems`` in all."""

    messages: int
    topics: int
    metadata: int
    problems: int
    contents: LogContents


def _shipped_folders() -> list[Path]:
    """The shipped model folder and the folders its links point into (in a checkout, the
    repository's ``models/``): never an output."""
    from elasticflow.shipped import MODELS_DIR

    folders = {MODELS_DIR}
    try:
        for p in MODELS_DIR.rglob("*"):
            if p.is_symlink():
                folders.add(Path(os.path.realpath(p)).parent)
    except OSError:
        pass
    return sorted(folders)


def _write_error(e: ValueError, tmp: Path, dst: Path) -> OutputError:
    """The writer's error about the temporary ``tmp`` as one line about the output ``dst``."""
    text = str(e).removeprefix("path: ").split("; it keeps")[0]
    return OutputError(f"out: {text.replace(str(tmp), str(dst))}")


def _copy(scan: _Scanner, log: McapLogger, tmp: Path, dst: Path) -> tuple[int, int, int]:
    """Writes every item ``scan`` reads to ``log``; returns (messages, topics, metadata). An
    item the writer refuses (an integer past 64 bits, an empty name) is skipped and noted; a
    write that fails (a full disk) is an :class:`OutputError` about ``dst``."""
    messages, metadata, topics = 0, 0, set()
    for item, where in scan.items():
        try:
            if isinstance(item, LogMessage):
                log.log(item.topic, item.log_time_ns, item.data)
                messages += 1
                topics.add(item.topic)
            else:
                log.add_metadata(item.name, item.entries)
                metadata += 1
        except (ValueError, TypeError) as e:
            try:
                log.flush()  # fails only if the writer failed, not for a refused item
            except ValueError as err:
                raise _write_error(err, tmp, dst) from None
            kind = "message" if isinstance(item, LogMessage) else "metadata record"
            if isinstance(item, LogMessage):
                scan.out.messages_skipped += 1
            else:
                scan.out.records_skipped += 1
            scan.note(where, f"a {kind} the writer refuses: {str(e)[:200]}", action="skipped")
    try:
        log.close()
    except ValueError as err:
        raise _write_error(err, tmp, dst) from None
    return messages, len(topics), metadata


def _nothing(src: Path, scan: _Scanner) -> NothingRecoverable:
    if scan.out.damage:
        more = scan.problems - 1
        reason = scan.out.damage[0] + (f" (and {more} more problems)" if more else "")
    elif scan.size == len(MAGIC):
        reason = "it ends right after the MCAP magic"
    else:
        reason = "it holds no messages"
    return NothingRecoverable(f"log: nothing recoverable in {src}: {reason}; nothing was written")


def recover_log(
    src: str | Path, dst: str | Path, compression: str | None = "zstd"
) -> RecoveryReport:
    """Rewrites the log ``src`` (typically one whose writer was killed, or whose disk filled
    up) as a complete MCAP file ``dst`` with its summary and index: the same messages, log
    times, topics, schemas and metadata, less what is damaged (skipped, counted and listed in
    the report). ``dst`` must be a new path, not ``src`` and not in the shipped model folder.

    Raises :class:`NothingRecoverable` (nothing written) when no message can be kept,
    :class:`LogError` for a ``src`` that is not an MCAP file, and
    :class:`~elasticflow.outputs.OutputError` when ``dst`` cannot be written (a full disk).
    ``dst`` is written through a temporary next to it and renamed into place: it is complete
    or absent, whatever happens.
    """
    src, dst = Path(src), Path(dst)
    if dst.exists() or dst.is_symlink():
        raise InputError(f"out: {dst} exists; recover-log writes a new file only")
    check_output("out", dst, inputs=[src, *_shipped_folders()])
    with _open_log(src) as (f, size):
        scan = _Scanner(src, f, size, None, strict=False)
        with writing("out", dst):
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = temp_path(dst)
        try:
            # keep all; the temporary is ours and empty (temp_path made it)
            log = McapLogger(tmp, compression=compression, when_full="block", overwrite=True)
        except ValueError as e:
            tmp.unlink(missing_ok=True)
            raise _write_error(e, tmp, dst) from None
        try:
            messages, topics, metadata = _copy(scan, log, tmp, dst)
            if messages == 0:
                raise _nothing(src, scan)
            with writing("out", dst):
                os.chmod(tmp, 0o666 & ~_umask())
                os.replace(tmp, dst)
        except BaseException:
            with contextlib.suppress(ValueError):  # a failed writer: already being reported
                log.close()
            tmp.unlink(missing_ok=True)
            raise
    return RecoveryReport(messages, topics, metadata, scan.problems, scan.out)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Problems recover-log prints one line each (the rest are counted).
_SHOWN = 20


def main(argv: list[str] | None = None) -> int:
    """``elasticflow recover-log LOG OUT``; returns the exit code: 0 recovered (perhaps with
    losses, each printed), 1 nothing recoverable, 2 a bad argument or an unwritable output."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="elasticflow recover-log",
        description="Rewrite an MCAP log whose writer was killed (no summary section), or a "
        "damaged one, as a complete file with its index. Damaged chunks and records are "
        "skipped and reported. The input is only read.",
    )
    ap.add_argument("log", help="the log to recover")
    ap.add_argument("out", help="the new, complete MCAP file")
    args = ap.parse_args(argv)
    try:
        report = recover_log(args.log, args.out)
    except NothingRecoverable as e:
        print(f"elasticflow recover-log: {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError, ImportError) as e:
        print(f"elasticflow recover-log: {e}", file=sys.stderr)
        return 2
    c = report.contents
    for line in c.damage[:_SHOWN]:
        print(f"elasticflow recover-log: {args.log}: {line}", file=sys.stderr)
    if report.problems > _SHOWN:
        print(f"elasticflow recover-log: ... and {report.problems - _SHOWN:,} more problems",
              file=sys.stderr)  # fmt: skip
    print(
        f"wrote {args.out}: {_count(report.messages, 'message')} on "
        f"{_count(report.topics, 'topic')}, {_count(report.metadata, 'metadata record')}, "
        f"with summary; lost: {c.losses()}"
    )
    return 0
