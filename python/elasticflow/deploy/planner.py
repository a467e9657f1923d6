"""The inference side of a run: model calls from the newest observation, chunks into the scheduler.

It owns :class:`Planner`: the background inference thread, the model calls and their checks
(an exception, NaN/inf, a call slower than the timeout: discarded and counted), the
discretisation of a plan's knots to control steps (Rust :func:`resample_chunk`), the submission
to the Rust :class:`ActionScheduler`, and the failure counters that stop a run after
``max_failures`` consecutive failures. The control tick (:mod:`~elasticflow.deploy.tick_loop`)
hands it observations (:meth:`Planner.offer`) and watches for hanging calls
(:meth:`Planner.check_timeout`). It also defines :class:`ChunkModel`, what a run needs of a
model. It imports :mod:`elasticflow._core` and :mod:`elasticflow.deploy.run_log` (and
:mod:`elasticflow.deploy.exported` for types only; never :mod:`elasticflow.training` or
:mod:`elasticflow.benchmark`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

from elasticflow._core import ActionScheduler, resample_chunk
from elasticflow.deploy.run_log import Histogram, RunLog, StopFlag

if TYPE_CHECKING:
    from elasticflow.deploy.exported import Plan

#: A robot's newest camera frames: image key -> uint8 ``[H, W, 3]``.
Images = Mapping[str, npt.NDArray[np.uint8]]

__all__ = ["ChunkModel", "Planner"]


class ChunkModel(Protocol):
    """What the runner needs of a model
    (:class:`~elasticflow.deploy.exported.ExportedPolicy` is one)."""

    action_dim: int
    state_dim: int
    num_knots: int
    t_min_s: float
    t_max_s: float
    control_hz: float
    action_min: npt.NDArray[np.float32]
    action_max: npt.NDArray[np.float32]

    def plan(self, state: npt.ArrayLike, instruction: str) -> Plan: ...

    # a pixel policy also has ``image_keys`` (its camera views) and takes
    # ``plan(state, instruction, images=[V, H, W, 3] uint8)``

    def embed(self, instruction: str) -> Any: ...

    def describe(self) -> dict[str, Any]: ...


@dataclass
class _Failures:
    """Discarded model calls by kind, and the current run of consecutive ones. ``lock`` guards
    every count (the inference thread and the tick both count failures)."""

    error: int = 0
    nonfinite: int = 0
    timeout: int = 0
    consecutive: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def counts(self) -> dict[str, int]:
        """``{"error", "nonfinite", "timeout"}``: the report's ``failures``."""
        return {"error": self.error, "nonfinite": self.nonfinite, "timeout": self.timeout}


