"""Gaussian Fourier features: [sin(2 pi x b), cos(2 pi x b)] (docs/design.md section 2)."""

import numpy as np
import pytest

from elasticflow import fourier_features


def reference(x: np.ndarray, b: np.ndarray) -> np.ndarray:
    phase = 2 * np.pi * np.outer(x.astype(np.float64), b.astype(np.float64))
    return np.concatenate([np.sin(phase), np.cos(phase)], axis=1)


def test_matches_numpy_reference() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 37).astype(np.float32)
    b = rng.normal(0, 16, 64).astype(np.float32)
    out = fourier_features(x, b)
    assert out.dtype == np.float32 and out.shape == (37, 128)
    np.testing.assert_allclose(out, reference(x, b), atol=2e-6)


def test_accepts_float64_lists_and_strided_views() -> None:
    b = np.array([0.5, 3.0, -2.0])
    x = np.linspace(0, 1, 20)
    expected = reference(x, b)
    np.testing.assert_allclose(fourier_features(x, b), expected, atol=2e-6)
    np.testing.assert_allclose(fourier_features(list(x), list(b)), expected, atol=2e-6)
    np.testing.assert_allclose(fourier_features(x[::2], b), expected[::2], atol=2e-6)


@pytest.mark.parametrize(
    ("x", "b", "exc", "arg"),
    [
        (np.array([0.1, np.nan], np.float32), np.ones(3, np.float32), ValueError, "x"),
        (np.zeros(2, np.float32), np.array([1.0, np.inf]), ValueError, "b"),
        (np.zeros(2, np.int64), np.ones(3), TypeError, "x"),
        (np.zeros((2, 2)), np.ones(3), ValueError, "x"),
        (np.zeros(2), np.ones(0), ValueError, "b"),
        ("not an array", np.ones(3), TypeError, "x"),
    ],
)
def test_bad_input_names_the_argument(x: object, b: object, exc: type, arg: str) -> None:
    with pytest.raises(exc, match=rf"^{arg}:"):
        fourier_features(x, b)  # type: ignore[arg-type]
