//! Gaussian Fourier features of scalar times (docs/design.md section 2).
//!
//! `FF(s) = [sin(2 pi s B), cos(2 pi s B)]`, with a fixed frequency vector `B ~ N(0, sigma^2)`
//! drawn once at model init and saved with the model. The policy embeds the flow time `t`, the
//! flow-time gap `h = t - r` and the normalised control horizon `T / T_max` this way.

use crate::error::{check_finite, CoreError, Result};
use std::f64::consts::TAU;

/// `(sin(2 pi turns), cos(2 pi turns))` for any finite `turns`, to about 1e-15 absolute error.
///
/// The phase is reduced exactly in turns (`turns - q / 4`, `q` the nearest quarter turn), so the
/// remaining angle lies in `[-pi/4, pi/4]` where short Taylor polynomials are exact to f64
/// rounding; the quadrant then rotates the pair. Branch-free, so loops over it vectorise.
#[inline(always)]
fn sin_cos_turns(turns: f64) -> (f64, f64) {
    // Nearest integer by the 1.5 * 2^52 trick: exact (ties to even) for |v| < 2^51. Only plain
    // float arithmetic and selects below (no libm `round`/`floor`, no float -> int casts), so
    // the loop over it vectorises on baseline x86-64.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let nearest = |v: f64| (v + MAGIC) - MAGIC;
    // |turns| >= 2^48 carries no fractional information in f64 anyway: treat as a whole turn.
    let turns = if turns.abs() < 2.8e14 { turns } else { 0.0 };
    let q = nearest(turns * 4.0); // nearest quarter turn
    let theta = TAU * (turns - q * 0.25); // in [-pi/4, pi/4]
    let t2 = theta * theta;
    // sin: x - x^3/3! + ... - x^11/11!;  cos: 1 - x^2/2! + ... + x^12/12!
    let s = theta
        * (1.0
            + t2 * (-1.0 / 6.0
                + t2 * (1.0 / 120.0
                    + t2 * (-1.0 / 5040.0 + t2 * (1.0 / 362_880.0 + t2 * (-1.0 / 39_916_800.0))))));
    let c = 1.0
        + t2 * (-0.5
            + t2 * (1.0 / 24.0
                + t2 * (-1.0 / 720.0
                    + t2 * (1.0 / 40_320.0
                        + t2 * (-1.0 / 3_628_800.0 + t2 * (1.0 / 479_001_600.0))))));
    // Quadrant m = q mod 4 in {0, 1, 2, 3}; q / 4 has fractional part 0, 1/4, 1/2 or 3/4, so
    // nearest(q / 4 - 3/8) is its floor. Rotate: 0: (s, c), 1: (c, -s), 2: (-s, -c), 3: (-c, s).
    let m = q - 4.0 * nearest(q * 0.25 - 0.375);
    let odd = m == 1.0 || m == 3.0;
    let (sv, cv) = if odd { (c, s) } else { (s, c) };
    let sin_sign = if m >= 2.0 { -1.0 } else { 1.0 };
    let cos_sign = if m == 1.0 || m == 2.0 { -1.0 } else { 1.0 };
    (sin_sign * sv, cos_sign * cv)
}

/// Writes the Fourier features of every `x[i]` into `out` (row-major, shape `[N, 2M]`).
///
/// Row `i` is `[sin(2 pi x_i b_0), ..., sin(2 pi x_i b_{M-1}), cos(2 pi x_i b_0), ..., cos(...)]`.
/// The phase is computed in `f64` and the result rounded to `f32`, so it matches an `f64`
/// reference to `f32` precision.
pub fn fourier_features_into(x: &[f32], b: &[f32], out: &mut [f32]) -> Result<()> {
    check_finite("x", x)?;
    check_finite("b", b)?;
    if b.is_empty() {
        return Err(CoreError::value("b", "needs at least one frequency"));
    }
    let m = b.len();
    crate::error::check_size("x", x.len(), 2, m)?;
    if out.len() != x.len() * 2 * m {
        return Err(CoreError::Shape {
            arg: "out",
            expected: format!("({}, {}) = {} elements", x.len(), 2 * m, x.len() * 2 * m),
            got: format!("{} elements", out.len()),
        });
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { features_avx2(x, b, out) };
            return Ok(());
        }
    }
    features_kernel(x, b, out);
    Ok(())
}

#[inline(always)]
fn features_kernel(x: &[f32], b: &[f32], out: &mut [f32]) {
    let m = b.len();
    for (row, &xi) in out.chunks_exact_mut(2 * m).zip(x) {
        let (sin_part, cos_part) = row.split_at_mut(m);
        let xi = f64::from(xi);
        for ((s, c), &bj) in sin_part.iter_mut().zip(cos_part.iter_mut()).zip(b) {
            let (sv, cv) = sin_cos_turns(xi * f64::from(bj));
            *s = sv as f32;
            *c = cv as f32;
        }
    }
}

/// The same kernel compiled for AVX2 + FMA (4 lanes of f64), chosen at run time, so the wheel
/// stays portable to baseline x86-64.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn features_avx2(x: &[f32], b: &[f32], out: &mut [f32]) {
    features_kernel(x, b, out)
}

/// Fourier features of `x` (`[N]`) with frequencies `b` (`[M]`), returned row-major `[N, 2M]`.
pub fn fourier_features(x: &[f32], b: &[f32]) -> Result<Vec<f32>> {
    crate::error::check_size("x", x.len(), 2, b.len())?;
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

    #[test]
    fn reduced_sin_cos_matches_libm() {
        let mut worst = 0.0f64;
        for i in -200_000..200_000 {
            let turns = i as f64 * 1.37e-4 + (i as f64).sin() * 1e-3; // irregular, up to ~27 turns
            let (s, c) = sin_cos_turns(turns);
            let (rs, rc) = (TAU * turns).sin_cos();
            worst = worst.max((s - rs).abs()).max((c - rc).abs());
        }
        // libm itself loses ~1e-11 forming 2 pi turns for ~27 turns; the reduction does not.
        assert!(worst < 1e-10, "worst error {worst}");
    }

    #[test]
    fn portable_and_dispatched_kernels_agree() {
        let x: Vec<f32> = (0..97).map(|i| i as f32 * 0.0173 - 0.4).collect();
        let b: Vec<f32> = (0..33).map(|j| (j as f32 * 0.7).sin() * 20.0).collect();
        let mut portable = vec![0.0f32; x.len() * 2 * b.len()];
        features_kernel(&x, &b, &mut portable);
        let dispatched = fourier_features(&x, &b).unwrap();
        for (p, d) in portable.iter().zip(&dispatched) {
            assert!((p - d).abs() <= 1e-7, "{p} vs {d}");
        }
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
