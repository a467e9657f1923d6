"""MCAP logging: read back by the official ``mcap`` reader, and durable across SIGKILL."""

import json
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from elasticflow import McapLogger
from elasticflow.cli import main as cli_main
from elasticflow.deploy.logger import LogError, read_log
from elasticflow.deploy.run_log import Histogram


def official_messages(path: Path) -> list[tuple[str, int, dict]]:
    """Every message, through the official reader's indexed (seeking) path."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # closed files have a summary
        return [
            (ch.topic, m.log_time, json.loads(m.data))
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]


def streamed_messages(path: Path) -> list[dict]:
    """Messages of a possibly truncated file, streamed with the official reader."""
    out = []
    with open(path, "rb") as f:
        try:
            for _, _, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append(json.loads(m.data))
        except Exception:  # the reader stops at the truncated tail
            pass
    return out


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_every_message_reads_back(tmp_path: Path, compression: str | None) -> None:
    path = tmp_path / "run.mcap"
    with McapLogger(path, compression=compression) as log:
        for i in range(300):
            log.log("/action", 1_000_000 * i, {"action": np.full(4, i, np.float32), "i": i})
            if i % 50 == 0:
                log.log("/event", 1_000_000 * i, {"what": "replan", "ok": True, "none": None})
        log.log("/obs", 5, np.arange(6, dtype=np.float64).reshape(2, 3))
        log.add_metadata("model", {"name": "tiny", "K": "16"})
    assert log.closed
    msgs = official_messages(path)
    assert len(msgs) == 300 + 6 + 1
    actions = [m for m in msgs if m[0] == "/action"]
    assert [m[2]["i"] for m in actions] == list(range(300))
    assert actions[42][1] == 42_000_000 and actions[42][2]["action"] == [42.0] * 4
    obs = next(m for m in msgs if m[0] == "/obs")
    assert obs[2] == {"shape": [2, 3], "data": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
        assert encodings == {"/action": "json", "/event": "json", "/obs": "json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta == {"model": {"name": "tiny", "K": "16"}}


def test_schemas_describe_the_messages(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with McapLogger(path) as log:
        log.log("/a", 0, {"x": np.zeros(3), "label": "go", "n": np.int64(3), "f": np.float32(0.5)})
    contents = read_log(path)
    assert contents.complete
    schema = contents.schemas["/a"]
    assert schema["type"] == "object"
    assert schema["properties"]["x"] == {"type": "array", "items": {"type": "number"}}
    assert schema["properties"]["label"] == {"type": "string"}
    assert contents.messages[0].data == {"x": [0.0, 0.0, 0.0], "label": "go", "n": 3, "f": 0.5}


def test_bad_calls_are_rejected_and_nothing_logged_is_lost(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    log = McapLogger(path)
    log.log("/a", 1, {"v": 1})
    with pytest.raises(ValueError, match=r'^payload\["v"\]: non-finite'):
        log.log("/a", 2, {"v": float("nan")})
    with pytest.raises(ValueError, match=r"^payload\[1\]: non-finite"):
        log.log("/b", 2, np.array([0.0, np.inf]))
    with pytest.raises(TypeError, match=r"^payload: dict keys must be str"):
        log.log("/a", 2, {1: 2})
    with pytest.raises(TypeError, match=r'^payload\["o"\]: cannot log a value of type object'):
        log.log("/a", 2, {"o": object()})
    with pytest.raises(TypeError, match=r"^payload: expected a dict or a numpy array"):
        log.log("/a", 2, [1, 2])
    with pytest.raises(ValueError, match=r"^t_ns:"):
        log.log("/a", -5, {"v": 2})
    with pytest.raises(ValueError, match=r"^topic:"):
        log.log("", 2, {"v": 2})
    log.log("/a", 3, {"v": 3})
    log.close()
    log.close()  # idempotent
    with pytest.raises(ValueError, match="is closed: cannot log"):
        log.log("/a", 4, {"v": 4})
    with pytest.raises(ValueError, match="is closed: cannot flush"):
        log.flush()
    assert [m[2]["v"] for m in official_messages(path)] == [1, 3]


def test_bad_construction(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^compression:"):
        McapLogger(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(ValueError, match=r"^path:"):
        McapLogger(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(ValueError, match=r"^path:"):
        McapLogger(tmp_path)  # a directory
    with pytest.raises(ValueError, match=r"^flush_every_s:"):
        McapLogger(tmp_path / "y.mcap", flush_every_s=0.0)


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from elasticflow import McapLogger
    log = McapLogger(sys.argv[1], flush_every_s=float(sys.argv[2]))
    for i in range(300):
        log.log("/tick", 1000 + i, {"i": i})
    if sys.argv[3] == "explicit":
        log.flush()
    else:
        time.sleep(4 * float(sys.argv[2]))  # let the periodic flush happen
    print("READY", flush=True)
    i = 300
    while True:  # keep logging until killed
        log.log("/tick", 1000 + i, {"i": i})
        i += 1
        time.sleep(0.0005)
    """
)


