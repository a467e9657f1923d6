"""The jerk metric (docs/design.md section 7), batch and streaming."""

import numpy as np
import pytest

from elasticflow import JerkAccumulator, jerk


def reference(x: np.ndarray, dt: float) -> float:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    d3 = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
    return float(np.sum(d3**2) / (len(x) - 3) / dt**6)


def test_matches_the_definition() -> None:
    rng = np.random.default_rng(2)
    traj = np.cumsum(rng.normal(0, 0.01, (1000, 7)), axis=0).astype(np.float32)
    assert jerk(traj, 0.0125) == pytest.approx(reference(traj, 0.0125), rel=1e-9)


def test_cubic_motion_and_one_dimensional_input() -> None:
    dt = 0.01
    t = np.arange(100) * dt
    assert jerk(t**3, dt) == pytest.approx(36.0, rel=1e-3)  # (d3/dt3 t^3)^2 = 36, f32 input
    # A quadratic has zero jerk; what remains is f32 rounding amplified by 1 / dt^6 = 1e12.
    assert jerk(np.stack([t, t**2], axis=1), dt) == pytest.approx(0.0, abs=0.05)


def test_streaming_equals_batch() -> None:
    rng = np.random.default_rng(3)
    traj = rng.normal(0, 1, (200, 4)).astype(np.float32)
    acc = JerkAccumulator(4, 0.0125)
    assert (acc.dim, acc.dt, acc.count, acc.value) == (4, 0.0125, 0, None)
    for i, row in enumerate(traj):
        acc.push(row)
        assert (acc.value is None) == (i < 3)
    assert acc.count == 200
    assert acc.value == pytest.approx(jerk(traj, 0.0125), rel=1e-12)
    acc.reset()
    assert acc.count == 0 and acc.value is None


def test_bad_input_names_the_argument_and_records_nothing() -> None:
    with pytest.raises(ValueError, match=r"^traj:"):
        jerk(np.zeros((3, 2)), 0.1)
    with pytest.raises(ValueError, match=r"^dt:"):
        jerk(np.zeros((10, 2)), 0.0)
    with pytest.raises(ValueError, match=r"^traj:"):
        jerk(np.array([0.0, 1.0, np.nan, 2.0, 3.0]), 0.1)
    with pytest.raises(TypeError, match=r"^traj:"):
        jerk(np.zeros((10, 2), np.int16), 0.1)
    with pytest.raises(ValueError, match=r"^dim:"):
        JerkAccumulator(0, 0.1)
    acc = JerkAccumulator(2, 0.1)
    with pytest.raises(ValueError, match=r"^x:"):
        acc.push(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match=r"^x:"):
        acc.push(np.array([np.nan, 0.0]))
    assert acc.count == 0
