"""The ring-buffer action scheduler (docs/design.md section 6)."""

import threading
import time

import numpy as np
import pytest

from elasticflow import ActionScheduler

HZ = 10.0


def test_pops_in_order_then_holds_the_last_action() -> None:
    s = ActionScheduler(2, 16, HZ)
    assert s.submit(np.array([[1, 1], [2, 2], [3, 3]], np.float32), 0.0) == 3
    got = [s.pop(i / HZ)[0] for i in range(5)]
    assert got == [1, 2, 3, 3, 3]
    st = s.stats()
    assert (st["executed"], st["underruns"], s.underruns) == (3, 2, 2)


def test_late_chunk_drops_past_steps_and_blends_the_overlap() -> None:
    s = ActionScheduler(1, 32, HZ, blend_steps=3)
    s.submit(np.zeros((10, 1)), 0.0)
    for i in range(3):
        s.pop(i / HZ)  # steps 0, 1, 2 executed
    # A chunk computed from an observation at t = 0.1 s arrives now: its first 2 rows are past.
    accepted = s.submit(np.ones((8, 1)), 0.1)
    assert accepted == 6 and s.dropped == 2
    assert s.overwritten == 7  # old steps 3..9 replaced
    vals = [float(s.pop(i / HZ)[0]) for i in range(3, 9)]
    assert vals == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0])


def test_pop_into_does_not_allocate_and_reports_freshness() -> None:
    s = ActionScheduler(3, 8, HZ)
    s.submit(np.full((1, 3), 7.0), 0.0)
    out = np.zeros(3, np.float32)
    assert s.pop_into(0.0, out) is True
    assert out.tolist() == [7.0, 7.0, 7.0]
    assert s.pop_into(0.1, out) is False  # underrun: held
    assert out.tolist() == [7.0, 7.0, 7.0]
    with pytest.raises(TypeError):
        s.pop_into(0.2, np.zeros(3, np.float64))
    with pytest.raises(ValueError, match=r"^out:"):
        s.pop_into(0.2, np.zeros(4, np.float32))


def test_hold_action_buffer_state_and_reset() -> None:
    s = ActionScheduler(2, 8, HZ)
    s.set_hold_action([0.5, -0.5])
    assert s.pop(0.0).tolist() == [0.5, -0.5]
    s.submit(np.ones((4, 2)), 0.1)
    assert s.pending == 4 and s.buffered_until_s == pytest.approx(0.4)
    assert s.last_action.tolist() == [0.5, -0.5]
    s.clear()
    assert s.pending == 0 and s.buffered_until_s is None
    s.reset()
    assert all(v == 0 for v in s.stats().values())
    assert (s.dim, s.capacity, s.control_hz, s.blend_steps) == (2, 8, HZ, 0)


@pytest.mark.realtime
def test_one_thread_submits_while_another_pops() -> None:
    hz = 500.0
    s = ActionScheduler(4, 256, hz, blend_steps=4)
    stop = threading.Event()
    t0 = time.monotonic()

    def producer() -> None:
        i = 0
        while not stop.is_set():
            t = time.monotonic() - t0
            s.submit(np.full((100, 4), float(i), np.float32), t)
            i += 1
            time.sleep(0.01)

    th = threading.Thread(target=producer)
    th.start()
    out = np.zeros(4, np.float32)
    try:
        while time.monotonic() - t0 < 0.5:
            s.pop_into(time.monotonic() - t0, out)
            assert np.all(out == out[0])  # rows are never torn
            time.sleep(0.001)
    finally:
        stop.set()
        th.join()
    st = s.stats()
    assert st["chunks"] > 10 and st["executed"] > 50
    accounted = st["dropped"] + st["truncated"] + st["overwritten"] + st["executed"] + st["skipped"]
    assert accounted + s.pending == st["submitted_steps"]


@pytest.mark.parametrize(
    ("args", "arg"),
    [
        ((0, 8, HZ), "dim"),
        ((2, 0, HZ), "capacity"),
        ((2, 8, 0.0), "control_hz"),
        ((2, 8, float("nan")), "control_hz"),
    ],
)
def test_bad_construction(args: tuple, arg: str) -> None:
    with pytest.raises(ValueError, match=rf"^{arg}:"):
        ActionScheduler(*args)


def test_bad_submissions_change_nothing() -> None:
    s = ActionScheduler(2, 8, HZ)
    s.submit(np.ones((2, 2)), 0.0)
    before = s.stats()
    with pytest.raises(ValueError, match=r"^chunk:"):
        s.submit(np.ones((2, 3)), 0.0)
    with pytest.raises(ValueError, match=r"^chunk:"):
        s.submit(np.array([[1.0, np.nan]]), 0.0)
    with pytest.raises(ValueError, match=r"^chunk:"):
        s.submit(np.ones(2), 0.0)
    with pytest.raises(TypeError, match=r"^chunk:"):
        s.submit(np.ones((2, 2), np.int64), 0.0)
    with pytest.raises(ValueError, match=r"^t_start_s:"):
        s.submit(np.ones((2, 2)), float("inf"))
    with pytest.raises(ValueError, match=r"^t_now_s:"):
        s.pop(float("nan"))
    with pytest.raises(ValueError, match=r"^action:"):
        s.set_hold_action([1.0])
    assert s.stats() == before and s.pending == 2
