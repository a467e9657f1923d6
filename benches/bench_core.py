"""Benchmark of the Rust core (``elasticflow._core``) against straightforward NumPy / Python.

Run from the repository root::

    .venv/bin/python benches/bench_core.py [--quick] [--busy N] [--json OUT]

Every Rust function is timed next to a plain NumPy (or pure-Python) implementation of the same
definition on the same inputs (float32 arrays, the dtype the Rust API works in). Before timing,
the script checks once that both give the same result, so the comparison is like for like.

The last section times one whole control-loop iteration of the runner at 80 Hz (pop the due
action, clip it to the bounds, push it to the streaming jerk, log ``/action`` (4-D) and
``/observation`` (39-D), a chunk submitted every 8 ticks) through the Rust core and as the same
loop in plain Python / NumPy with the official ``mcap`` writer, and reports the Rust iteration as a
fraction of the 12.5 ms control period.

Per-call times are medians over repeats of timeit-style loops (``timeit.Timer``, garbage
collector off during a loop), in microseconds; ``numpy/rust`` > 1 means the Rust call is faster.
The figures are wall-clock times on a shared machine: treat them as noisy.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
import timeit
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

import elasticflow as ef

try:
    import scipy  # type: ignore[import-untyped,unused-ignore]
    from scipy.interpolate import CubicSpline  # type: ignore[import-untyped,unused-ignore]
except ImportError:  # scipy is optional: its rows are skipped
    scipy = None  # type: ignore[assignment,unused-ignore]
    CubicSpline = None  # type: ignore[assignment,misc,unused-ignore]

try:
    import mcap
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
except ImportError:  # the official mcap writer is optional: its rows are skipped
    mcap = None  # type: ignore[assignment]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Settings:
    """How long each measurement runs."""

    min_loop_s: float  # a timed loop runs at least this long (the loop count is calibrated)
    repeat: int  # loops per measurement; the median per-call time is reported
    slow_repeat: int  # repeats for slow calls (horizon labels, whole logging runs)


def per_call_us(fn: Callable[[], object], s: Settings, repeat: int | None = None) -> float:
    """Median per-call time of ``fn`` in microseconds, over ``repeat`` calibrated loops."""
    timer = timeit.Timer(fn)
    number = 1
    while True:
        t = timer.timeit(number)
        if t >= s.min_loop_s or number >= 1 << 24:
            break
        number = max(number * 2, int(number * 1.2 * s.min_loop_s / max(t, 1e-9)))
    reps = timer.repeat(repeat=repeat or s.repeat, number=number)
    return statistics.median(reps) / number * 1e6


def median_us(samples_s: Sequence[float], calls: int) -> float:
    """Median over runs of (run time / calls), in microseconds."""
    return statistics.median(samples_s) / calls * 1e6


@dataclass
class Row:
    """One comparison: a Rust call against a baseline on the same inputs."""

    name: str
    rust_us: float
    baseline: str
    baseline_us: float
    note: str = ""
    ratio: float = field(init=False)

    def __post_init__(self) -> None:
        self.ratio = self.baseline_us / self.rust_us


# ---------------------------------------------------------------------------------------------
# NumPy / Python reference implementations
# ---------------------------------------------------------------------------------------------


def np_fourier_features(
    x: npt.NDArray[np.floating[Any]], b: npt.NDArray[np.floating[Any]]
) -> npt.NDArray[np.floating[Any]]:
    """``[sin(2 pi x b), cos(2 pi x b)]`` the straightforward NumPy way."""
    phase = 2 * np.pi * np.outer(x, b)
    return np.concatenate([np.sin(phase), np.cos(phase)], axis=1)


def _round_half_away(x: float) -> int:
    """Rust's ``f64::round`` (halves away from zero; Python's ``round`` rounds to even)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def np_natural_spline(values: npt.NDArray[Any], span: float, times: F64) -> F64:
    """Natural cubic spline through ``values`` ``[K, D]`` at ``k span / (K-1)``, at ``times``.

    Solves the tridiagonal system for the second derivatives with ``np.linalg.solve`` and
    evaluates the piecewise cubic; times are clamped to ``[0, span]`` (end values held).
    """
    y = np.asarray(values, dtype=np.float64)
    k = y.shape[0]
    h = span / (k - 1)
    # c = h^2/6 * M (second derivatives), zero at both ends (natural spline).
    c = np.zeros_like(y)
    if k > 2:
        a = 4.0 * np.eye(k - 2) + np.eye(k - 2, k=1) + np.eye(k - 2, k=-1)
        c[1:-1] = np.linalg.solve(a, y[2:] - 2.0 * y[1:-1] + y[:-2])
    x = np.clip(np.clip(times, 0.0, span) / h, 0.0, k - 1)
    seg = np.minimum(np.floor(x).astype(np.intp), k - 2)
    u = (x - seg)[:, None]
    v = 1.0 - u
    out: F64 = v * y[seg] + u * y[seg + 1] + (v**3 - v) * c[seg] + (u**3 - u) * c[seg + 1]
    return out


def np_spline_matrix(num_pts: int, span: float, times: F64) -> F64:
    """The linear map ``[len(times), num_pts]`` of :func:`np_natural_spline` (prebuilt)."""
    return np_natural_spline(np.eye(num_pts), span, times)


def control_times(horizon_s: float, control_hz: float, start_s: float = 0.0) -> F64:
    n = _round_half_away(horizon_s * control_hz)
    return start_s + np.arange(n) / control_hz


def np_resample_cubic(knots: F32, horizon_s: float, control_hz: float) -> F64:
    return np_natural_spline(knots, horizon_s, control_times(horizon_s, control_hz))


def np_resample_linear(knots: F32, horizon_s: float, control_hz: float) -> F64:
    t = control_times(horizon_s, control_hz)
    s = np.linspace(0.0, horizon_s, knots.shape[0])
    return np.stack([np.interp(t, s, knots[:, d]) for d in range(knots.shape[1])], axis=1)


