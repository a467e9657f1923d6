"""Type stubs of the Rust extension module ``elasticflow._core`` (checked by mypy stubtest)."""

import os
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Literal, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "ActionScheduler",
    "ChunkResampler",
    "ControlTick",
    "JerkAccumulator",
    "McapLogger",
    "Ticker",
    "__version__",
    "fourier_features",
    "horizon_labels",
    "interpolate",
    "interpolate_windows",
    "jerk",
    "resample_chunk",
    "window_horizon_labels",
]

__version__: str

_FloatArray = npt.NDArray[np.float32] | npt.NDArray[np.float64] | Sequence[Any]
_F32 = npt.NDArray[np.float32]

def fourier_features(x: _FloatArray, b: _FloatArray) -> _F32:
    """``[sin(2 pi x b), cos(2 pi x b)]``: ``x`` ``[N]``, ``b`` ``[M]`` -> float32 ``[N, 2M]``."""

def resample_chunk(
    knots: _FloatArray,
    horizon_s: float,
    control_hz: float,
    start_s: float = 0.0,
    method: str = "cubic",
) -> _F32:
    """``knots`` ``[K, D]`` over ``horizon_s`` -> float32 ``[round(horizon_s*control_hz), D]``."""

def interpolate(
    knots: _FloatArray, span_s: float, times_s: _FloatArray, method: str = "cubic"
) -> _F32:
    """``knots`` ``[K, D]`` uniform over ``[0, span_s]``, evaluated at ``times_s`` -> ``[N, D]``."""

def interpolate_windows(
    windows: _FloatArray,
    rows: npt.ArrayLike,
    span_s: _FloatArray,
    times_s: _FloatArray,
    method: str = "cubic",
) -> npt.NDArray[np.float32]:
    """Window ``b``: the first ``rows[b]`` rows of ``windows`` ``[B, W, D]``, uniform over
    ``[0, span_s[b]]``, evaluated at ``times_s[b]`` (``[B, N]`` s) -> float32 ``[B, N, D]``."""

def horizon_labels(
    actions: _FloatArray,
    dt: float,
    knots: int,
    grid_s: _FloatArray,
    tol: float,
    method: str = "cubic",
) -> _F32:
    """Elastic-horizon label (seconds) of every step of ``actions`` ``[L, D]`` -> ``[L]``."""

def window_horizon_labels(
    windows: _FloatArray,
    dt: float,
    knots: int,
    grid_s: _FloatArray,
    tol: float,
    method: str = "cubic",
) -> _F32:
    """Elastic-horizon label (seconds) of the first step of each window ``[B, W, D]`` -> ``[B]``."""

def jerk(traj: _FloatArray, dt: float) -> float:
    """Mean squared jerk of ``traj`` ``[T, D]`` (or ``[T]``), ``T >= 4``, step ``dt`` seconds."""

@final
class ChunkResampler:
    """Precomputed resampling of ``num_knots``-knot chunks over ``horizon_s`` at ``control_hz``."""

    def __new__(
        cls,
        num_knots: int,
        horizon_s: float,
        control_hz: float,
        start_s: float = 0.0,
        method: str = "cubic",
    ) -> ChunkResampler: ...
    def __call__(self, knots: _FloatArray) -> _F32: ...
    @property
    def num_knots(self) -> int: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def horizon_s(self) -> float: ...
    @property
    def control_hz(self) -> float: ...