@pytest.mark.realtime
@pytest.mark.parametrize(("flush_every", "mode"), [(60.0, "explicit"), (0.05, "periodic")])
def test_sigkill_keeps_everything_up_to_the_last_flush(
    tmp_path: Path, flush_every: float, mode: str
) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(path), str(flush_every), mode],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "READY"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    got = [m["i"] for m in streamed_messages(path)]
    assert got[:300] == list(range(300)), "a message logged before the last flush was lost"
    assert got == list(range(len(got)))  # in order, no holes
    # The killed file is valid MCAP: the official reader, streaming or seeking, in file order
    # or log-time order, reads every message without an error.
    for make in (NonSeekingReader, make_reader):
        for order in (False, True):
            with open(path, "rb") as f:
                msgs = list(make(f).iter_messages(log_time_order=order))
            assert [json.loads(m.data)["i"] for _, _, m in msgs] == got, (make, order)
    contents = read_log(path)
    assert not contents.complete
    assert [m.data["i"] for m in contents.messages] == got
    # recover-log writes a complete copy with its summary; the killed file is left as it was.
    before = path.read_bytes()
    fixed = tmp_path / "fixed.mcap"
    assert cli_main(["recover-log", str(path), str(fixed)]) == 0
    assert path.read_bytes() == before
    assert [m[2]["i"] for m in official_messages(fixed)] == got
    assert read_log(fixed).complete