def scipy_resample_cubic(knots: F32, horizon_s: float, control_hz: float) -> F64:
    assert CubicSpline is not None
    s = np.linspace(0.0, horizon_s, knots.shape[0])
    t = np.clip(control_times(horizon_s, control_hz), 0.0, horizon_s)
    return CubicSpline(s, knots, bc_type="natural", axis=0)(t)  # type: ignore[no-any-return]


def np_jerk(x: F32, dt: float) -> float:
    """``mean_i ||d3 x_i||^2 / dt^6`` (in float64, like the Rust accumulation)."""
    d3 = np.diff(x.astype(np.float64), n=3, axis=0)
    return float(np.mean(np.sum(d3**2, axis=1)) / dt**6)


class PyJerkAccumulator:
    """Streaming jerk in a Python loop (NumPy rows)."""

    def __init__(self, dim: int, dt: float) -> None:
        self.dim = dim
        self.dt = dt
        self.hist: list[F64] = []
        self.seen = 0
        self.sum = 0.0

    def push(self, x: npt.NDArray[Any]) -> None:
        x = np.asarray(x, dtype=np.float64)
        if self.seen >= 3:
            h0, h1, h2 = self.hist
            d3 = x - 3.0 * h2 + 3.0 * h1 - h0
            self.sum += float(d3 @ d3)
            self.hist = [h1, h2, x]
        else:
            self.hist.append(x)
        self.seen += 1

    @property
    def value(self) -> float | None:
        return self.sum / (self.seen - 3) / self.dt**6 if self.seen >= 4 else None


def np_horizon_labels(
    actions: F32, dt: float, num_knots: int, grid_s: F32, tol: float
) -> tuple[F32, F64]:
    """Elastic-horizon labels (see ``crates/elasticflow-core/src/horizon.rs``), vectorised.

    For each ``T`` in the (sorted) grid: ``n = round(T / dt)``; the window of the next ``n + 1``
    steps (last action held past the end) is resampled to ``num_knots`` knots over ``n dt`` and
    back; the label is the longest ``T`` with max abs error ``<= tol`` (else the shortest).
    Returns the labels ``[L]`` and the errors ``[G, L]``.
    """
    grid = np.unique(grid_s.astype(np.float32))
    length = actions.shape[0]
    a = actions.astype(np.float64)
    labels = np.full(length, grid[0], dtype=np.float32)
    errs = np.empty((grid.size, length))
    for gi, horizon in enumerate(grid):
        n = _round_half_away(float(horizon) / dt)
        span = n * dt
        knot_times = np.arange(num_knots, dtype=np.float64) * (span / (num_knots - 1))
        step_times = np.arange(n + 1, dtype=np.float64) * dt
        down = np_spline_matrix(n + 1, span, knot_times)  # [K, n+1]
        up = np_spline_matrix(num_knots, span, step_times)  # [n+1, K]
        idx = np.minimum(np.arange(length)[:, None] + np.arange(n + 1)[None, :], length - 1)
        windows = a[idx]  # [L, n+1, D]
        recon = np.einsum("jk,kn,lnd->ljd", up, down, windows, optimize=True)
        errs[gi] = np.abs(recon - windows).max(axis=(1, 2))
        labels[errs[gi] <= tol] = horizon
    return labels, errs


class PyScheduler:
    """The scheduler's simple semantics (no blending) on a deque: drop past rows at submit,
    keep pending steps before the chunk, replace the rest; pop the step due now, hold the last
    action on underrun, discard steps left behind."""

    def __init__(self, dim: int, capacity: int, control_hz: float) -> None:
        self.capacity = capacity
        self.hz = control_hz
        self.start = 0  # step of rows[0]
        self.rows: deque[npt.NDArray[np.float32] | None] = deque()
        self.last: npt.NDArray[np.float32] = np.zeros(dim, dtype=np.float32)
        self.last_step: int | None = None

    def submit(self, chunk: F32, t_start_s: float) -> int:
        s0 = _round_half_away(t_start_s * self.hz)
        a = s0 if self.last_step is None else max(s0, self.last_step + 1)
        if a - s0 >= len(chunk):
            return 0
        rows = self.rows
        if rows and self.start < a:
            keep = a - self.start
            if keep >= self.capacity:
                return 0
            while len(rows) > keep:
                rows.pop()
            while len(rows) < keep:
                rows.append(None)  # a gap between the old plan and the new chunk
        else:
            rows.clear()
            self.start = a
        new = chunk[a - s0 : a - s0 + self.capacity - len(rows)]
        rows.extend(new)
        return len(new)

    def pop_into(self, t_now_s: float, out: F32) -> bool:
        k = math.floor(t_now_s * self.hz + 1e-6)
        if self.last_step is not None and k <= self.last_step:
            out[:] = self.last
            return False
        rows = self.rows
        if rows and self.start < k:
            n = min(k - self.start, len(rows))
            for _ in range(n):
                rows.popleft()
            self.start += n
        fresh = False
        if rows and self.start == k:
            row = rows.popleft()
            self.start += 1
            if row is not None:
                self.last = row
                fresh = True
        self.last_step = k
        out[:] = self.last
        return fresh


# ---------------------------------------------------------------------------------------------
# Benchmarks
# ---------------------------------------------------------------------------------------------

RNG = np.random.default_rng(0)
CHECKS: list[dict[str, Any]] = []


def check(name: str, ok: bool, detail: str) -> None:
    CHECKS.append({"name": name, "ok": bool(ok), "detail": detail})
    print(f"  [{'ok' if ok else 'MISMATCH'}] {name}: {detail}")