@final
class JerkAccumulator:
    """Streaming jerk of ``dim``-dimensional samples every ``dt`` seconds."""

    def __new__(cls, dim: int, dt: float) -> JerkAccumulator: ...
    def push(self, x: _FloatArray) -> None: ...
    @property
    def value(self) -> float | None: ...
    @property
    def count(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def dt(self) -> float: ...
    def reset(self) -> None: ...

@final
class ActionScheduler:
    """Ring buffer of future control steps; step ``k`` is due at ``k / control_hz`` seconds."""

    def __new__(
        cls, dim: int, capacity: int, control_hz: float, blend_steps: int = 0
    ) -> ActionScheduler: ...
    def submit(self, chunk: _FloatArray, t_start_s: float) -> int: ...
    def pop(self, t_now_s: float) -> _F32: ...
    def pop_into(self, t_now_s: float, out: _F32) -> bool: ...
    def set_hold_action(self, action: _FloatArray) -> None: ...
    def clear(self) -> None: ...
    def reset(self) -> None: ...
    def stats(self) -> dict[str, int]: ...
    @property
    def underruns(self) -> int: ...
    @property
    def dropped(self) -> int: ...
    @property
    def overwritten(self) -> int: ...
    @property
    def pending(self) -> int: ...
    @property
    def buffered_until_s(self) -> float | None: ...
    @property
    def last_action(self) -> _F32: ...
    @property
    def dim(self) -> int: ...
    @property
    def capacity(self) -> int: ...
    @property
    def control_hz(self) -> float: ...
    @property
    def blend_steps(self) -> int: ...

@final
class McapLogger:
    """MCAP file written by a background thread; JSON messages with per-topic JSON schemas.

    The file is valid MCAP after every flush (at least every ``flush_every_s``): a process
    killed then leaves every message up to that flush readable by any MCAP reader. ``path``
    must be a new file (a device or FIFO is refused); an existing one is refused unless
    ``overwrite=True``, and even then only an MCAP log ElasticFlow wrote is replaced. ``log``
    raises ``ValueError`` / ``TypeError`` naming the topic for a payload it cannot store
    (non-finite floats, keys that are not str, nesting deeper than 64 levels or a payload that
    contains itself).

    A write that fails (a full disk) leaves the file as it was at the last good write, still
    valid MCAP, and writes nothing more: the next ``log``, ``flush`` or ``close`` raises one
    ``ValueError``, ``path: cannot write MCAP file PATH: no space left on device; ...``.

    ``log`` never waits for the writer thread: it serialises the payload (GIL held, a few
    microseconds) and queues it without a lock the writer takes. If the writer falls
    ``queue_messages`` messages (or 64 MiB) behind, e.g. on a stalled disk, ``when_full``
    decides: ``"drop"`` (default; a control loop must not block) drops the message and counts
    it in ``stats()["dropped"]`` (its topic's MCAP sequence number is skipped, so the gap shows
    in the file); ``"block"`` waits for room and keeps every message (bulk copies such as
    ``recover-log``, never a control tick).

    Each flush closes a chunk, and the summary written at ``close`` indexes every chunk: the
    writer keeps ~200 bytes per chunk until then (2 chunks/s at the default 0.5 s flush, i.e.
    ~0.03 MB/min; ~0.13 MB/min at 0.1 s). ``message_indexes=True`` adds per-chunk message
    indexes (~280 bytes more per chunk, ~30 % more file at 100 ms chunks; no reader needs
    them). ``writer_nice`` (0..19) lowers the writer thread's priority (Linux).
    """

    def __new__(
        cls,
        path: str | os.PathLike[str],
        compression: str | None = "zstd",
        flush_every_s: float = 0.5,
        when_full: Literal["drop", "block"] = "drop",
        queue_messages: int = 8192,
        message_indexes: bool = False,
        writer_nice: int = 0,
        overwrite: bool = False,
    ) -> McapLogger: ...
    @staticmethod
    def serialised_size(payload: Mapping[str, Any] | npt.NDArray[Any]) -> int:
        """Bytes ``log`` would queue for ``payload`` (the same conversion and serialisation, no
        queue, no writer): a baseline for timing ``log``."""
    def log(self, topic: str, t_ns: int, payload: Mapping[str, Any] | npt.NDArray[Any]) -> None:
        """Queues ``payload`` on ``topic`` at ``t_ns`` (ns); returns without waiting."""
    def add_metadata(self, name: str, entries: Mapping[str, str]) -> None:
        """Queues a metadata record; never dropped (waits for room if the queue is full)."""
    def flush(self) -> None:
        """Blocks (GIL released) until everything logged so far is handed to the OS."""
    def close(self) -> None:
        """Writes what is queued, the summary and footer, fsyncs; idempotent (GIL released)."""
    def stats(self) -> dict[str, int]:
        """``logged`` (queued), ``written``, ``flushes`` and ``dropped`` (queue full)."""
    @property
    def path(self) -> str: ...
    @property
    def closed(self) -> bool: ...
    def __enter__(self) -> McapLogger: ...
    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_value: BaseException | None,
        traceback: TracebackType | None,
        /,
    ) -> bool: ...

@final
class Ticker:
    """Periodic control-tick timer: tick ``k`` is due ``k / control_hz`` s after ``start()``."""

    def __new__(cls, control_hz: float, spin_s: float = 0.0005) -> Ticker: ...
    def start(self) -> None:
        """(Re)starts the timer now: tick 0 is due at once; ``index``, ``skipped`` back to 0."""
    def wait(self) -> tuple[int, float, int]:
        """Blocks (GIL released) until the next tick: ``(index, lateness_s, skipped)``."""
    def now_s(self) -> float:
        """Seconds since ``start()`` (0.0 before the timer is started)."""
    @property
    def period_s(self) -> float:
        """``1 / control_hz``, seconds."""
    @property
    def control_hz(self) -> float:
        """Tick rate, Hz."""
    @property
    def spin_s(self) -> float:
        """Busy-wait window before each deadline, seconds."""
    @property
    def index(self) -> int:
        """Index of the next tick."""
    @property
    def skipped(self) -> int:
        """Ticks skipped since the start."""

@final
class ControlTick:
    """One control step in Rust: ``begin`` (pop, clamp, jerk), ``log_step`` (action,
    observation, timing)."""

    def __new__(
        cls,
        scheduler: ActionScheduler,
        low: _FloatArray,
        high: _FloatArray,
        logger: McapLogger | None = None,
    ) -> ControlTick: ...
    def begin(self, step: int, out: _F32) -> bool: ...
    def log_step(
        self,
        step: int,
        t_ns: int,
        state: _FloatArray,
        success: bool | None,
        late_s: float,
        robot_s: float,
        prev_overhead_s: float,
    ) -> None: ...
    @property
    def jerk(self) -> float | None: ...
    @property
    def ticks(self) -> int: ...
    @property
    def fresh(self) -> int: ...
    @property
    def dim(self) -> int: ...
