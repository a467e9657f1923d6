"""Training chunks: demonstrations loaded by :mod:`elasticflow.training.demo_file` to samples.

- :func:`window_steps` and :func:`chunk_knots` take the next ``T`` seconds of a demo's actions
  and resample them to ``K`` knots at ``s_k = k T / (K - 1)`` with the same natural cubic spline
  as the Rust runtime (docs/design.md section 4); :func:`interpolation_weights` and
  :func:`interpolate_numpy` are its NumPy mirror.
- :class:`ChunkSampler` (a ``torch.utils.data.Dataset``) yields, for every demo step, the
  normalised state, the instruction, the camera images, and the chunk's normalised knots over a
  horizon ``T`` that is fixed, uniform in a range, or the step's elastic-horizon label
  (``horizon_labels``). The statistics are a :class:`~elasticflow.modeling.normalization.NormStats`:
  actions are mapped to ``[-1, 1]`` by their min/max, states are z-scored.
- :func:`collate` batches its samples.

Units: times in seconds, rates in Hz; a demo step lasts ``1 / control_hz`` seconds.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset, get_worker_info

from elasticflow import _core
from elasticflow.modeling.normalization import NormStats

if TYPE_CHECKING:
    from elasticflow.training.demo_file import DemoDataset

__all__ = [
    "ChunkSampler",
    "chunk_knots",
    "collate",
    "interpolate_numpy",
    "interpolation_weights",
    "label_grid",
    "window_knots",
    "window_labels",
    "window_steps",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: Slack (in steps) under which ``T * control_hz`` counts as a whole number of steps.
STEP_SLACK = 1e-4
#: Interpolation methods (the names the Rust core accepts).
METHODS = ("cubic", "linear")

# The Rust evaluation at arbitrary times (``elasticflow._core.interpolate``); older builds of the
# extension lack it, and the NumPy mirror below (tested equal) is used instead.
_rust_interpolate = getattr(_core, "interpolate", None)
_rust_interpolate_windows = getattr(_core, "interpolate_windows", None)
_rust_window_labels = getattr(_core, "window_horizon_labels", None)


# --------------------------------------------------------------------------------------------
# Interpolation (mirror of crates/elasticflow-core/src/interpolation.rs)
# --------------------------------------------------------------------------------------------


def interpolation_weights(
    num_points: int, span_s: float, times_s: npt.ArrayLike, method: str = "cubic"
) -> F64:
    """Weights ``W`` (float64 ``[N, M]``) with ``W @ values`` = the trajectory at ``times_s``.

    ``values`` are ``M = num_points`` samples uniformly spaced over ``[0, span_s]`` seconds
    (point ``m`` at ``m * span_s / (M - 1)``); ``times_s`` (``[N]``, seconds) are clamped to the
    span. ``method`` "cubic" is the natural cubic spline (zero second derivative at both ends),
    "linear" is piecewise linear: the same formulas as the Rust ``Resampler``, in NumPy.
    """
    if method not in METHODS:
        raise ValueError(f"method: unknown interpolation method {method!r}; expected {METHODS}")
    if num_points < 2:
        raise ValueError(f"num_points: need at least 2 points, got {num_points}")
    if not (math.isfinite(span_s) and span_s > 0):
        raise ValueError(f"span_s: must be finite and > 0, got {span_s}")
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(t)):
        raise ValueError("times_s: contains NaN/inf")
    m = num_points
    h = span_s / (m - 1)
    x = np.clip(np.clip(t, 0.0, span_s) / h, 0.0, m - 1)
    seg = np.minimum(np.floor(x).astype(np.int64), m - 2)
    u = x - seg
    rows = np.arange(t.size)
    w = np.zeros((t.size, m), dtype=np.float64)
    w[rows, seg] += 1.0 - u
    w[rows, seg + 1] += u
    if method == "cubic" and m > 2:
        # C = A^-1 D2 (rows 0 and M-1 zero): row i applied to the values is h^2/6 * M_i, with
        # A = tridiag(1, 4, 1) and D2 the second-difference rows, as in the Rust core.
        k = m - 2
        a = 4.0 * np.eye(k) + np.eye(k, k=1) + np.eye(k, k=-1)
        d2 = np.zeros((k, m))
        i = np.arange(k)
        d2[i, i] = 1.0
        d2[i, i + 1] = -2.0
        d2[i, i + 2] = 1.0
        c = np.zeros((m, m))
        c[1:-1] = np.linalg.solve(a, d2)
        ca = (1.0 - u) ** 3 - (1.0 - u)
        cb = u**3 - u
        w += ca[:, None] * c[seg] + cb[:, None] * c[seg + 1]
    return w


def interpolate_numpy(
    values: npt.ArrayLike, span_s: float, times_s: npt.ArrayLike, method: str = "cubic"
) -> F32:
    """NumPy twin of ``elasticflow._core.interpolate``.

    ``values`` ``[M, D]`` uniformly spaced over ``[0, span_s]`` seconds, evaluated at
    ``times_s`` (``[N]`` seconds, clamped to the span) -> float32 ``[N, D]``.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values: expected [M, D], got shape {v.shape}")
    w = interpolation_weights(v.shape[0], span_s, times_s, method)
    return (w @ v).astype(np.float32)