def max_abs(a: npt.NDArray[Any], b: npt.NDArray[Any]) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def bench_fourier(s: Settings) -> list[Row]:
    b = (RNG.standard_normal(64) * 8.0).astype(np.float32)
    rows = []
    for n in (1, 256):
        x = RNG.random(n).astype(np.float32)
        ref = np_fourier_features(x.astype(np.float64), b.astype(np.float64))
        got = ef.fourier_features(x, b)
        err = max_abs(got, ref)
        check(f"fourier_features x[{n}]", np.allclose(got, ref, atol=1e-5), f"max|diff|={err:.1e}")
        rust = per_call_us(functools.partial(ef.fourier_features, x, b), s)
        base = per_call_us(functools.partial(np_fourier_features, x, b), s)
        rows.append(Row(f"fourier_features x[{n}] b[64]", rust, "numpy", base))
    return rows


def bench_resample(s: Settings) -> list[Row]:
    k, d, horizon, hz = 16, 7, 1.0, 100.0
    knots = RNG.uniform(-1, 1, (k, d)).astype(np.float32)
    got = ef.resample_chunk(knots, horizon, hz)
    ref = np_resample_cubic(knots, horizon, hz)
    check(
        "resample_chunk cubic vs numpy spline",
        np.allclose(got, ref, atol=1e-5),
        f"shape {got.shape}, max|diff|={max_abs(got, ref):.1e}",
    )
    if CubicSpline is not None:
        sp = scipy_resample_cubic(knots, horizon, hz)
        check(
            "resample_chunk cubic vs scipy CubicSpline(natural)",
            np.allclose(got, sp, atol=1e-5),
            f"max|diff|={max_abs(got, sp):.1e}",
        )
    resampler = ef.ChunkResampler(k, horizon, hz)
    weights = np_spline_matrix(k, horizon, control_times(horizon, hz))  # [N, K], prebuilt
    check(
        "ChunkResampler vs prebuilt numpy weights @ knots",
        np.allclose(resampler(knots), weights @ knots, atol=1e-5),
        f"max|diff|={max_abs(resampler(knots), weights @ knots):.1e}",
    )
    got_l = ef.resample_chunk(knots, horizon, hz, method="linear")
    ref_l = np_resample_linear(knots, horizon, hz)
    check(
        "resample_chunk linear vs np.interp",
        np.allclose(got_l, ref_l, atol=1e-6),
        f"max|diff|={max_abs(got_l, ref_l):.1e}",
    )

    label = "resample 16x7 -> 100 Hz, 1 s"
    rust = per_call_us(lambda: ef.resample_chunk(knots, horizon, hz), s)
    rows = [
        Row(
            f"{label} cubic",
            rust,
            "numpy spline (linalg.solve)",
            per_call_us(lambda: np_resample_cubic(knots, horizon, hz), s),
        )
    ]
    if CubicSpline is not None:
        rows.append(
            Row(
                f"{label} cubic",
                rust,
                "scipy CubicSpline(natural)",
                per_call_us(lambda: scipy_resample_cubic(knots, horizon, hz), s),
            )
        )
    rows.append(
        Row(
            f"{label} ChunkResampler()",
            per_call_us(lambda: resampler(knots), s),
            "numpy prebuilt W @ knots",
            per_call_us(lambda: weights @ knots, s),
        )
    )
    rows.append(
        Row(
            f"{label} linear",
            per_call_us(lambda: ef.resample_chunk(knots, horizon, hz, method="linear"), s),
            "np.interp per column",
            per_call_us(lambda: np_resample_linear(knots, horizon, hz), s),
        )
    )
    return rows


def bench_jerk(s: Settings) -> list[Row]:
    dt = 0.01
    traj = np.cumsum(RNG.standard_normal((1000, 7)) * 0.01, axis=0).astype(np.float32)
    got, ref = ef.jerk(traj, dt), np_jerk(traj, dt)
    check("jerk 1000x7", math.isclose(got, ref, rel_tol=1e-9), f"rust {got:.6e} numpy {ref:.6e}")
    rows = [
        Row(
            "jerk 1000x7",
            per_call_us(lambda: ef.jerk(traj, dt), s),
            "numpy diff(n=3)",
            per_call_us(lambda: np_jerk(traj, dt), s),
        )
    ]

    samples = list(traj)  # row views, pushed one per call

    def run_rust() -> ef.JerkAccumulator:
        acc = ef.JerkAccumulator(7, dt)
        push = acc.push
        for x in samples:
            push(x)
        return acc

    def run_py() -> PyJerkAccumulator:
        acc = PyJerkAccumulator(7, dt)
        push = acc.push
        for x in samples:
            push(x)
        return acc

    vr, vp = run_rust().value, run_py().value
    assert vr is not None and vp is not None
    check(
        "JerkAccumulator streaming vs Python loop",
        math.isclose(vr, vp, rel_tol=1e-9) and math.isclose(vr, got, rel_tol=1e-9),
        f"rust {vr:.6e} python {vp:.6e}",
    )
    n = len(samples)
    rows.append(
        Row(
            "JerkAccumulator.push (7-D, per sample)",
            per_call_us(run_rust, s, s.slow_repeat) / n,
            "Python-loop accumulator",
            per_call_us(run_py, s, s.slow_repeat) / n,
            "1000 pushes per loop",
        )
    )
    return rows


def _counts(labels: F32) -> dict[float, int]:
    values, counts = np.unique(labels, return_counts=True)
    return {round(float(v), 4): int(c) for v, c in zip(values, counts, strict=True)}


