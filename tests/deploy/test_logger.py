"""MCAP logging: read back by the official ``mcap`` reader, and durable across SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from elasticflow import McapLogger
from elasticflow.cli import main as cli_main
from elasticflow.deploy.logger import read_log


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