def _interpolate(values: F32, span_s: float, times_s: F64, method: str) -> F32:
    """The Rust interpolation when the extension has it, else :func:`interpolate_numpy`."""
    if _rust_interpolate is not None:
        return np.asarray(_rust_interpolate(values, span_s, times_s, method), dtype=np.float32)
    return interpolate_numpy(values, span_s, times_s, method)


def _round_half_away(x: float) -> int:
    """Rust's ``f64::round`` (halves away from zero) for ``x >= 0``."""
    return math.floor(x + 0.5)


def window_steps(horizon_s: float, control_hz: float) -> int:
    """Demo steps ``n`` a chunk of ``horizon_s`` seconds reads (it reads ``n + 1`` samples).

    ``n = ceil(T * control_hz)`` (so the window's span ``n / control_hz`` covers ``T``), where a
    product within :data:`STEP_SLACK` of a whole number counts as that number: on the control
    grid, ``n = round(T * control_hz)``, the window ``horizon_labels`` uses for the same ``T``.
    Errors unless ``T`` is at least one control step (``round(T * control_hz) >= 1``).
    """
    if not (math.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"horizon_s: must be finite and > 0, got {horizon_s}")
    if not (math.isfinite(control_hz) and control_hz > 0):
        raise ValueError(f"control_hz: must be finite and > 0, got {control_hz}")
    x = horizon_s * control_hz
    if _round_half_away(x) < 1:
        raise ValueError(
            f"horizon_s: {horizon_s} s at {control_hz} Hz is shorter than one control step"
        )
    return max(1, math.ceil(x - STEP_SLACK))