def bench_horizon(s: Settings) -> list[Row]:
    dt, length, knots, tol = 0.0125, 500, 16, 0.01
    t = np.arange(length) * dt
    # Smooth reaching motion, a contact-rich (fast, small) wiggle in the middle, then a hold.
    actions = np.stack(
        [np.sin(0.8 * t), np.cos(1.3 * t), 0.5 * np.tanh(t - 3.0), np.sin(0.5 * t)], axis=1
    )
    actions[150:300] += 0.05 * np.sin(2 * np.pi * 6.0 * t[150:300, None])
    actions[400:] = actions[399]
    actions = actions.astype(np.float32)
    grid = np.array([0.1, 0.2, 0.3, 0.5, 0.75, 1.0], dtype=np.float32)
    got = ef.horizon_labels(actions, dt, knots, grid, tol)
    ref, errs = np_horizon_labels(actions, dt, knots, grid, tol)
    borderline = np.any(np.abs(errs - tol) < 1e-5, axis=0)  # f32 vs f64 may flip these
    agree = got == ref
    check(
        "horizon_labels 500x4, 6 horizons",
        bool(np.all(agree | borderline)),
        f"{int(agree.sum())}/{length} equal ({int(borderline.sum())} within 1e-5 of tol); "
        f"label counts {_counts(got)}",
    )
    rust = per_call_us(lambda: ef.horizon_labels(actions, dt, knots, grid, tol), s, s.slow_repeat)
    base = per_call_us(lambda: np_horizon_labels(actions, dt, knots, grid, tol), s, s.slow_repeat)
    return [Row("horizon_labels 500x4, 6 horizons, K=16", rust, "numpy (vectorised einsum)", base)]


