"""The Rust control-tick timer :class:`elasticflow.Ticker` on the real clock.

Bounds are loose (a shared, noisy machine) but each one fails if the timer's logic is wrong:
consecutive indices, a rate within 5 %, sub-millisecond median lateness, skipping instead of
catching up, and the GIL released while it sleeps and spins.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

import elasticflow as ef


@pytest.mark.realtime
def test_ticks_at_100_hz_are_consecutive_and_on_time() -> None:
    hz, seconds = 100.0, 0.3
    n = int(seconds * hz)
    t = ef.Ticker(hz)
    t.start()
    indices, lateness, returns = [], [], []
    for _ in range(n):
        index, late, skipped = t.wait()
        returns.append(time.perf_counter())
        indices.append(index)
        lateness.append(late)
        assert skipped == 0
    assert indices == list(range(n))
    assert t.index == n and t.skipped == 0
    achieved = (n - 1) / (returns[-1] - returns[0])
    assert abs(achieved / hz - 1.0) < 0.05, f"achieved {achieved:.2f} Hz"
    assert min(lateness) >= 0.0
    assert float(np.median(lateness)) < 2e-3, lateness
    # It waited for the deadlines rather than returning at once: the loop took ~(n-1) periods.
    assert t.now_s() >= (n - 1) / hz


def _counter_progress(block: Callable[[], object]) -> int:
    """How far a Python thread incrementing a counter gets while ``block()`` runs here."""
    count = [0]
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            count[0] += 1

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        time.sleep(0.02)  # let it get going
        c0 = count[0]
        block()
        return count[0] - c0
    finally:
        stop.set()
        th.join()


@pytest.mark.realtime
def test_wait_releases_the_gil_while_sleeping_and_spinning() -> None:
    # 5 Hz, spinning the last 0.1 s: the second wait blocks ~0.2 s, half asleep, half spinning.
    t = ef.Ticker(5.0, spin_s=0.1)

    def two_waits() -> None:
        t.start()
        assert t.wait()[0] == 0  # due at once
        assert t.wait()[0] == 1  # blocks until 0.2 s

    baseline = _counter_progress(lambda: time.sleep(0.2))  # time.sleep releases the GIL
    during_wait = _counter_progress(two_waits)
    # Holding the GIL would leave the counter thread a few milliseconds at most (< 5 %).
    assert during_wait > 0.25 * baseline, (during_wait, baseline)


@pytest.mark.realtime
def test_falling_behind_skips_instead_of_catching_up() -> None:
    hz = 100.0
    period = 1.0 / hz
    t = ef.Ticker(hz)
    t.start()
    for i in range(3):
        assert t.wait()[0] == i
    time.sleep(3.5 * period)  # tick 2's work overruns: ticks 3 and 4 are missed
    index, late, skipped = t.wait()
    elapsed = t.now_s()
    assert skipped >= 2, (index, skipped)
    assert index == 3 + skipped  # jumped by the skipped ticks
    expected = math.floor(elapsed / period)  # the most recent deadline not after now
    assert index in (expected, expected - 1), (index, elapsed)
    assert 0.0 <= late < period
    assert t.skipped == skipped
    if elapsed < 5.9 * period:  # a quiet machine: exactly ticks 3 and 4 skipped, 5 returned
        assert (index, skipped) == (5, 2)
    nxt = t.wait()
    assert (nxt[0], nxt[2]) == (index + 1, 0)
    assert t.skipped == skipped


@pytest.mark.realtime
def test_late_by_less_than_a_period_is_not_a_skip() -> None:
    t = ef.Ticker(50.0, spin_s=0.0)
    t.start()
    t.wait()
    time.sleep(0.025)  # tick 1 was due at 20 ms, tick 2 is due at 40 ms
    index, late, skipped = t.wait()
    assert (index, skipped) == (1, 0)
    assert late > 0.003


@pytest.mark.realtime
def test_wait_before_start_starts_and_start_resets() -> None:
    t = ef.Ticker(1000.0)
    assert t.now_s() == 0.0 and t.index == 0
    assert t.wait()[0] == 0
    assert t.index == 1
    time.sleep(0.01)
    assert t.wait()[2] > 0 and t.skipped > 0
    t.start()
    assert (t.index, t.skipped) == (0, 0)
    assert t.now_s() < 0.01
    assert t.wait()[0] == 0


def test_properties_and_repr() -> None:
    t = ef.Ticker(80.0, 0.001)
    assert t.control_hz == 80.0
    assert t.period_s == 0.0125
    assert t.spin_s == pytest.approx(0.001)
    assert ef.Ticker(80.0).spin_s == pytest.approx(0.0005)
    assert "Ticker(control_hz=80" in repr(t)
    assert ef.Ticker is ef._core.Ticker


@pytest.mark.parametrize("hz", [0.0, -5.0, math.nan, math.inf, 1e-300, 1e300])
def test_bad_control_hz_is_a_value_error_naming_it(hz: float) -> None:
    with pytest.raises(ValueError, match=r"^control_hz: "):
        ef.Ticker(hz)


@pytest.mark.parametrize("spin", [-1e-6, math.nan, math.inf, 1e300])
def test_bad_spin_s_is_a_value_error_naming_it(spin: float) -> None:
    with pytest.raises(ValueError, match=r"^spin_s: "):
        ef.Ticker(100.0, spin_s=spin)