class Planner:
    """The inference thread of a run: one model call per due observation, its chunk submitted.

    A plan is due every ``replan_every`` control steps. The tick hands over each new
    observation with :meth:`offer` (the thread wakes only when a plan is due) and calls
    :meth:`check_timeout` while a call runs. Fields have one writer each: the thread writes
    ``in_flight_since``, ``next_plan``, ``chunks`` and ``inference_s``; the tick writes
    ``latest``, ``timed_out_call`` and ``timed_out_n``; both count failures under
    ``failures.lock``.

    Args:
        model: the policy (a :class:`ChunkModel`).
        instruction: the task instruction every call plans for.
        sched: the scheduler the chunks go to.
        control_hz: control rate (Hz): knots are resampled to it, chunks stamped in its steps.
        replan_every: control steps between model calls.
        inference_timeout_s: a call slower than this (s) is discarded as a ``timeout``.
        max_failures: consecutive failed calls after which the run is asked to stop
            (``model_failures``).
        log: the run's log (``/chunk`` and ``/events``).
        stop_flag: the run's stop flag: the thread ends when it is set.
    """

    def __init__(
        self,
        model: ChunkModel,
        instruction: str,
        sched: ActionScheduler,
        control_hz: float,
        *,
        replan_every: int,
        inference_timeout_s: float,
        max_failures: int,
        log: RunLog,
        stop_flag: StopFlag,
    ) -> None:
        self.model = model
        self.instruction = instruction
        self.sched = sched
        self.control_hz = float(control_hz)
        self.replan_every = int(replan_every)
        self.inference_timeout_s = float(inference_timeout_s)
        self.max_failures = int(max_failures)
        self.log = log
        self.stop_flag = stop_flag
        # (state, its step, the newest camera frames or None)
        self.latest: tuple[npt.NDArray[np.float32], int, Images | None] | None = None
        #: a pixel policy's camera views, in the order its call takes them (empty: a state one)
        self.image_keys: tuple[str, ...] = tuple(getattr(model, "image_keys", ()))
        self.wake = threading.Event()
        self.in_flight_since: float | None = None  # perf_counter (s) at the running call's start
        self.timed_out_call: float | None = None  # the call the tick counted as timed out
        self.timed_out_n = 0  # timeouts counted for it (one per timeout interval)
        self.next_plan = self.replan_every  # the step of the next model call
        self.chunks = 0
        self.inference_s = Histogram()
        self.failures = _Failures()
        self._thread: threading.Thread | None = None

    def plan(self, state: npt.NDArray[np.float32], step: int, images: Images | None = None) -> bool:
        """One model call from the state at ``step`` (and, for a pixel policy, the newest
        camera ``images``); submits its chunk (starting at ``step``).

        Returns False (the call counted as a failure, nothing submitted) if it raised (frames
        missing for a pixel policy included), returned NaN/inf, took longer than
        ``inference_timeout_s`` or was already counted as timed out by the tick.
        """
        model, hz = self.model, self.control_hz
        t_call = time.perf_counter()
        self.in_flight_since = t_call
        try:
            if self.image_keys:
                pixel_model: Any = model  # a pixel policy's plan also takes the frames
                p = pixel_model.plan(state, self.instruction, images=self._frames(images))
            else:
                p = model.plan(state, self.instruction)
            ok = bool(np.all(np.isfinite(p.knots))) and math.isfinite(p.horizon_s)
            why = "" if ok else "NaN/inf in the model's output"
        except Exception as e:
            self.in_flight_since = None
            self.fail("error", step, f"{type(e).__name__}: {e}")
            return False
        dt = time.perf_counter() - t_call
        self.in_flight_since = None
        if self.timed_out_call == t_call:  # the tick already counted this call as a timeout
            return False
        if dt > self.inference_timeout_s:
            self.fail("timeout", step, f"call took {dt * 1e3:.1f} ms")
            return False
        if not ok:
            self.fail("nonfinite", step, why)
            return False
        horizon = min(max(p.horizon_s, model.t_min_s), model.t_max_s)
        rows = resample_chunk(p.knots, horizon, hz)
        accepted = self.sched.submit(rows, step / hz)
        self.inference_s.add(dt)
        self.chunks += 1
        with self.failures.lock:
            self.failures.consecutive = 0
        self.log.log(
            "/chunk",
            time.time_ns(),
            {
                "obs_step": step,
                "horizon_s": horizon,
                "knots": p.knots,
                "steps": int(rows.shape[0]),
                "accepted": accepted,
                "inference_ms": dt * 1e3,
            },
        )
        return True

    def _frames(self, images: Images | None) -> npt.NDArray[np.uint8]:
        """The pixel policy's views ``[V, H, W, 3]`` from a robot's frames (ValueError naming
        the missing camera)."""
        missing = [k for k in self.image_keys if images is None or k not in images]
        if missing:
            have = sorted(images) if images else []
            raise ValueError(f"the robot gave no frame for {missing} (it gave {have})")
        assert images is not None
        return np.stack([np.asarray(images[k]) for k in self.image_keys])

    def fail(self, kind: str, step: int, detail: str) -> None:
        """Counts a failed call of ``kind`` (``error``, ``nonfinite``, ``timeout``) at control
        step ``step``, logs ``model_<kind>`` on ``/events`` and, at ``max_failures`` in a row,
        requests the stop (``model_failures``)."""
        f = self.failures
        with f.lock:
            setattr(f, kind, getattr(f, kind) + 1)
            f.consecutive += 1
            n = f.consecutive
        self.log.event("model_" + kind, step=step, detail=detail, consecutive=n)
        if n >= self.max_failures:
            self.stop_flag.request("model_failures")

    def offer(
        self, state: npt.NDArray[np.float32], step: int, images: Images | None = None
    ) -> None:
        """The tick's newest observation (the state at control step ``step`` and the robot's
        newest camera frames); wakes the thread only when a plan is due."""
        self.latest = (state, step, images)
        if step >= self.next_plan:
            self.wake.set()

    def check_timeout(self, step: int) -> None:
        """The tick's check (at control step ``step``) of a call still running past its timeout:
        it counts one ``timeout`` failure per ``inference_timeout_s`` it has run, and
        :meth:`plan` then discards its result."""
        t_call = self.in_flight_since
        if t_call is None:
            return
        over = int((time.perf_counter() - t_call) / self.inference_timeout_s)
        if over > 0:
            if self.timed_out_call != t_call:
                self.timed_out_call, self.timed_out_n = t_call, 0
            while self.timed_out_n < over:
                self.timed_out_n += 1
                self.fail("timeout", step, "model call still running past the timeout")

    def start(self) -> None:
        """Starts the inference thread (after :meth:`offer` gave it a first observation)."""
        self._thread = threading.Thread(
            target=self._loop, name="elasticflow-inference", daemon=True
        )
        self._thread.start()

    def stop(self, join_timeout_s: float) -> bool:
        """Sets the run's stop flag (no reason given), wakes the thread and waits up to
        ``join_timeout_s`` (s) for it; logs ``inference_thread_hung`` if it is still in a call.
        Returns whether the thread has ended (True if it was never started)."""
        self.stop_flag.set()
        self.wake.set()
        thread = self._thread
        if thread is None:
            return True
        thread.join(timeout=join_timeout_s)
        if thread.is_alive():
            self.log.event("inference_thread_hung")
            return False
        return True

    def _loop(self) -> None:
        stop, wake = self.stop_flag, self.wake
        while not stop.is_set():
            wake.wait(0.05)
            wake.clear()
            if stop.is_set():
                break
            latest = self.latest
            if latest is None:
                continue
            state, step, images = latest
            if step < self.next_plan:
                continue
            self.next_plan = step + self.replan_every
            self.plan(state, step, images)
