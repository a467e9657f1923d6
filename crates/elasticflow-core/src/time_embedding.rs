//! Gaussian Fourier features of scalar times (DESIGN.md section 2).
//!
//! `FF(s) = [sin(2 pi s B), cos(2 pi s B)]`, with a fixed frequency vector `B ~ N(0, sigma^2)`
//! drawn once at model init and saved with the model. The policy embeds the flow time `t`, the
//! flow-time gap `h = t - r` and the normalised control horizon `T / T_max` this way.

use crate::error::{check_finite, CoreError, Result};
use std::f64::consts::TAU;

/// Writes the Fourier features of every `x[i]` into `out` (row-major, shape `[N, 2M]`).
///
/// Row `i` is `[sin(2 pi x_i b_0), ..., sin(2 pi x_i b_{M-1}), cos(2 pi x_i b_0), ..., cos(...)]`.
/// The phase is computed in `f64` and rounded to `f32` at the end, so results match an `f64`
/// reference to `f32` precision.
pub fn fourier_features_into(x: &[f32], b: &[f32], out: &mut [f32]) -> Result<()> {
    check_finite("x", x)?;
    check_finite("b", b)?;
    if b.is_empty() {
        return Err(CoreError::value("b", "needs at least one frequency"));
    }
    let m = b.len();
    if out.len() != x.len() * 2 * m {
        return Err(CoreError::Shape {
            arg: "out",
            expected: format!("({}, {}) = {} elements", x.len(), 2 * m, x.len() * 2 * m),
            got: format!("{} elements", out.len()),
        });
    }
    for (row, &xi) in out.chunks_exact_mut(2 * m).zip(x) {
        let (sin_part, cos_part) = row.split_at_mut(m);
        for ((s, c), &bj) in sin_part.iter_mut().zip(cos_part.iter_mut()).zip(b) {
            let phase = TAU * f64::from(xi) * f64::from(bj);
            let (sv, cv) = phase.sin_cos();
            *s = sv as f32;
            *c = cv as f32;
        }
    }
    Ok(())
}

/// Fourier features of `x` (`[N]`) with frequencies `b` (`[M]`), returned row-major `[N, 2M]`.
pub fn fourier_features(x: &[f32], b: &[f32]) -> Result<Vec<f32>> {
    let mut out = vec![0.0; x.len() * 2 * b.len()];
    fourier_features_into(x, b, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn known_values() {
        let out = fourier_features(&[0.0, 0.25], &[1.0]).unwrap();
        // x = 0: sin 0 = 0, cos 0 = 1. x = 0.25, b = 1: phase pi/2.
        assert_eq!(out.len(), 4);
        assert!((out[0] - 0.0).abs() < 1e-7 && (out[1] - 1.0).abs() < 1e-7);
        assert!((out[2] - 1.0).abs() < 1e-7 && out[3].abs() < 1e-7);
    }

    #[test]
    fn layout_is_sin_block_then_cos_block() {
        let b = [0.5, 2.0, -1.0];
        let out = fourier_features(&[0.3], &b).unwrap();
        for (j, &bj) in b.iter().enumerate() {
            let phase = TAU * 0.3f32 as f64 * bj as f64;
            assert!((out[j] as f64 - phase.sin()).abs() < 1e-6);
            assert!((out[3 + j] as f64 - phase.cos()).abs() < 1e-6);
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert!(matches!(
            fourier_features(&[f32::NAN], &[1.0]),
            Err(CoreError::NonFinite { arg: "x", index: 0 })
        ));
        assert!(matches!(
            fourier_features(&[0.0], &[1.0, f32::INFINITY]),
            Err(CoreError::NonFinite { arg: "b", index: 1 })
        ));
        assert!(matches!(
            fourier_features(&[0.0], &[]),
            Err(CoreError::Value { arg: "b", .. })
        ));
        let mut out = [0.0; 3];
        assert!(fourier_features_into(&[0.0], &[1.0], &mut out).is_err());
    }

    #[test]
    fn empty_x_gives_empty_output() {
        assert!(fourier_features(&[], &[1.0, 2.0]).unwrap().is_empty());
    }

    proptest! {
        #[test]
        fn sin_cos_pairs_have_unit_norm(
            x in prop::collection::vec(-10.0f32..10.0, 1..8),
            b in prop::collection::vec(-30.0f32..30.0, 1..16),
        ) {
            let m = b.len();
            let out = fourier_features(&x, &b).unwrap();
            prop_assert_eq!(out.len(), x.len() * 2 * m);
            for row in out.chunks_exact(2 * m) {
                for j in 0..m {
                    let n = row[j] * row[j] + row[m + j] * row[m + j];
                    prop_assert!((n - 1.0).abs() < 1e-5);
                }
            }
        }

        #[test]
        fn features_are_odd_and_even_in_x(x in -5.0f32..5.0, b in prop::collection::vec(-8.0f32..8.0, 1..6)) {
            let m = b.len();
            let pos = fourier_features(&[x], &b).unwrap();
            let neg = fourier_features(&[-x], &b).unwrap();
            for j in 0..m {
                prop_assert!((pos[j] + neg[j]).abs() < 1e-5);
                prop_assert!((pos[m + j] - neg[m + j]).abs() < 1e-5);
            }
        }
    }
}
