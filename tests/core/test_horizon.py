"""Chunk discretisation and elastic-horizon labels (docs/design.md section 4)."""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from elasticflow import ChunkResampler, horizon_labels, interpolate, resample_chunk


def knots_16x7() -> np.ndarray:
    rng = np.random.default_rng(1)
    return np.cumsum(rng.normal(0, 0.2, (16, 7)), axis=0).astype(np.float32)


def sample_times(horizon: float, hz: float, start: float = 0.0) -> np.ndarray:
    return start + np.arange(round(horizon * hz)) / hz


def test_cubic_is_the_natural_cubic_spline() -> None:
    k = knots_16x7()
    out = resample_chunk(k, 1.0, 100.0)
    assert out.shape == (100, 7) and out.dtype == np.float32
    spline = CubicSpline(np.linspace(0, 1.0, 16), k.astype(np.float64), bc_type="natural")
    np.testing.assert_allclose(out, spline(sample_times(1.0, 100.0)), atol=2e-5)


def test_cubic_passes_through_every_knot() -> None:
    k = knots_16x7()
    # 15 Hz over 1 s samples exactly at the knots 0, 1/15, ... 14/15 (knot spacing 1/15 s).
    out = resample_chunk(k, 1.0, 15.0)
    np.testing.assert_allclose(out, k[:15], atol=1e-5)


def test_linear_is_np_interp_per_dimension() -> None:
    k = knots_16x7()
    t = sample_times(0.8, 80.0)
    out = resample_chunk(k, 0.8, 80.0, method="linear")
    grid = np.linspace(0, 0.8, 16)
    for d in range(7):
        np.testing.assert_allclose(out[:, d], np.interp(t, grid, k[:, d]), atol=1e-5)


def test_start_offset_and_hold_past_the_horizon() -> None:
    k = knots_16x7()
    out = resample_chunk(k, 1.0, 100.0, start_s=0.25)
    spline = CubicSpline(np.linspace(0, 1.0, 16), k.astype(np.float64), bc_type="natural")
    t = sample_times(1.0, 100.0, 0.25)
    inside = t <= 1.0
    np.testing.assert_allclose(out[inside], spline(t[inside]), atol=2e-5)
    np.testing.assert_allclose(out[~inside], np.broadcast_to(k[-1], out[~inside].shape), atol=1e-6)


def test_step_count_is_rounded_horizon_times_rate() -> None:
    k = knots_16x7()
    # Halves round away from zero (Rust's f64::round), not to even as Python's round() does.
    for horizon, hz, n in [(0.5, 80.0, 40), (0.33, 80.0, 26), (1.0, 12.5, 13), (2.0, 1e3, 2000)]:
        assert resample_chunk(k, horizon, hz).shape == (n, 7)


def test_prebuilt_resampler_equals_the_function() -> None:
    k = knots_16x7()
    r = ChunkResampler(16, 1.0, 100.0, method="cubic")
    assert (r.num_knots, r.num_steps, r.horizon_s, r.control_hz) == (16, 100, 1.0, 100.0)
    np.testing.assert_array_equal(r(k), resample_chunk(k, 1.0, 100.0))
    with pytest.raises(ValueError, match=r"^knots:"):
        r(k[:10])


@pytest.mark.parametrize(
    ("kwargs", "exc", "arg"),
    [
        ({"horizon_s": 0.0}, ValueError, "horizon_s"),
        ({"horizon_s": -1.0}, ValueError, "horizon_s"),
        ({"horizon_s": float("nan")}, ValueError, "horizon_s"),
        ({"control_hz": 0.0}, ValueError, "control_hz"),
        ({"control_hz": float("inf")}, ValueError, "control_hz"),
        ({"horizon_s": 0.001}, ValueError, "horizon_s"),  # shorter than one control step
        ({"start_s": float("nan")}, ValueError, "start_s"),
        ({"method": "quintic"}, ValueError, "method"),
        ({"knots": np.zeros((1, 7), np.float32)}, ValueError, "knots"),
        ({"knots": np.zeros(16, np.float32)}, ValueError, "knots"),
        ({"knots": np.zeros((16, 7), np.int32)}, TypeError, "knots"),
        ({"knots": np.full((16, 7), np.nan, np.float32)}, ValueError, "knots"),
    ],
)
def test_resample_bad_input_names_the_argument(kwargs: dict, exc: type, arg: str) -> None:
    args = {"knots": knots_16x7(), "horizon_s": 1.0, "control_hz": 100.0} | kwargs
    with pytest.raises(exc, match=rf"^{arg}:"):
        resample_chunk(**args)