def bench_scheduler(s: Settings) -> list[Row]:
    dim, hz = 4, 100.0
    rows: list[Row] = []

    # 1. Mixed workload: pop every tick, an 80x4 chunk every 10 ticks stamped 3 ticks late.
    ticks, every, delay = 1000, 10, 3
    chunks = [RNG.uniform(-1, 1, (80, dim)).astype(np.float32) for _ in range(ticks // every)]
    times = [i / hz for i in range(ticks)]

    def workload(sch: Any, record: list[tuple[bool, F32]] | None = None) -> None:
        out = np.zeros(dim, dtype=np.float32)
        submit, pop_into = sch.submit, sch.pop_into
        for i, t in enumerate(times):
            if i % every == 0:
                submit(chunks[i // every], (i - delay) / hz)
            fresh = pop_into(t, out)
            if record is not None:
                record.append((fresh, out.copy()))

    rec_r: list[tuple[bool, F32]] = []
    rec_p: list[tuple[bool, F32]] = []
    workload(ef.ActionScheduler(dim, 256, hz), rec_r)
    workload(PyScheduler(dim, 256, hz), rec_p)
    same = all(
        fr == fp and np.array_equal(ar, ap) for (fr, ar), (fp, ap) in zip(rec_r, rec_p, strict=True)
    )
    n_fresh = sum(f for f, _ in rec_r)
    check(
        "ActionScheduler vs Python deque scheduler",
        same,
        f"{ticks} ticks, {n_fresh} fresh pops, identical actions and fresh flags",
    )

    rust = per_call_us(lambda: workload(ef.ActionScheduler(dim, 256, hz)), s, s.slow_repeat)
    base = per_call_us(lambda: workload(PyScheduler(dim, 256, hz)), s, s.slow_repeat)
    rows.append(
        Row(
            "scheduler tick (pop_into + submit 80x4 / 10 ticks)",
            rust / ticks,
            "Python deque scheduler",
            base / ticks,
            f"per tick, {ticks}-tick workload",
        )
    )

    # 2. pop_into alone, every pop fresh: one long chunk submitted before the timed loop.
    n = 4096
    long_chunk = RNG.uniform(-1, 1, (n, dim)).astype(np.float32)
    pop_times = [i / hz for i in range(n)]

    def time_pops(make: Callable[[], Any]) -> float:
        samples = []
        for _ in range(max(s.slow_repeat, 5)):
            sch = make()
            sch.submit(long_chunk, 0.0)
            out = np.zeros(dim, dtype=np.float32)
            pop_into = sch.pop_into
            t0 = time.perf_counter()
            for t in pop_times:
                pop_into(t, out)
            samples.append(time.perf_counter() - t0)
            assert sch.pop_into(n / hz, out) is False  # all n were consumed as fresh pops
        return median_us(samples, n)

    rows.append(
        Row(
            "scheduler pop_into (fresh)",
            time_pops(lambda: ef.ActionScheduler(dim, n, hz)),
            "Python deque scheduler",
            time_pops(lambda: PyScheduler(dim, n, hz)),
            f"{n} fresh pops per loop",
        )
    )

    # 3. submit alone: an 80x4 chunk replacing the pending plan.
    sr, sp = ef.ActionScheduler(dim, 256, hz), PyScheduler(dim, 256, hz)
    c = chunks[0]
    rows.append(
        Row(
            "scheduler submit 80x4 (replace)",
            per_call_us(lambda: sr.submit(c, 0.0), s),
            "Python deque scheduler",
            per_call_us(lambda: sp.submit(c, 0.0), s),
        )
    )
    return rows


def messages(n: int) -> list[dict[str, Any]]:
    acts = RNG.uniform(-1, 1, (n, 4)).tolist()
    return [{"action": a, "t": i * 0.0125} for i, a in enumerate(acts)]


def log_rust(path: Path, msgs: list[dict[str, Any]]) -> float:
    """Open, log every message, close (writes summary, fsyncs). Returns the wall time (s).
    ``when_full="block"``: a writer starved by a busy machine slows this down, never drops."""
    t0 = time.perf_counter()
    logger = ef.McapLogger(path, compression="zstd", when_full="block")
    log = logger.log
    for i, m in enumerate(msgs):
        log("/action", i * 12_500_000, m)
    logger.close()
    return time.perf_counter() - t0


def log_python(path: Path, msgs: list[dict[str, Any]]) -> float:
    """The same with the official ``mcap`` writer (json.dumps per message, zstd chunks)."""
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        schema = w.register_schema(
            "/action",
            "jsonschema",
            json.dumps(
                {
                    "type": "object",
                    "properties": {
                        "action": {"type": "array", "items": {"type": "number"}},
                        "t": {"type": "number"},
                    },
                }
            ).encode(),
        )
        ch = w.register_channel("/action", "json", schema)
        add, dumps = w.add_message, json.dumps
        for i, m in enumerate(msgs):
            t = i * 12_500_000
            add(ch, t, dumps(m).encode(), t, i)
        w.finish()  # type: ignore[no-untyped-call,unused-ignore]
        f.flush()
        os.fsync(f.fileno())
    return time.perf_counter() - t0


def read_back(path: Path) -> list[tuple[int, dict[str, Any]]]:
    with open(path, "rb") as f:
        return [
            (m.log_time, json.loads(m.data))
            for _, _, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def _thread_switches() -> tuple[int, int]:
    """(voluntary, involuntary) context switches of the calling thread so far (0, 0 where the
    OS does not count them per thread)."""
    try:
        import resource

        r = resource.getrusage(resource.RUSAGE_THREAD)  # type: ignore[attr-defined,unused-ignore]
    except (ImportError, AttributeError, OSError):
        return 0, 0
    return r.ru_nvcsw, r.ru_nivcsw


#: The variants of one small-dict log call timed side by side (key prefix, what runs).
TAIL_VARIANTS = (
    ("rust_log_us", "McapLogger.log, writer thread at the caller's priority"),
    ("rust_log_nice10_us", "McapLogger.log, writer thread at nice +10 (writer_nice=10)"),
    ("serialise_only_us", "the same conversion + JSON serialisation, no queue, no writer"),
    ("same_length_spin_us", "a pure-Python spin as long as the median log call"),
)


def _spin_calls(median_ns: float) -> Callable[[], None]:
    """A pure-Python spin calibrated to take ``median_ns`` (the same exposure to preemption as a
    call of that length, with no logger anywhere)."""
    pc = time.perf_counter_ns
    k = 200
    for _ in range(2):  # the first pass warms up, the second calibrates
        t0 = pc()
        for _ in range(2000):
            for _ in range(k):
                pass
        k = max(1, round(k * median_ns / ((pc() - t0) / 2000)))

    def spin() -> None:
        for _ in range(k):
            pass

    return spin


def log_call_tail(tmp: Path, msgs: list[dict[str, Any]], blocks: int = 4) -> dict[str, float]:
    """Each call timed on its own (``len(msgs)`` calls per variant of :data:`TAIL_VARIANTS`,
    interleaved in ``blocks`` blocks so that every variant sees the same load; ~0.1 us of timer
    included): p50 / p99 / p99.99 / max in us, and for the log calls how often the logging thread
    blocked (voluntary context switches: it waited on something) or was preempted (involuntary:
    the OS ran another thread). A max that the serialisation alone and the bare spin show too is
    the OS preempting the calling thread, not the logger."""
    pc = time.perf_counter_ns
    loggers = {
        "rust_log_us": ef.McapLogger(tmp / "tail0.mcap", compression="zstd"),
        "rust_log_nice10_us": ef.McapLogger(
            tmp / "tail10.mcap", compression="zstd", writer_nice=10
        ),
    }
    size = ef.McapLogger.serialised_size
    calls: dict[str, Callable[[int, dict[str, Any]], object]] = {
        k: functools.partial(lg.log, "/action") for k, lg in loggers.items()
    }
    calls["serialise_only_us"] = lambda i, m: size(m)
    warm = np.empty(2000, np.int64)
    for i, m in enumerate(msgs[:2000]):  # the median log call, for the spin's length
        t0 = pc()
        calls["rust_log_us"](i, m)
        warm[i] = pc() - t0
    spin = _spin_calls(float(np.median(warm)))
    calls["same_length_spin_us"] = lambda i, m: spin()
    lat = {k: np.empty(len(msgs), np.int64) for k, _ in TAIL_VARIANTS}
    switches = {k: [0, 0] for k in loggers}
    bounds = np.linspace(0, len(msgs), blocks + 1).astype(int)
    for lo, hi in itertools.pairwise(bounds):
        for key, _ in TAIL_VARIANTS:
            fn, out = calls[key], lat[key]
            v0, i0 = _thread_switches()
            for i in range(lo, hi):
                m = msgs[i]
                t0 = pc()
                fn(i, m)
                out[i] = pc() - t0
            v1, i1 = _thread_switches()
            if key in switches:
                switches[key][0] += v1 - v0
                switches[key][1] += i1 - i0
    for lg in loggers.values():
        lg.close()
    out_d: dict[str, float] = {}
    for key, a in lat.items():
        for name, q in (("p50", 50.0), ("p99", 99.0), ("p99_99", 99.99)):
            out_d[f"{key}_{name}"] = float(np.percentile(a, q)) / 1e3
        out_d[f"{key}_max"] = float(a.max()) / 1e3
        out_d[f"{key.removesuffix('_us')}_calls_over_1ms"] = int((a > 1_000_000).sum())
    for key, (vol, invol) in switches.items():
        out_d[f"{key.removesuffix('_us')}_thread_blocked"] = vol
        out_d[f"{key.removesuffix('_us')}_thread_preempted"] = invol
    return out_d


def bench_logger(s: Settings, n: int, tmp: Path) -> tuple[list[Row], dict[str, Any]]:
    msgs = messages(n)
    res: dict[str, Any] = {"messages": n}
    rows: list[Row] = []
    if mcap is not None:
        log_rust(tmp / "check_rust.mcap", msgs)
        log_python(tmp / "check_py.mcap", msgs)
        got, ref = read_back(tmp / "check_rust.mcap"), read_back(tmp / "check_py.mcap")
        same = len(got) == len(ref) == n and all(
            tg == tr and np.allclose(g["action"], r["action"], rtol=0, atol=0) and g["t"] == r["t"]
            for (tg, g), (tr, r) in zip(got, ref, strict=True)
        )
        check(
            "McapLogger file vs mcap.writer file (read back with mcap.reader)",
            same,
            f"{len(got)} / {len(ref)} messages, identical payloads and log times",
        )
    reps = max(s.slow_repeat, 3)
    t_rust = [log_rust(tmp / f"rust{i}.mcap", msgs) for i in range(reps)]
    res["rust_msgs_per_s"] = n / statistics.median(t_rust)
    res["rust_bytes"] = (tmp / "rust0.mcap").stat().st_size
    if mcap is not None:
        t_py = [log_python(tmp / f"py{i}.mcap", msgs) for i in range(reps)]
        res["python_msgs_per_s"] = n / statistics.median(t_py)
        res["python_bytes"] = (tmp / "py0.mcap").stat().st_size
        res["ratio"] = res["rust_msgs_per_s"] / res["python_msgs_per_s"]

    # Latency of one log call: a logger stays open; each timed loop logs `number` messages.
    logger = ef.McapLogger(tmp / "latency.mcap", compression="zstd")
    m = msgs[0]
    counter = iter(range(1 << 62))
    rust_us = per_call_us(lambda: logger.log("/action", next(counter), m), s)
    res["rust_log_us_median_loop"] = rust_us
    logger.close()
    res.update(log_call_tail(tmp, msgs[: min(n, 20000)]))
    if mcap is not None:
        with open(tmp / "latency_py.mcap", "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start()
            ch = w.register_channel(
                "/action", "json", w.register_schema("/action", "jsonschema", b"{}")
            )
            py_us = per_call_us(
                lambda: w.add_message(ch, next(counter), json.dumps(m).encode(), 0), s
            )
            w.finish()  # type: ignore[no-untyped-call,unused-ignore]
        res["python_log_us_median_loop"] = py_us
        rows.append(
            Row(
                "McapLogger.log (per call, small dict)",
                rust_us,
                "mcap Writer json.dumps+add_message",
                py_us,
                "Rust: queue only; mcap: serialise + compress inline",
            )
        )
    return rows, res


# ---------------------------------------------------------------------------------------------
# One control-loop iteration (the runner's tick, docs/design.md section 6)
# ---------------------------------------------------------------------------------------------

LOOP_HZ = 80.0  # Meta-World control rate
LOOP_PERIOD_NS = 12_500_000
LOOP_ACTION_DIM, LOOP_STATE_DIM = 4, 39
LOOP_SUBMIT_EVERY, LOOP_DELAY = 8, 2  # a chunk every 8 ticks, stamped 2 ticks in the past
LOOP_CHUNK_STEPS = 40  # 0.5 s at 80 Hz


@dataclass
class LoopInputs:
    """The same inputs for both loops: chunks (with values outside the bounds, so the clip acts),
    39-D float64 observations, tick times and the action bounds."""

    ticks: int
    chunks: list[F32]
    states: F64
    times: list[float]
    lo: F32
    hi: F32

    @classmethod
    def make(cls, ticks: int) -> LoopInputs:
        n_chunks = -(-ticks // LOOP_SUBMIT_EVERY)
        shape = (LOOP_CHUNK_STEPS, LOOP_ACTION_DIM)
        return cls(
            ticks=ticks,
            chunks=[RNG.uniform(-1.2, 1.2, shape).astype(np.float32) for _ in range(n_chunks)],
            states=RNG.standard_normal((ticks, LOOP_STATE_DIM)),
            times=[i / LOOP_HZ for i in range(ticks)],
            lo=np.full(LOOP_ACTION_DIM, -1.0, dtype=np.float32),
            hi=np.full(LOOP_ACTION_DIM, 1.0, dtype=np.float32),
        )


def loop_rust(
    inp: LoopInputs, path: Path, record: list[tuple[bool, F32]] | None = None
) -> tuple[float, float | None]:
    """The tick through the Rust core: ``ActionScheduler.pop_into``, ``np.clip``,
    ``JerkAccumulator.push``, ``McapLogger.log`` of ``/action`` and ``/observation``; an
    ``ActionScheduler.submit`` every 8 ticks. Returns the loop's wall time (s; logger open and
    close outside it) and the jerk."""
    sch = ef.ActionScheduler(LOOP_ACTION_DIM, 256, LOOP_HZ)
    acc = ef.JerkAccumulator(LOOP_ACTION_DIM, 1.0 / LOOP_HZ)
    logger = ef.McapLogger(path, compression="zstd")
    out = np.zeros(LOOP_ACTION_DIM, dtype=np.float32)
    a = np.zeros(LOOP_ACTION_DIM, dtype=np.float32)
    submit, pop_into, push, log, clip = sch.submit, sch.pop_into, acc.push, logger.log, np.clip
    chunks, states, times, lo, hi = inp.chunks, inp.states, inp.times, inp.lo, inp.hi
    every, delay, hz = LOOP_SUBMIT_EVERY, LOOP_DELAY, LOOP_HZ
    t0 = time.perf_counter()
    for i, t in enumerate(times):
        if i % every == 0:
            submit(chunks[i // every], (i - delay) / hz)
        fresh = pop_into(t, out)
        clip(out, lo, hi, out=a)
        push(a)
        t_ns = i * LOOP_PERIOD_NS
        log("/action", t_ns, {"action": a, "t": t})
        log("/observation", t_ns, {"state": states[i], "t": t})
        if record is not None:
            record.append((fresh, a.copy()))
    elapsed = time.perf_counter() - t0
    logger.close()
    return elapsed, acc.value


def _loop_schema(key: str) -> bytes:
    return json.dumps(
        {
            "type": "object",
            "properties": {
                key: {"type": "array", "items": {"type": "number"}},
                "t": {"type": "number"},
            },
        }
    ).encode()


def loop_python(
    inp: LoopInputs, path: Path, record: list[tuple[bool, F32]] | None = None
) -> tuple[float, float | None]:
    """The same tick in plain Python / NumPy: :class:`PyScheduler`, ``np.clip``,
    :class:`PyJerkAccumulator`, the official ``mcap`` Writer (``json.dumps`` per message, zstd
    chunks, compressed inline). Returns the loop's wall time (s; open and finish outside it)
    and the jerk."""
    sch = PyScheduler(LOOP_ACTION_DIM, 256, LOOP_HZ)
    acc = PyJerkAccumulator(LOOP_ACTION_DIM, 1.0 / LOOP_HZ)
    out = np.zeros(LOOP_ACTION_DIM, dtype=np.float32)
    a = np.zeros(LOOP_ACTION_DIM, dtype=np.float32)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        ch_a = w.register_channel(
            "/action", "json", w.register_schema("/action", "jsonschema", _loop_schema("action"))
        )
        ch_o = w.register_channel(
            "/observation",
            "json",
            w.register_schema("/observation", "jsonschema", _loop_schema("state")),
        )
        submit, pop_into, push, add, dumps = (
            sch.submit,
            sch.pop_into,
            acc.push,
            w.add_message,
            json.dumps,
        )
        clip = np.clip
        chunks, states, times, lo, hi = inp.chunks, inp.states, inp.times, inp.lo, inp.hi
        every, delay, hz = LOOP_SUBMIT_EVERY, LOOP_DELAY, LOOP_HZ
        t0 = time.perf_counter()
        for i, t in enumerate(times):
            if i % every == 0:
                submit(chunks[i // every], (i - delay) / hz)
            fresh = pop_into(t, out)
            clip(out, lo, hi, out=a)
            push(a)
            t_ns = i * LOOP_PERIOD_NS
            add(ch_a, t_ns, dumps({"action": a.tolist(), "t": t}).encode(), t_ns, 2 * i)
            add(ch_o, t_ns, dumps({"state": states[i].tolist(), "t": t}).encode(), t_ns, 2 * i + 1)
            if record is not None:
                record.append((fresh, a.copy()))
        elapsed = time.perf_counter() - t0
        w.finish()  # type: ignore[no-untyped-call,unused-ignore]
        f.flush()
        os.fsync(f.fileno())
    return elapsed, acc.value


def read_back_topics(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((m.log_time, json.loads(m.data)))
    return out


def bench_control_loop(s: Settings, ticks: int, tmp: Path) -> tuple[list[Row], dict[str, Any]]:
    """One control-loop iteration at 80 Hz, Rust core against plain Python / NumPy."""
    inp = LoopInputs.make(ticks)
    period_us = 1e6 / LOOP_HZ
    res: dict[str, Any] = {"ticks": ticks, "control_hz": LOOP_HZ, "period_us": period_us}
    if mcap is None:
        return [], res
    rec_r: list[tuple[bool, F32]] = []
    rec_p: list[tuple[bool, F32]] = []
    _, jr = loop_rust(inp, tmp / "loop_check_rust.mcap", rec_r)
    _, jp = loop_python(inp, tmp / "loop_check_py.mcap", rec_p)
    same = all(
        fr == fp and np.array_equal(ar, ap) for (fr, ar), (fp, ap) in zip(rec_r, rec_p, strict=True)
    )
    n_fresh = sum(f for f, _ in rec_r)
    n_clipped = sum(int(np.any(np.abs(a) == 1.0)) for _, a in rec_r)
    check(
        "control loop: Rust vs Python actions",
        same and n_fresh > 0 and n_clipped > 0,
        f"{ticks} ticks, {n_fresh} fresh pops, {n_clipped} clipped; identical actions and flags",
    )
    assert jr is not None and jp is not None
    check(
        "control loop: JerkAccumulator vs Python accumulator",
        math.isclose(jr, jp, rel_tol=1e-9),
        f"rust {jr:.6e} python {jp:.6e}",
    )
    got, ref = (
        read_back_topics(tmp / "loop_check_rust.mcap"),
        read_back_topics(tmp / "loop_check_py.mcap"),
    )
    same_log = sorted(got) == sorted(ref) == ["/action", "/observation"] and all(
        len(got[k]) == len(ref[k]) == ticks
        and all(tg == tr and g == r for (tg, g), (tr, r) in zip(got[k], ref[k], strict=True))
        for k in got
    )
    check(
        "control loop: McapLogger file vs mcap.writer file",
        same_log,
        f"/action and /observation, {ticks} messages each, identical payloads and log times",
    )
    reps = max(s.slow_repeat, 3)
    t_rust = [loop_rust(inp, tmp / f"loop_rust{i}.mcap")[0] for i in range(reps)]
    t_py = [loop_python(inp, tmp / f"loop_py{i}.mcap")[0] for i in range(reps)]
    rust_us, py_us = median_us(t_rust, ticks), median_us(t_py, ticks)
    res |= {
        "rust_us": rust_us,
        "python_us": py_us,
        "ratio": py_us / rust_us,
        "rust_pct_of_period": 100.0 * rust_us / period_us,
        "python_pct_of_period": 100.0 * py_us / period_us,
    }
    row = Row(
        "control-loop iteration (pop_into+clip+jerk+log act4+obs39, submit/8)",
        rust_us,
        "PyScheduler+py jerk+mcap Writer",
        py_us,
        f"per tick, {ticks}-tick loop; Rust = {res['rust_pct_of_period']:.2f} % of 12.5 ms",
    )
    return [row], res


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:
        nproc = os.cpu_count() or 0
    return {
        "nproc": nproc,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": None if scipy is None else scipy.__version__,
        "mcap": None if mcap is None else getattr(mcap, "__version__", "installed"),
        "elasticflow": ef.__version__,
    }


def print_table(rows: list[Row]) -> None:
    w = max(len(r.name) for r in rows)
    wb = max(len(r.baseline) for r in rows)
    print(f"{'benchmark':<{w}}  {'rust us':>9}  {'baseline':<{wb}}  {'base us':>9}  numpy/rust")
    print("-" * (w + wb + 38))
    for r in rows:
        print(
            f"{r.name:<{w}}  {r.rust_us:>9.3f}  {r.baseline:<{wb}}  {r.baseline_us:>9.3f}"
            f"  {r.ratio:>9.1f}x" + (f"  ({r.note})" if r.note else "")
        )


def print_log_tail(r: dict[str, Any]) -> None:
    """The log call's latency lines: median of loops, then the tail of single calls of each
    variant of :data:`TAIL_VARIANTS`, measured side by side."""
    n = r["messages"] if r["messages"] < 20000 else 20000
    print(
        f"  McapLogger.log latency : median {r['rust_log_us_median_loop']:.3f} us (loop);"
        f" {n} calls of each, timed one by one, interleaved:"
    )
    for key, what in TAIL_VARIANTS:
        k = key.removesuffix("_us")
        print(
            f"    p50 {r[key + '_p50']:6.2f} us, p99 {r[key + '_p99']:6.2f} us,"
            f" p99.99 {r[key + '_p99_99']:7.1f} us, max {r[key + '_max']:8.1f} us"
            f" ({r[k + '_calls_over_1ms']} over 1 ms)  {what}"
        )
        if k + "_thread_blocked" in r:
            print(
                f"      logging thread blocked {r[k + '_thread_blocked']} times (voluntary"
                f" context switches), preempted {r[k + '_thread_preempted']} times"
            )


def start_busy(n: int) -> Callable[[], None]:
    """Starts ``n`` processes that spin (the issue measured with both cores busy); returns the
    function that stops them."""
    import multiprocessing as mp

    procs = [mp.Process(target=_spin, daemon=True) for _ in range(n)]
    for p in procs:
        p.start()

    def stop() -> None:
        for p in procs:
            p.terminate()
            p.join()

    return stop


def _spin() -> None:
    while True:
        pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--quick", action="store_true", help="short loops (about 30 s in all)")
    p.add_argument("--json", type=Path, metavar="OUT", help="write every figure to OUT")
    p.add_argument(
        "--busy",
        type=int,
        default=0,
        metavar="N",
        help="spin N other processes during the logger benchmark (the issue used 1 of 2 cores)",
    )
    args = p.parse_args(argv)
    s = (
        Settings(min_loop_s=0.004, repeat=5, slow_repeat=3)
        if args.quick
        else Settings(min_loop_s=0.025, repeat=15, slow_repeat=7)
    )

    info = machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print(
        f"mode: {'quick' if args.quick else 'full'} "
        f"(loops >= {s.min_loop_s * 1e3:.0f} ms, median of {s.repeat}; wall-clock, noisy)"
    )
    print("\nchecks (Rust vs reference, before timing):")
    t0 = time.perf_counter()
    rows: list[Row] = []
    rows += bench_fourier(s)
    rows += bench_resample(s)
    rows += bench_jerk(s)
    rows += bench_horizon(s)
    rows += bench_scheduler(s)
    with tempfile.TemporaryDirectory() as tmp:
        stop_busy = start_busy(args.busy)
        try:
            log_rows, log_res = bench_logger(s, 20000, Path(tmp))
        finally:
            stop_busy()
        log_res["busy_processes"] = args.busy
        loop_rows, loop_res = bench_control_loop(s, 2000 if args.quick else 8000, Path(tmp))
    rows += log_rows
    rows += loop_rows

    print("\nper-call time (median), numpy/rust > 1: Rust faster")
    print_table(rows)
    print(
        f"\nMcapLogger throughput, {log_res['messages']} small dict messages, open..close (fsync):"
    )
    print(
        f"  elasticflow McapLogger : {log_res['rust_msgs_per_s']:>12,.0f} msg/s"
        f"  ({log_res['rust_bytes']:,} bytes)"
    )
    if "python_msgs_per_s" in log_res:
        print(
            f"  mcap.writer.Writer     : {log_res['python_msgs_per_s']:>12,.0f} msg/s"
            f"  ({log_res['python_bytes']:,} bytes)   ratio rust/python {log_res['ratio']:.1f}x"
        )
    print_log_tail(log_res)
    if "rust_us" in loop_res:
        print(
            f"\none control-loop iteration at {loop_res['control_hz']:.0f} Hz"
            f" ({loop_res['ticks']} ticks; pop_into + clip + jerk push + log /action 4-D and"
            f" /observation 39-D, a {LOOP_CHUNK_STEPS}x4 chunk submitted every"
            f" {LOOP_SUBMIT_EVERY} ticks):"
        )
        print(
            f"  Rust core (from Python) : {loop_res['rust_us']:>8.2f} us per tick"
            f" = {loop_res['rust_pct_of_period']:.2f} % of the {loop_res['period_us'] / 1e3:.1f} ms"
            " period"
        )
        print(
            f"  plain Python / NumPy    : {loop_res['python_us']:>8.2f} us per tick"
            f" = {loop_res['python_pct_of_period']:.2f} % of the period"
            f"   ratio python/rust {loop_res['ratio']:.1f}x"
        )
    failed = [c["name"] for c in CHECKS if not c["ok"]]
    print(
        f"\nchecks: {len(CHECKS) - len(failed)}/{len(CHECKS)} ok"
        + (f"; FAILED: {failed}" if failed else "")
        + f"; total time {time.perf_counter() - t0:.1f} s"
    )

    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "machine": info,
                    "mode": "quick" if args.quick else "full",
                    "settings": asdict(s),
                    "checks": CHECKS,
                    "rows": [asdict(r) for r in rows],
                    "logger": log_res,
                    "control_loop": loop_res,
                },
                indent=2,
            )
            + "\n"
        )
        print(f"wrote {args.json}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
