"""What the two threads of a run share: its log, its stop flag and its duration histograms.

It owns :class:`RunLog` (the optional Rust :class:`McapLogger` of a run and its ``/events``
helper), :class:`StopFlag` (the run's stop request and its first reason, set by the control
tick, the inference thread, signal handlers or :meth:`RealtimeRunner.stop
<elasticflow.deploy.runner.RealtimeRunner.stop>`) and :class:`Histogram` (constant-memory
percentiles of durations in seconds). It imports :mod:`elasticflow._core` only; the
:mod:`~elasticflow.deploy.planner`, :mod:`~elasticflow.deploy.tick_loop` and
:mod:`~elasticflow.deploy.runner` modules import it (never :mod:`elasticflow.training` or
:mod:`elasticflow.benchmark`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from elasticflow._core import McapLogger

__all__ = ["Histogram", "RunLog", "StopFlag"]


#: What the Rust logger's errors say once a write has failed (a full disk): the file keeps every
#: message up to its last flush, and the logger writes nothing more.
WRITE_FAILED = "cannot write MCAP file"


class RunLog:
    """A run's MCAP log, or nothing: every method is a no-op without a path.

    A write that fails (a full disk) is not an exception in the control loop: the first one is
    kept in :attr:`failed` (one line naming the file), ``on_failure`` is called with it (the
    runner stops the run, ``stop_reason="log_error"``) and logging becomes a no-op; the file
    stays valid MCAP up to its last flush (``elasticflow recover-log`` completes it).

    Args:
        path: the MCAP file to write; ``None``: no log.
        flush_every_s: the log's flush interval (s): what a killed process can lose at most.
        on_failure: called once, with the message, when a write fails.
        overwrite: replace an existing MCAP log ElasticFlow wrote at ``path`` (anything else
            there is refused either way).
    """

    __slots__ = ("dropped", "failed", "logger", "on_failure")

    def __init__(
        self,
        path: str | Path | None,
        flush_every_s: float = 0.5,
        on_failure: Callable[[str], None] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.logger: McapLogger | None = (
            None if path is None
            else McapLogger(str(path), flush_every_s=flush_every_s, overwrite=overwrite)
        )  # fmt: skip
        self.failed: str | None = None
        self.on_failure = on_failure
        #: messages the writer dropped because it fell behind (``when_full="drop"``), at close
        self.dropped = 0

    def log(self, topic: str, t_ns: int, payload: dict[str, Any]) -> None:
        """Logs ``payload`` on ``topic`` at wall time ``t_ns`` (ns since the epoch)."""
        if self.logger is not None and self.failed is None:
            try:
                self.logger.log(topic, t_ns, payload)
            except ValueError as e:
                self.write_failed(e)

    def write_failed(self, e: ValueError) -> None:
        """Records a failed write (re-raises any other ``ValueError``: a payload the log
        cannot store is a bug of the caller, not of the disk)."""
        if WRITE_FAILED not in str(e):
            raise e
        if self.failed is None:
            self.failed = str(e).removeprefix("path: ")
            if self.on_failure is not None:
                self.on_failure(self.failed)

    def event(self, kind: str, **info: Any) -> None:
        """Logs ``{"event": kind, **info}`` on ``/events``, stamped now."""
        self.log("/events", time.time_ns(), {"event": kind, **info})

    def close(self) -> int:
        """Flushes and closes the log; returns the number of messages logged (0: no log)."""
        if self.logger is None:
            return 0
        messages = self.logger.stats()["logged"]
        try:
            self.logger.close()
        except ValueError as e:
            self.write_failed(e)
        self.dropped = int(self.logger.stats().get("dropped", 0))
        return messages


class StopFlag(threading.Event):
    """The run's stop request: an :class:`threading.Event` that keeps the first reason given.

    :meth:`request` sets it with a reason (``seconds``, ``success``, ``model_failures``, a
    signal's name...); a later reason does not replace the first. :meth:`set` sets it without
    one (the run's own teardown); :meth:`clear` clears the reason too. ``is_set`` is
    :class:`threading.Event`'s own, so checking it on the tick costs what an Event costs.
    """

    def __init__(self) -> None:
        super().__init__()
        self.reason: str | None = None

    def request(self, reason: str) -> None:
        """Asks the run to stop; the first reason given is kept."""
        if self.reason is None:
            self.reason = reason
        self.set()

    def clear(self) -> None:
        """Clears the flag and its reason (before a new run)."""
        self.reason = None
        super().clear()


class Histogram:
    """Fixed-size log-spaced histogram of durations (seconds): percentiles in constant memory.

    Bins cover 10 ns to 100 s at 64 per decade (each bin spans 3.7 %; a percentile is reported
    at its bin's geometric middle, so within 1.8 % of the exact sample), values under 10 ns
    count as 0; the maximum and the count are exact. A run of any length keeps the same
    ~5 KB per metric, so a long run's memory stays flat.
    """

    LO_S = 1e-8
    PER_DECADE = 64
    DECADES = 10

    def __init__(self) -> None:
        self.counts = np.zeros(self.PER_DECADE * self.DECADES + 2, dtype=np.int64)
        self.n = 0
        self.max = 0.0
        self._top = len(self.counts) - 1

    def add(self, v: float) -> None:
        """Counts one duration ``v`` (s)."""
        self.n += 1
        if v > self.max:
            self.max = v
        if v <= self.LO_S:
            self.counts[0] += 1
        else:
            i = 1 + int(math.log10(v / self.LO_S) * self.PER_DECADE)
            self.counts[min(i, self._top)] += 1

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100) in seconds (NaN when empty)."""
        if self.n == 0:
            return float("nan")
        k = max(1, math.ceil(q / 100.0 * self.n))
        i = int(np.searchsorted(np.cumsum(self.counts), k))
        if i == 0:
            return 0.0
        mid = self.LO_S * 10.0 ** ((i - 0.5) / self.PER_DECADE)
        return float(min(mid, self.max))

    def summary(self, scale: float = 1.0) -> dict[str, float]:
        """``{"p50", "p99", "p99.99", "max"}`` times ``scale`` (e.g. 1e3 for milliseconds); all
        NaN when empty. Under 10,000 samples ``p99.99`` is the largest sample's bin."""
        if self.n == 0:
            return dict.fromkeys(("p50", "p99", "p99.99", "max"), float("nan"))
        return {
            "p50": self.percentile(50) * scale,
            "p99": self.percentile(99) * scale,
            "p99.99": self.percentile(99.99) * scale,
            "max": self.max * scale,
        }