def reference_labels(
    actions: np.ndarray, dt: float, k: int, grid: list[float], tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Labels by the docs/design.md definition with scipy's natural spline; also every error."""
    n_steps = len(actions)
    errors = np.zeros((n_steps, len(grid)))
    for gi, horizon in enumerate(grid):
        n = round(horizon / dt)
        span = n * dt
        for step in range(n_steps):
            idx = np.minimum(np.arange(step, step + n + 1), n_steps - 1)
            window = actions[idx].astype(np.float64)
            down = CubicSpline(np.arange(n + 1) * dt, window, bc_type="natural")
            knot_vals = down(np.linspace(0, span, k))
            up = CubicSpline(np.linspace(0, span, k), knot_vals, bc_type="natural")
            errors[step, gi] = np.abs(up(np.arange(n + 1) * dt) - window).max()
    labels = np.full(n_steps, min(grid))
    for gi, horizon in enumerate(grid):
        labels[errors[:, gi] <= tol] = horizon
    return labels, errors


def test_horizon_labels_follow_the_definition() -> None:
    dt = 0.0125
    t = np.arange(240) * dt
    smooth = np.stack([np.sin(1.2 * t), np.cos(0.7 * t)], axis=1)
    wiggle = 0.05 * np.sign(np.sin(2 * np.pi * 6 * t))[:, None] * (t[:, None] > 1.5)
    actions = (smooth + wiggle).astype(np.float32)
    grid = [0.1, 0.2, 0.4, 0.8]
    tol = 0.01
    labels = horizon_labels(actions, dt, 8, np.array(grid, np.float32), tol)
    expected, errors = reference_labels(actions, dt, 8, grid, tol)
    assert labels.shape == (240,) and labels.dtype == np.float32
    # Compare wherever no error lies within float rounding of the tolerance.
    clear = np.all(np.abs(errors - tol) > 1e-4, axis=1)
    assert clear.mean() > 0.9
    np.testing.assert_allclose(labels[clear], expected[clear], rtol=1e-6)
    # The smooth first part allows the long horizon, the square-wave part forces short ones.
    assert labels[10] == pytest.approx(0.8)
    assert labels[200] == pytest.approx(0.1)


def test_window_labels_are_the_demonstrations_labels() -> None:
    """One label per window (the start of LeRobot's action windows, the last action held)
    equals the label of that step of the whole demonstration, exactly."""
    from elasticflow._core import window_horizon_labels

    dt, grid = 0.0125, np.array([0.1, 0.2, 0.4, 0.8], np.float32)
    t = np.arange(240) * dt
    wiggle = 0.05 * np.sign(np.sin(2 * np.pi * 6 * t))[:, None] * (t[:, None] > 1.5)
    actions = (np.stack([np.sin(1.2 * t), np.cos(0.7 * t)], axis=1) + wiggle).astype(np.float32)
    want = horizon_labels(actions, dt, 8, grid, 0.01)
    width = 65  # round(0.8 / dt) + 1
    idx = np.minimum(np.arange(240)[:, None] + np.arange(width), 239)
    got = window_horizon_labels(actions[idx], dt, 8, grid, 0.01)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    with pytest.raises(ValueError, match=r"^windows:.*longest horizon reads 65"):
        window_horizon_labels(actions[idx][:, :64], dt, 8, grid, 0.01)
    with pytest.raises(ValueError, match=r"^windows:"):
        window_horizon_labels(np.full((2, 65, 2), np.nan, np.float32), dt, 8, grid, 0.01)


def test_horizon_labels_bad_input() -> None:
    a = np.zeros((50, 4), np.float32)
    g = np.array([0.1, 0.2], np.float32)
    with pytest.raises(ValueError, match=r"^dt:"):
        horizon_labels(a, 0.0, 8, g, 0.01)
    with pytest.raises(ValueError, match=r"^knots:"):
        horizon_labels(a, 0.0125, 1, g, 0.01)
    with pytest.raises(ValueError, match=r"^grid_s:"):
        horizon_labels(a, 0.0125, 8, np.array([0.001], np.float32), 0.01)
    with pytest.raises(ValueError, match=r"^tol:"):
        horizon_labels(a, 0.0125, 8, g, -0.1)
    with pytest.raises(ValueError, match=r"^actions:"):
        horizon_labels(np.full((5, 2), np.inf, np.float32), 0.0125, 8, g, 0.01)
    with pytest.raises(ValueError, match=r"^method:"):
        horizon_labels(a, 0.0125, 8, g, 0.01, method="nearest")


def test_interpolate_at_arbitrary_times_is_the_same_spline() -> None:
    k = knots_16x7()
    t = np.array([0.0, 0.013, 0.5, 0.77, 1.0, 1.3, -0.2])
    spline = CubicSpline(np.linspace(0, 1.0, 16), k.astype(np.float64), bc_type="natural")
    expected = spline(np.clip(t, 0.0, 1.0))
    np.testing.assert_allclose(interpolate(k, 1.0, t), expected, atol=2e-5)
    # resample_chunk is interpolate at start_s + i / control_hz.
    grid = sample_times(1.0, 100.0, 0.1)
    np.testing.assert_array_equal(interpolate(k, 1.0, grid), resample_chunk(k, 1.0, 100.0, 0.1))
    lin = interpolate(k, 1.0, t, method="linear")
    np.testing.assert_allclose(lin[:, 0], np.interp(t, np.linspace(0, 1.0, 16), k[:, 0]), atol=1e-6)
    with pytest.raises(ValueError, match=r"^span_s:"):
        interpolate(k, 0.0, t)
    with pytest.raises(ValueError, match=r"^times_s:"):
        interpolate(k, 1.0, np.array([np.nan]))