def chunk_knots(
    actions: npt.ArrayLike,
    step: int,
    horizon_s: float,
    control_hz: float,
    num_knots: int,
    method: str = "cubic",
    backend: Literal["rust", "numpy"] = "rust",
) -> F32:
    """The ``K`` knots of the chunk that starts at demo step ``step`` and lasts ``horizon_s``.

    ``actions`` ``[L, D]`` are one row every ``1 / control_hz`` seconds. The window is the
    ``n + 1`` samples ``actions[step + j]``, ``j = 0..n`` (``n`` from :func:`window_steps`; past
    the demo's end the last action is held, as in ``horizon_labels``), taken as uniformly spaced
    points over ``n / control_hz`` seconds; the natural cubic spline (or linear interpolation)
    through them is evaluated at ``s_k = k T / (K - 1)``, ``k = 0..K-1``. Returns float32
    ``[K, D]``. On the control grid this is exactly the down-sampling ``horizon_labels`` checks.
    ``backend`` "rust" uses ``elasticflow._core.interpolate`` (the NumPy mirror if the extension
    lacks it), "numpy" always the NumPy mirror.
    """
    a = np.asarray(actions, dtype=np.float32)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"actions: expected [L, D] with L >= 1, got shape {a.shape}")
    length = a.shape[0]
    if not 0 <= step < length:
        raise IndexError(f"step {step} out of range for a demo of {length} steps")
    if num_knots < 2:
        raise ValueError(f"num_knots: need at least 2 knots, got {num_knots}")
    n = window_steps(horizon_s, control_hz)
    span = n * (1.0 / control_hz)  # n * dt, as horizon_labels computes it
    # On the control grid the knots sit at k * span / (K - 1), bit for bit what horizon_labels
    # uses; off the grid at k * T / (K - 1) inside the (longer) window.
    t_end = span if abs(horizon_s * control_hz - n) <= STEP_SLACK else horizon_s
    times = np.arange(num_knots, dtype=np.float64) * (t_end / (num_knots - 1))
    window = a[np.minimum(np.arange(step, step + n + 1), length - 1)]
    if backend == "numpy":
        return interpolate_numpy(window, span, times, method)
    if backend != "rust":
        raise ValueError(f"backend: expected 'rust' or 'numpy', got {backend!r}")
    return _interpolate(window, span, times, method)


def window_knots(
    windows: npt.ArrayLike,
    horizons: npt.ArrayLike,
    control_hz: float,
    num_knots: int,
    method: str = "cubic",
) -> F32:
    """The ``K`` knots of a batch of chunks, each from its own action window.

    ``windows`` ``[B, W, D]``: row ``j`` of window ``b`` is the action ``j`` control steps after
    the chunk's start (past a demo's end, its last action held, as LeRobot's ``action`` window
    of ``delta_indices`` 0..W-1 pads); ``horizons`` ``[B]`` seconds, each at least one control
    step and at most ``(W - 1) / control_hz``. Returns float32 ``[B, K, D]``: for each chunk
    what :func:`chunk_knots` gives, in one call of the Rust core (``interpolate_windows``)."""
    w = np.asarray(windows, dtype=np.float32)
    t = np.asarray(horizons, dtype=np.float64).reshape(-1)
    if w.ndim != 3 or w.shape[0] != t.size or w.shape[0] == 0:
        raise ValueError(f"window_knots: need windows [B, W, D] and B horizons, got "
                         f"{w.shape} and {t.size}")  # fmt: skip
    hz, k = float(control_hz), int(num_knots)
    x = t * hz
    if not np.all(np.isfinite(t) & (t > 0)) or np.any(np.floor(x + 0.5) < 1):
        raise ValueError(f"horizons: each must be finite and at least one control step "
                         f"(1 / {hz} s), got min {t.min()}")  # fmt: skip
    steps = np.maximum(1, np.ceil(x - STEP_SLACK)).astype(np.int64)
    if int(steps.max()) + 1 > w.shape[1]:
        raise ValueError(f"window_knots: a {t.max()} s chunk reads {int(steps.max()) + 1} "
                         f"actions; the windows hold {w.shape[1]}")  # fmt: skip
    span = steps * (1.0 / hz)  # as chunk_knots computes it, bit for bit
    t_end = np.where(np.abs(x - steps) <= STEP_SLACK, span, t)
    times = np.arange(k, dtype=np.float64)[None, :] * (t_end / (k - 1))[:, None]
    if _rust_interpolate_windows is None:
        rows = zip(w, steps, span, times, strict=True)
        return np.stack([interpolate_numpy(v[: s + 1], p, q, method) for v, s, p, q in rows])
    out = _rust_interpolate_windows(w, steps + 1, span, times, method)
    return np.asarray(out, dtype=np.float32)