def test_recover_log_refuses_bad_paths(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src = tmp_path / "a.mcap"
    with McapLogger(src) as log:
        log.log("/a", 1, {"v": 1})
    before = src.read_bytes()
    other = tmp_path / "b.mcap"
    other.write_bytes(b"keep")
    not_mcap = tmp_path / "c.txt"
    not_mcap.write_text("hello")
    for args, needle in [
        ([str(src), str(src)], "exists"),
        ([str(src), str(other)], "exists"),
        ([str(not_mcap), str(tmp_path / "d.mcap")], "not an MCAP file"),
        ([str(tmp_path / "missing.mcap"), str(tmp_path / "e.mcap")], "not a file"),
        ([str(src), str(tmp_path)], "exists"),
    ]:
        assert cli_main(["recover-log", *args]) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
    assert src.read_bytes() == before and other.read_bytes() == b"keep"
    assert not (tmp_path / "d.mcap").exists()


def test_threads_log_while_another_flushes(tmp_path: Path) -> None:
    """flush() waits with the GIL released and must not block loggers in other threads."""
    import threading

    path = tmp_path / "mt.mcap"
    log = McapLogger(path)
    stop = threading.Event()

    def flusher() -> None:
        while not stop.is_set():
            log.flush()

    threads = [threading.Thread(target=flusher) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        for i in range(3000):
            log.log("/a", i, {"i": i})
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    assert not any(t.is_alive() for t in threads)
    log.close()
    assert log.stats()["written"] == 3000
    assert [m[2]["i"] for m in official_messages(path)] == list(range(3000))


# --- damaged logs: recover-log and read_log never trace back, and say where the damage is ---

RECOVER_TMP = re.compile(r"^\.out\.mcap\..*\.tmp$")


def _small_log(path: Path, compression: str | None) -> list[tuple[str, int, dict]]:
    """A real log of 3 flushed chunks and metadata; returns its messages (topic, t, data)."""
    sent = []
    with McapLogger(path, compression=compression) as log:
        log.add_metadata("run", {"k": "v"})
        for i in range(45):
            topic = "/e" if i % 9 == 0 else "/a"
            data = {"i": i, "x": [i / 3, -1.0], "ok": i % 2 == 0}
            log.log(topic, 1000 + i, data)
            sent.append((topic, 1000 + i, data))
            if i % 15 == 14:
                log.flush()
    return sent


def _records(data: bytes) -> list[tuple[int, int]]:
    """(offset, opcode) of every record of a valid MCAP file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        out.append((pos, data[pos]))
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    return out


def _check_recovery(code: int, err: str, out: Path, sent: list, where: str) -> None:
    """The rule for one damaged log: exit 0 with a complete output that holds only messages
    that were logged, in order (nothing garbled kept), every problem one line naming its byte
    and record; or exit 1, one line, nothing written."""
    lines = err.splitlines()
    assert all(line.startswith("elasticflow recover-log: ") for line in lines), (where, err)
    if code == 1:
        assert len(lines) == 1 and "nothing recoverable" in err, (where, err)
        assert not out.exists(), where
        return
    assert code == 0, (where, code, err)
    problems = [line for line in lines if "nothing" not in line]
    assert all(re.search(r": byte \d+ \(record \d+", line) for line in problems), (where, err)
    got = read_log(out)
    assert got.complete and got.damage == [], where
    kept = [(m.topic, m.log_time_ns, m.data) for m in got.messages]
    it = iter(sent)
    assert all(m in it for m in kept), (where, "a message was kept that was never logged")
    out.unlink()


@pytest.mark.parametrize("compression", ["zstd", None])
def test_damaged_log_sweep(tmp_path: Path, capsys, run_cli, compression: str | None) -> None:
    """A real small log, a byte flipped at many offsets (every record header among them) and
    cut at many offsets: no traceback, a recovery report or 'nothing recoverable' (exit 1),
    read_log agreeing with it, and no temporary left."""
    src, bad, out = tmp_path / "src.mcap", tmp_path / "bad.mcap", tmp_path / "out.mcap"
    sent = _small_log(src, compression)
    data = src.read_bytes()
    heads = [p + d for p, _ in _records(data) for d in (0, 1, 4)]  # opcodes and lengths
    step = max(1, len(data) // 90)
    cases = [("flip", o) for o in sorted({*range(0, len(data), step), *heads} - {*range(8)})]
    cases += [("cut", o) for o in range(8, len(data), max(1, len(data) // 50))]
    codes = {0: 0, 1: 0}
    for kind, o in cases:
        b = bytearray(data)
        if kind == "flip":
            b[o] ^= 0x5A
        else:
            del b[o:]
        bad.write_bytes(bytes(b))
        code, err = run_cli(["recover-log", str(bad), str(out)], capsys)
        codes[code] = codes.get(code, 0) + 1
        _check_recovery(code, err, out, sent, f"{kind} at byte {o}")
        skipped = read_log(bad, damaged="skip")
        assert (code == 1) == (skipped.messages == []), (kind, o)
        try:
            strict = read_log(bad)
        except LogError as e:
            assert "\n" not in str(e) and re.search(r"byte \d+ \(record \d+\)", str(e)), str(e)
        else:
            assert [m.data for m in strict.messages] == [m.data for m in skipped.messages]
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == ["bad.mcap", "src.mcap"], (kind, o, left)
    assert codes[0] > len(cases) // 2 and codes[1] > 0, codes
    assert len(cases) > 120


def _rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def _s(text: str) -> bytes:
    return struct.pack("<I", len(text.encode())) + text.encode()


MAGIC = b"\x89MCAP0\r\n"
HEADER = _rec(1, _s("") + _s("test"))
SCHEMA = _rec(3, struct.pack("<H", 1) + _s("/a") + _s("jsonschema") + struct.pack("<I", 2) + b"{}")
CHANNEL = _rec(4, struct.pack("<HH", 1, 1) + _s("/a") + _s("json") + struct.pack("<I", 0))
END = _rec(0x0F, bytes(4)) + _rec(2, bytes(20)) + MAGIC


def _msg(payload: bytes, channel: int = 1) -> bytes:
    return _rec(5, struct.pack("<HIQQ", channel, 0, 7, 7) + payload)


OK = _msg(b'{"v": 1}')
DAMAGED_LOGS = {
    # name: (file bytes, exit code, text on stderr)
    "undefined channel": (MAGIC + HEADER + _msg(b'{"v": 1}') + END, 1,
                          "message on channel 1, which no earlier record defines"),
    "undefined channel, one good": (MAGIC + HEADER + SCHEMA + CHANNEL + _msg(b"{}", 9) + OK + END,
                                    0, "byte 97 (record 4): a message on channel 9"),
    "array payload": (MAGIC + HEADER + SCHEMA + CHANNEL + _msg(b"[1, 2]") + END, 1,
                      "its payload is a JSON array, not an object"),
    "number payload": (MAGIC + HEADER + SCHEMA + CHANNEL + _msg(b"3") + END, 1,
                       "its payload is a JSON number, not an object"),
    "array 100,000 deep": (MAGIC + HEADER + SCHEMA + CHANNEL
                           + _msg(b"[" * 100_000 + b"]" * 100_000) + OK + END, 0,
                           "its payload is nested deeper than 65 levels"),
    "object 100,000 deep": (MAGIC + HEADER + SCHEMA + CHANNEL
                            + _msg(b'{"a":' * 100_000 + b"1" + b"}" * 100_000) + END, 1,
                            "its payload is nested deeper than 65 levels"),
    "NaN and 1e999": (MAGIC + HEADER + SCHEMA + CHANNEL + _msg(b'{"a": NaN}')
                      + _msg(b'{"a": 1e999}') + OK + END, 0, "its payload is not JSON"),
    "integer past 64 bits": (MAGIC + HEADER + SCHEMA + CHANNEL + _msg(b'{"a": 1' + b"0" * 30
                             + b"}") + OK + END, 0, "integer does not fit in 64 bits"),
    "only the magic": (MAGIC, 1, "it ends right after the MCAP magic"),
    "magic, random bytes": (MAGIC + bytes([0xC5]) + np.random.default_rng(0).bytes(4000), 1,
                            "byte 8 (record 1): unknown record opcode 0xc5"),
    "huge length": (MAGIC + bytes([1]) + struct.pack("<Q", 2**63) + b"x" * 100, 1,
                    "claims 9,223,372,036,854,775,808 bytes, 100 are left in the file"),
    "empty log": (MAGIC + HEADER + END, 1, "it holds no messages"),
    "not MCAP": (b"hello world", 2, "is not an MCAP file (no MCAP magic at byte 0)"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(DAMAGED_LOGS))
def test_damaged_logs(tmp_path: Path, capsys, run_cli, name: str) -> None:
    content, want_code, text = DAMAGED_LOGS[name]
    bad, out = tmp_path / "bad.mcap", tmp_path / "out.mcap"
    bad.write_bytes(content)
    code, err = run_cli(["recover-log", str(bad), str(out)], capsys)
    assert code == want_code and text in err, (code, err)
    assert out.exists() == (code == 0)
    if code == 0:
        assert [m.data for m in read_log(out).messages] == [{"v": 1}]
    else:
        assert len(err.splitlines()) == 1, err
    # read_log: the same place in one line (a claimed length is never allocated); what it
    # reads without complaint is valid MCAP (an integer past 64 bits is JSON, only the writer
    # refuses it)
    if name in ("only the magic", "empty log", "integer past 64 bits"):
        assert len(read_log(bad).messages) == (name == "integer past 64 bits") * 2
    elif code != 2:
        with pytest.raises(LogError) as e:
            read_log(bad)
        assert text in str(e.value) and "\n" not in str(e.value), str(e.value)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["bad.mcap", *(["out.mcap"] * (code == 0))]


def test_a_damaged_chunk_is_skipped_and_counted(tmp_path: Path, capsys) -> None:
    src, out = tmp_path / "src.mcap", tmp_path / "out.mcap"
    sent = _small_log(src, "zstd")
    data = bytearray(src.read_bytes())
    first_chunk = next(p for p, op in _records(data) if op == 0x06)
    data[first_chunk + 80] ^= 0xFF  # inside its compressed records
    src.write_bytes(bytes(data))
    assert cli_main(["recover-log", str(src), str(out)]) == 0
    cap = capsys.readouterr()
    assert f"byte {first_chunk} (record 3): damaged chunk" in cap.err
    assert "lost: 1 damaged chunk" in cap.out and "bytes" in cap.out
    kept = [(m.topic, m.log_time_ns, m.data) for m in read_log(out).messages]
    assert kept == sent[15:]  # the first flush's chunk is gone, the other two are whole
    with pytest.raises(LogError, match=rf"byte {first_chunk} \(record 3\): damaged chunk"):
        read_log(src)
    assert read_log(src, damaged="skip").chunks_skipped == 1


def test_a_corrupt_length_resumes_at_the_next_intact_chunk(tmp_path: Path, capsys) -> None:
    src, out = tmp_path / "src.mcap", tmp_path / "out.mcap"
    sent = _small_log(src, None)
    data = bytearray(src.read_bytes())
    first_chunk = next(p for p, op in _records(data) if op == 0x06)
    data[first_chunk + 1 : first_chunk + 9] = struct.pack("<Q", 2**62)
    src.write_bytes(bytes(data))
    assert cli_main(["recover-log", str(src), str(out)]) == 0
    assert "reading resumes at the next intact chunk" in capsys.readouterr().err
    assert [(m.topic, m.log_time_ns, m.data) for m in read_log(out).messages] == sent[15:]


def test_recover_log_leaves_a_users_file_named_like_a_temporary(tmp_path: Path) -> None:
    src, out = tmp_path / "src.mcap", tmp_path / "out.mcap"
    sent = _small_log(src, "zstd")
    users = [tmp_path / ".out.mcap.partial", tmp_path / ".out.mcap.tmp"]
    for u in users:
        u.write_bytes(b"the user's own")
    assert cli_main(["recover-log", str(src), str(out)]) == 0
    assert all(u.read_bytes() == b"the user's own" for u in users)
    assert len(read_log(out).messages) == len(sent)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [".out.mcap.partial", ".out.mcap.tmp", "out.mcap", "src.mcap"]


def test_recover_log_never_writes_into_the_shipped_models(tmp_path: Path, capsys) -> None:
    from elasticflow.shipped import DEFAULT_CHECKPOINT, MODELS_DIR

    src = tmp_path / "src.mcap"
    _small_log(src, None)
    targets = [MODELS_DIR / "x.mcap", DEFAULT_CHECKPOINT / "x.mcap"]
    real = Path(os.path.realpath(DEFAULT_CHECKPOINT / "config.json")).parent
    targets.append(real / "x.mcap")  # in a checkout: the repository's models/ folder
    for out in targets:
        try:
            assert cli_main(["recover-log", str(src), str(out)]) == 2
            assert "is inside this command's input" in capsys.readouterr().err
            assert not out.exists()
        finally:
            out.unlink(missing_ok=True)


# --- a full disk ---


def test_a_log_written_until_the_disk_filled_is_recoverable(
    full_disk: Path, tmp_path: Path, capsys, run_cli
) -> None:
    path = full_disk / "run.mcap"
    log = McapLogger(path, flush_every_s=60.0)
    rng = np.random.default_rng(0)
    flushed, error = 0, None
    for i in range(100_000):
        try:
            log.log("/a", i, {"i": i, "noise": rng.random(64)})
            if i % 20 == 19:
                log.flush()
                flushed = i + 1
        except ValueError as e:
            error = str(e)
            break
    assert error is not None and flushed > 100, (error, flushed)
    assert f"cannot write MCAP file {path}: no space left on device" in error
    assert "\n" not in error
    with pytest.raises(ValueError) as closed:
        log.close()  # no panic, no abort: the same one line
    assert str(closed.value) == error
    # The file is valid MCAP: every reader reads every flushed message, with no error.
    got = read_log(path)
    assert not got.complete and got.damage == []
    assert [m.data["i"] for m in got.messages][:flushed] == list(range(flushed))
    with open(path, "rb") as f:  # the official reader too, raising on any error
        official = [json.loads(m.data)["i"] for _, _, m in NonSeekingReader(f).iter_messages()]
    assert official == [m.data["i"] for m in got.messages]
    out = tmp_path / "fixed.mcap"
    code, err = run_cli(["recover-log", str(path), str(out)], capsys)
    assert code == 0 and err == "", err
    assert [m[2]["i"] for m in official_messages(out)] == [m.data["i"] for m in got.messages]


def test_recover_log_onto_a_full_disk(
    full_disk: Path, tmp_path: Path, capsys, run_cli, fill_disk
) -> None:
    src = tmp_path / "src.mcap"
    with McapLogger(src, compression=None) as log:
        for i in range(3000):
            log.log("/a", i, {"i": i, "pad": "p" * 50})
    fill_disk(full_disk)
    out = full_disk / "out.mcap"
    code, err = run_cli(["recover-log", str(src), str(out)], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"out: cannot write MCAP file {out}: no space left on device" in err
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler"]


def sequences(path: Path) -> list[tuple[int, int]]:
    """(log time, MCAP sequence number) of every message, through the official reader."""
    with open(path, "rb") as f:
        return [(m.log_time, m.sequence) for _, _, m in make_reader(f).iter_messages()]


def test_a_full_queue_drops_and_counts_and_block_keeps_everything(tmp_path: Path) -> None:
    # A queue of one message, filled far faster than the writer (which looks every 2 ms)
    # empties it: "drop" returns at once, counts what it dropped, and each dropped message
    # leaves its gap in the topic's sequence numbers; "block" waits and keeps everything.
    n = 3000
    with McapLogger(tmp_path / "drop.mcap", queue_messages=1) as log:
        for i in range(n):
            log.log("/a", i, {"i": i})
    s = log.stats()
    assert s["dropped"] > 0 and s["logged"] + s["dropped"] == n
    got = sequences(tmp_path / "drop.mcap")
    assert len(got) == s["logged"] == s["written"]
    assert all(t == seq for t, seq in got)
    with McapLogger(tmp_path / "block.mcap", when_full="block", queue_messages=1) as log:
        for i in range(n):
            log.log("/a", i, {"i": i})
    assert log.stats()["dropped"] == 0
    assert sequences(tmp_path / "block.mcap") == [(i, i) for i in range(n)]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"when_full": "wait"}, 'when_full: unknown policy "wait"; expected "drop" or "block"'),
        ({"queue_messages": 0}, "queue_messages: expected an int from 1 to 16777216, got 0"),
        ({"queue_messages": 2.5}, "queue_messages: expected an int from 1 to 16777216, got 2.5"),
        ({"queue_messages": 1 << 30}, "queue_messages: expected an int from 1 to 16777216"),
        ({"writer_nice": 20}, "writer_nice: must be from 0 to 19"),
        ({"writer_nice": -5}, "writer_nice: must be from 0 to 19"),
    ],
)
def test_bad_queue_options_are_one_line_errors(tmp_path: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        McapLogger(tmp_path / "x.mcap", **kwargs)
    assert not (tmp_path / "x.mcap").exists()


def _writer_nice() -> int | None:
    """Niceness of this process's MCAP writer thread (from /proc), None if there is none."""
    for stat in Path("/proc/self/task").glob("*/stat"):
        text = stat.read_text()
        if "(elasticflow-mca)" in text:  # the name cut to 15 bytes
            return int(text.rsplit(")", 1)[1].split()[16])  # field 19: nice
    return None


@pytest.mark.parametrize(("message_indexes", "writer_nice"), [(False, 0), (True, 7)])
def test_message_indexes_are_optional_and_the_writer_can_be_niced(
    tmp_path: Path, message_indexes: bool, writer_nice: int
) -> None:
    # Without message indexes the file is ~30 % smaller at a chunk per 100 ms flush and the
    # writer keeps ~150 bytes less per chunk until close; every reader still reads it whole.
    path = tmp_path / "run.mcap"
    base = os.getpriority(os.PRIO_PROCESS, 0)
    with McapLogger(path, message_indexes=message_indexes, writer_nice=writer_nice) as log:
        for i in range(40):
            log.log("/a", i, {"i": i})
            if i % 10 == 9:
                log.flush()  # one chunk per flush
        assert _writer_nice() == min(19, base + writer_nice)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 4
    assert all(bool(c.message_index_offsets) == message_indexes for c in summary.chunk_indexes)
    assert [m[2]["i"] for m in official_messages(path)] == list(range(40))
    assert streamed_messages(path) == [{"i": i} for i in range(40)]
    assert [m.data["i"] for m in read_log(path).topic("/a")] == list(range(40))


def test_duration_summaries_show_the_tail_beside_p99() -> None:
    # 20,000 ticks of 2 us and 10 of 5 ms (the stalls a log call must never cause): p99 does
    # not see them, p99.99 and max do.
    h = Histogram()
    for _ in range(20_000):
        h.add(2e-6)
    for _ in range(10):
        h.add(5e-3)
    s = h.summary(1e6)
    assert list(s) == ["p50", "p99", "p99.99", "max"]
    assert s["p99"] == pytest.approx(2.0, rel=0.02)
    assert s["p99.99"] == pytest.approx(5000.0, rel=0.02)
    assert s["max"] == pytest.approx(5000.0)
    assert all(v != v for v in Histogram().summary().values())  # NaN when empty