def window_labels(
    windows: npt.ArrayLike,
    control_hz: float,
    num_knots: int,
    grid_s: npt.ArrayLike,
    tol: float,
    method: str = "cubic",
) -> F32:
    """The elastic-horizon label (seconds) at the start of each window ``[B, W, D]`` of
    normalised actions (laid out as in :func:`window_knots`, ``W`` at least the longest grid
    horizon's window plus one): the label ``horizon_labels`` gives that demo step, since it
    reads only the next ``max(grid_s)`` seconds. Returns float32 ``[B]``."""
    w = np.asarray(windows, dtype=np.float32)
    grid = np.asarray(grid_s, dtype=np.float32)
    if w.ndim != 3 or w.shape[0] == 0:
        raise ValueError(f"window_labels: need windows [B, W, D], got {w.shape}")
    need = window_steps(float(grid.max()), control_hz) + 1
    if w.shape[1] < need:
        raise ValueError(f"window_labels: the longest label {grid.max()} s reads {need} actions;"
                         f" the windows hold {w.shape[1]}")  # fmt: skip
    dt = 1.0 / control_hz
    if _rust_window_labels is not None:  # one label per window, in one call
        return np.asarray(_rust_window_labels(w, dt, num_knots, grid, tol, method), np.float32)
    return np.array(
        [_core.horizon_labels(v[:need], dt, num_knots, grid, tol, method)[0] for v in w],
        dtype=np.float32,
    )


def label_grid(t_min: float, t_max: float, control_hz: float) -> F32:
    """The default elastic-label grid (seconds): ``linspace(t_min, t_max, 6)`` snapped to whole
    control steps inside the range (what :class:`ChunkSampler` uses without ``label_grid``)."""
    return ChunkSampler._default_grid(t_min, t_max, control_hz)


# --------------------------------------------------------------------------------------------
# The sampler and its collate
# --------------------------------------------------------------------------------------------


class ChunkSampler(Dataset[dict[str, Any]]):
    """Training samples: one per demo step (every step of every kept demo is a start).

    Sample ``i`` -> dict with ``"state"`` float32 ``[S]`` (normalised), ``"actions"`` float32
    ``[K, D]`` (normalised actions at ``s_k = k T / (K - 1)``, :func:`chunk_knots`: the Rust
    natural cubic spline through the next ``T`` seconds of the demo, the last action held past
    its end), ``"horizon"`` float32 scalar ``T`` (seconds), ``"instruction"`` str, ``"images"``
    uint8 ``[V, C, H, W]`` (when the dataset has image keys and loaded them; ``V`` in
    ``image_keys`` order, transposed from the stored HWC), ``"demo"`` int (index into
    ``ds.demos``) and ``"step"`` int.

    Horizons ``T``: ``horizon`` a float: fixed; a tuple ``(lo, hi)``: uniform in ``[lo, hi]``
    per sample, from a NumPy generator seeded with ``seed`` and the distributed rank (in a
    DataLoader worker with the worker's seed too, so ranks, workers and epochs draw different
    horizons; off the control grid the knots still sit at ``k T / (K - 1)``, see
    :func:`chunk_knots`); ``"label"``: the step's
    elastic-horizon label, ``horizon_labels`` of the demo's normalised actions (computed once at
    init) on ``label_grid`` with tolerance ``label_tol`` (normalised units). The default grid is
    ``np.linspace(t_min, t_max, 6)`` snapped to whole control steps (inside ``[t_min, t_max]``),
    so a label's chunk is exactly the window ``horizon_labels`` checked. ``t_min`` / ``t_max``
    (seconds) are the model's horizon range (:attr:`t_max` is what the policy divides ``T`` by):
    they default to the horizons this sampler draws and must contain them.

    ``head_labels`` (uniform mode only): also compute each step's elastic label as in label
    mode (on ``label_grid``, by default the grid above on ``t_min..t_max``); samples then carry
    ``"horizon_label"`` float32 scalar (seconds), the target of the horizon head, while
    ``"horizon"`` stays the drawn ``T`` of the chunk.

    Short demos: a demo with fewer than ``window_steps(T_min) + 1`` steps (shorter than one
    chunk of the shortest horizon) is skipped with a ``UserWarning`` giving the count
    (``short_demos="skip"``, the default; see :attr:`skipped`), or is an error
    (``short_demos="error"``). Skipping every demo is an error.
    """

    def __init__(
        self,
        ds: DemoDataset,
        stats: NormStats,
        num_knots: int,
        horizon: float | tuple[float, float] | Sequence[float] | Literal["label"],
        t_min: float | None = None,
        t_max: float | None = None,
        label_grid: Sequence[float] | None = None,
        label_tol: float = 0.02,
        method: str = "cubic",
        seed: int = 0,
        short_demos: Literal["skip", "error"] = "skip",
        head_labels: bool = False,
    ) -> None:
        self._check_arguments(ds, stats, num_knots, method, short_demos)
        self.ds = ds
        self.stats = stats
        self.num_knots = num_knots
        self.method = method
        self.seed = seed
        self.control_hz = ds.control_hz
        self.mode: Literal["fixed", "uniform", "label"]
        self.grid: F32 | None = None
        self._resolve_horizons(horizon, t_min, t_max, label_grid)
        self.head_labels = bool(head_labels)
        if self.head_labels:
            if self.mode != "uniform":
                raise ValueError(
                    f"head_labels: applies to uniform horizons (lo, hi), not {self.mode} mode"
                )
            self.grid = (
                self._default_grid(self.t_min, self.t_max, ds.control_hz)
                if label_grid is None
                else self._checked_grid(label_grid)
            )
        # Demos kept, their normalised arrays, and (label mode) their labels.
        self.skipped: list[tuple[Path, str]] = []
        self._kept: list[int] = []
        self._actions: list[F32] = []
        self._states: list[F32] = []
        self.labels: dict[int, F32] = {}
        self._prepare_demos(short_demos, label_tol)
        lengths = np.array([a.shape[0] for a in self._actions], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(lengths)])
        self._images = bool(ds.image_keys) and ds.load_images
        self._rng: np.random.Generator | None = None
        self._rng_key: int | None = None
        self._concat: F32 | None = None

    @staticmethod
    def _check_arguments(
        ds: DemoDataset, stats: NormStats, num_knots: int, method: str, short_demos: str
    ) -> None:
        """Checks the knot count, the method, the statistics' sizes and ``short_demos``."""
        if num_knots < 2:
            raise ValueError(f"num_knots: need at least 2 knots, got {num_knots}")
        if method not in METHODS:
            raise ValueError(f"method: unknown interpolation method {method!r}; expected {METHODS}")
        if stats.action_dim != ds.action_dim or stats.state_dim != ds.state_dim:
            raise ValueError(
                f"statistics are for D={stats.action_dim}, S={stats.state_dim}; the dataset has "
                f"D={ds.action_dim}, S={ds.state_dim}"
            )
        if short_demos not in ("skip", "error"):
            raise ValueError(f"short_demos: expected 'skip' or 'error', got {short_demos!r}")

    def _horizon_bounds(
        self,
        horizon: float | tuple[float, float] | Sequence[float] | Literal["label"],
        t_min: float | None,
        t_max: float | None,
        label_grid: Sequence[float] | None,
    ) -> tuple[float, float]:
        """Sets :attr:`mode` (and, for labels, :attr:`grid`) from ``horizon``; returns the
        shortest and longest horizon drawn (seconds, unchecked)."""
        if isinstance(horizon, str):
            if horizon != "label":
                raise ValueError(f"horizon: expected a float, (lo, hi) or 'label', got {horizon!r}")
            self.mode = "label"
            if label_grid is None:
                if t_min is None or t_max is None:
                    raise ValueError("horizon='label' needs label_grid or both t_min and t_max")
                self.grid = self._default_grid(t_min, t_max, self.ds.control_hz)
            else:
                self.grid = self._checked_grid(label_grid)
            return float(self.grid[0]), float(self.grid[-1])
        if isinstance(horizon, (tuple, list)):  # a list from a YAML config is fine too
            if len(horizon) != 2:
                raise ValueError(f"horizon: a range is (lo, hi) in seconds, got {horizon!r}")
            lo, hi = float(horizon[0]), float(horizon[1])
            self.mode = "uniform" if hi > lo else "fixed"
            return lo, hi
        self.mode = "fixed"
        lo = float(cast(float, horizon))
        return lo, lo

    def _resolve_horizons(
        self,
        horizon: float | tuple[float, float] | Sequence[float] | Literal["label"],
        t_min: float | None,
        t_max: float | None,
        label_grid: Sequence[float] | None,
    ) -> None:
        """Sets the mode, the drawn range ``_lo.._hi``, :attr:`t_min` / :attr:`t_max` (s) and
        :attr:`min_steps`, checking that the range is positive, inside ``t_min..t_max`` and at
        least one control step."""
        hz = self.ds.control_hz
        lo, hi = self._horizon_bounds(horizon, t_min, t_max, label_grid)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"horizon: need 0 < T_min <= T_max (seconds), got {lo}, {hi}")
        self.t_min = lo if t_min is None else float(t_min)
        self.t_max = hi if t_max is None else float(t_max)
        if lo < self.t_min * (1 - 1e-6) or hi > self.t_max * (1 + 1e-6):
            raise ValueError(
                f"horizons [{lo}, {hi}] s fall outside t_min..t_max = [{self.t_min}, {self.t_max}]"
            )
        self._lo, self._hi = lo, hi
        self.min_steps = window_steps(lo, hz) + 1  # also checks lo is >= one control step
        window_steps(hi, hz)

    def _prepare_demos(self, short_demos: str, label_tol: float) -> None:
        """Normalises every demo long enough for one chunk of the shortest horizon (and, in
        label mode, computes its labels); skips (with a warning) or rejects the shorter ones."""
        ds, stats, hz, lo = self.ds, self.stats, self.ds.control_hz, self._lo
        for i, demo in enumerate(ds.demos):
            if len(demo) < self.min_steps:
                if short_demos == "error":
                    raise ValueError(
                        f"{demo.file}: demo {demo.name}: {len(demo)} steps, shorter than one "
                        f"chunk of the shortest horizon {lo} s ({self.min_steps} steps at {hz} Hz)"
                    )
                self.skipped.append((demo.file, demo.name))
                continue
            a = stats.normalize_actions(demo.actions).astype(np.float32)
            self._kept.append(i)
            self._actions.append(a)
            self._states.append(stats.normalize_state(ds.state(i)).astype(np.float32))
            if self.mode == "label" or self.head_labels:
                assert self.grid is not None
                labels = _core.horizon_labels(
                    a, 1.0 / hz, self.num_knots, self.grid, label_tol, self.method
                )
                self.labels[i] = np.asarray(labels, dtype=np.float32)
        if self.skipped:
            names = ", ".join(f"{p.name}:{n}" for p, n in self.skipped[:5])
            more = " ..." if len(self.skipped) > 5 else ""
            warnings.warn(
                f"ChunkSampler: skipped {len(self.skipped)} of {len(ds.demos)} demos shorter "
                f"than {self.min_steps} steps ({lo} s at {hz} Hz): {names}{more}",
                UserWarning,
                stacklevel=3,  # the caller of ChunkSampler()
            )
        if not self._kept:
            raise ValueError(
                f"every demo is shorter than one chunk of the shortest horizon {lo} s "
                f"({self.min_steps} steps at {hz} Hz)"
            )

    @staticmethod
    def _checked_grid(label_grid: Sequence[float]) -> F32:
        grid = np.unique(np.asarray(label_grid, dtype=np.float32).reshape(-1))
        if grid.size == 0 or not np.all(np.isfinite(grid)):
            raise ValueError(f"label_grid: need finite horizons, got {label_grid}")
        return grid

    @staticmethod
    def _default_grid(t_min: float, t_max: float, hz: float) -> F32:
        if not (0 < t_min <= t_max):
            raise ValueError(f"need 0 < t_min <= t_max, got {t_min}, {t_max}")
        lo_steps, hi_steps = math.ceil(t_min * hz - STEP_SLACK), math.floor(t_max * hz + STEP_SLACK)
        if hi_steps < max(lo_steps, 1):
            raise ValueError(f"no whole control step at {hz} Hz lies in [{t_min}, {t_max}] s")
        steps = np.clip(np.round(np.linspace(t_min, t_max, 6) * hz), max(lo_steps, 1), hi_steps)
        return np.unique(steps / hz).astype(np.float32)

    @property
    def num_skipped(self) -> int:
        """Number of demos skipped as shorter than one chunk."""
        return len(self.skipped)

    def __len__(self) -> int:
        """Number of samples: the steps of every kept demo."""
        return int(self._offsets[-1])

    def _locate(self, index: int) -> tuple[int, int]:
        """``(position among the kept demos, step)`` of sample ``index``."""
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"sample {index} out of range for {n} samples")
        j = int(np.searchsorted(self._offsets, index, side="right")) - 1
        return j, index - int(self._offsets[j])

    def locate(self, index: int) -> tuple[int, int]:
        """``(demo index into ds.demos, step)`` of sample ``index``."""
        j, step = self._locate(index)
        return self._kept[j], step

    def _generator(self) -> np.random.Generator:
        info = get_worker_info()
        key = None if info is None else int(info.seed)
        if self._rng is None or key != self._rng_key:
            # Distributed ranks (and DataLoader workers, whose seed changes every epoch) draw
            # different streams; the main process of one rank keeps one stream across epochs.
            rank = 0
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                rank = torch.distributed.get_rank()
            entropy = [self.seed, rank] if key is None else [self.seed, rank, key]
            self._rng, self._rng_key = np.random.default_rng(entropy), key
        return self._rng

    def horizon_of(self, demo_index: int, step: int) -> float:
        """The horizon ``T`` (seconds, a float32 value) for a sample (draws in uniform mode)."""
        if self.mode == "label":
            return float(self.labels[demo_index][step])
        if self.mode == "uniform":
            return float(np.float32(self._generator().uniform(self._lo, self._hi)))
        return float(np.float32(self._lo))

    def draw_horizons(self, rng: np.random.Generator, size: int) -> F32:
        """``size`` horizons (float32 seconds) uniform in the sampler's range, from ``rng``: the
        draws of uniform mode for :meth:`knots_batch` (fixed mode: the fixed horizon)."""
        if self.mode == "label":
            raise ValueError("draw_horizons: label mode takes each step's label, not a draw")
        return rng.uniform(self._lo, self._hi, size).astype(np.float32)

    def knots_batch(self, indices: npt.ArrayLike, horizons: npt.ArrayLike) -> F32:
        """The normalised knots ``[B, K, D]`` of samples ``indices`` (``[B]``) over ``horizons``
        (``[B]`` seconds, each at least one control step), resampled in one call of the Rust core
        (``interpolate_windows``): the values :func:`chunk_knots` gives per sample, so
        ``knots_batch([i], [T])[0]`` is ``__getitem__(i)["actions"]`` when it draws ``T``."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        t = np.asarray(horizons, dtype=np.float64).reshape(-1)
        if idx.size == 0 or idx.shape != t.shape:
            raise ValueError(f"knots_batch: need B >= 1 indices and B horizons, got "
                             f"{idx.size} and {t.size}")  # fmt: skip
        n = len(self)
        if np.any((idx < 0) | (idx >= n)):
            raise IndexError(f"knots_batch: an index is out of range for {n} samples")
        hz = self.control_hz
        x = t * hz
        if not np.all(np.isfinite(t) & (t > 0)) or np.any(np.floor(x + 0.5) < 1):
            raise ValueError(f"horizons: each must be finite and at least one control step "
                             f"(1 / {hz} s), got min {t.min()}")  # fmt: skip
        steps = np.maximum(1, np.ceil(x - STEP_SLACK)).astype(np.int64)
        j = np.searchsorted(self._offsets, idx, side="right") - 1
        start, length = self._offsets[j], self._offsets[j + 1] - self._offsets[j]
        step = idx - start
        reach = np.minimum(step[:, None] + np.arange(int(steps.max()) + 1), length[:, None] - 1)
        windows = self._all_actions()[start[:, None] + reach]
        return window_knots(windows, t, hz, self.num_knots, self.method)

    def _all_actions(self) -> F32:
        """The kept demos' normalised actions end to end, ``[len(self), D]`` (row ``i``: sample
        ``i``'s first action), built once."""
        if self._concat is None:
            self._concat = np.concatenate(self._actions)
        return self._concat

    def states(self) -> F32:
        """Every sample's normalised state, ``[len(self), S]`` float32 (row ``i``: sample ``i``)."""
        return np.concatenate(self._states)

    def images(self) -> npt.NDArray[np.uint8]:
        """Every sample's camera frames, ``[len(self), V, C, H, W]`` uint8 (row ``i``: sample
        ``i``; views in ``image_keys`` order); a dataset that loaded its images only."""
        if not self._images:
            raise ValueError("images: the dataset has no image keys, or did not load them")
        keys = self.ds.image_keys
        per_demo = [
            np.stack([self.ds.demos[d].obs[k][: a.shape[0]] for k in keys], axis=1)
            for d, a in zip(self._kept, self._actions, strict=True)
        ]
        return np.ascontiguousarray(np.concatenate(per_demo).transpose(0, 1, 4, 2, 3))

    def horizon_labels(self) -> F32:
        """Every sample's elastic label, ``[len(self)]`` float32 seconds (row ``i``: sample
        ``i``); label mode and ``head_labels`` only."""
        if not self.labels:
            raise ValueError("horizon_labels: this sampler computed no labels (label mode or "
                             "head_labels)")  # fmt: skip
        return np.concatenate([self.labels[d] for d in self._kept])

    def instructions(self) -> list[str]:
        """Every sample's instruction (entry ``i``: sample ``i``)."""
        return [self.ds.demos[d].instruction for d, a in zip(self._kept, self._actions, strict=True)
                for _ in range(a.shape[0])]  # fmt: skip

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Sample ``index`` (see the class docstring for the keys, shapes and units)."""
        j, step = self._locate(int(index))
        d = self._kept[j]
        horizon = self.horizon_of(d, step)
        knots = chunk_knots(
            self._actions[j], step, horizon, self.control_hz, self.num_knots, self.method
        )
        demo = self.ds.demos[d]
        sample: dict[str, Any] = {
            "state": self._states[j][step],
            "actions": knots,
            "horizon": np.float32(horizon),
            "instruction": demo.instruction,
            "demo": d,
            "step": step,
        }
        if self.head_labels:
            sample["horizon_label"] = np.float32(self.labels[d][step])
        if self._images:
            sample["images"] = np.stack(
                [demo.obs[k][step].transpose(2, 0, 1) for k in self.ds.image_keys]
            )
        return sample

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_rng"], state["_rng_key"] = None, None  # each process seeds its own generator
        state["_concat"] = None  # rebuilt on demand
        return state


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batches :class:`ChunkSampler` samples: arrays and numbers are stacked into torch tensors
    (``[B, ...]``; ints -> int64), strings (``"instruction"``) are kept as ``list[str]``."""
    if not samples:
        raise ValueError("collate: empty batch")
    keys = list(samples[0])
    out: dict[str, Any] = {}
    for key in keys:
        try:
            values = [s[key] for s in samples]
        except KeyError as e:
            raise ValueError(f"collate: sample lacks key {key!r}") from e
        first = values[0]
        if isinstance(first, str):
            out[key] = list(values)
        elif isinstance(first, torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(first, (np.ndarray, np.generic)):
            out[key] = torch.from_numpy(np.stack(values))
        elif isinstance(first, (bool, int, float)):
            out[key] = torch.tensor(values)
        else:
            out[key] = list(values)
    return out
