//! The jerk metric (docs/design.md section 7, paper sec. 5), shared by the runner, the benchmarks and
//! the evaluation:
//!
//! `J = 1/(T-3) * sum_{i=0}^{T-4} ||x_{i+3} - 3 x_{i+2} + 3 x_{i+1} - x_i||^2 / dt^6`
//!
//! over a sequence of `T >= 4` samples `x_i` (e.g. executed actions) taken every `dt` seconds.
//! Units: (signal unit)^2 / s^6. Accumulation is in `f64`.

use crate::error::{check_finite, check_matrix, check_positive, CoreError, Result};

#[inline]
fn third_difference_sq(x0: &[f32], x1: &[f32], x2: &[f32], x3: &[f32]) -> f64 {
    x0.iter()
        .zip(x1)
        .zip(x2)
        .zip(x3)
        .map(|(((&a, &b), &c), &d)| {
            let d3 = f64::from(d) - 3.0 * f64::from(c) + 3.0 * f64::from(b) - f64::from(a);
            d3 * d3
        })
        .sum()
}

/// Mean squared jerk of a row-major trajectory `[len, dim]` sampled every `dt` seconds.
/// Errors if `len < 4`, `dim == 0`, `dt` is not finite and > 0, or the trajectory is not finite.
pub fn jerk(traj: &[f32], len: usize, dim: usize, dt: f64) -> Result<f64> {
    if dim == 0 {
        return Err(CoreError::value("traj", "dimension must be >= 1"));
    }
    check_matrix("traj", traj, len, dim)?;
    if len < 4 {
        return Err(CoreError::value(
            "traj",
            format!("needs at least 4 samples for a third difference, got {len}"),
        ));
    }
    check_positive("dt", dt)?;
    check_finite("traj", traj)?;
    let rows: Vec<&[f32]> = traj.chunks_exact(dim).collect();
    let sum: f64 = rows
        .windows(4)
        .map(|w| third_difference_sq(w[0], w[1], w[2], w[3]))
        .sum();
    Ok(sum / (len - 3) as f64 / dt.powi(6))
}

/// Streaming form of [`jerk`] for the control loop: `push` one sample per tick, read `value`
/// at any time. Keeps the last three samples in a fixed buffer; `push` does not allocate.
#[derive(Clone, Debug)]
pub struct JerkAccumulator {
    dim: usize,
    dt: f64,
    /// Last three samples, oldest first, row-major `[3, dim]`.
    history: Vec<f32>,
    seen: u64,
    sum: f64,
}

impl JerkAccumulator {
    /// A new accumulator for `dim`-dimensional samples every `dt` seconds.
    pub fn new(dim: usize, dt: f64) -> Result<Self> {
        if dim == 0 {
            return Err(CoreError::value("dim", "must be >= 1"));
        }
        crate::error::check_size("dim", dim, 3, 1)?;
        check_positive("dt", dt)?;
        Ok(JerkAccumulator {
            dim,
            dt,
            history: vec![0.0; 3 * dim],
            seen: 0,
            sum: 0.0,
        })
    }

    /// Adds one sample. Errors (and records nothing) on a wrong length or a non-finite value.
    pub fn push(&mut self, x: &[f32]) -> Result<()> {
        crate::error::check_len("x", x, self.dim)?;
        check_finite("x", x)?;
        let d = self.dim;
        if self.seen >= 3 {
            let (h0, rest) = self.history.split_at(d);
            let (h1, h2) = rest.split_at(d);
            self.sum += third_difference_sq(h0, h1, h2, x);
        }
        self.history.copy_within(d.., 0);
        self.history[2 * d..].copy_from_slice(x);
        self.seen += 1;
        Ok(())
    }

    /// The jerk of everything pushed so far, `None` before four samples.
    pub fn value(&self) -> Option<f64> {
        (self.seen >= 4).then(|| self.sum / (self.seen - 3) as f64 / self.dt.powi(6))
    }

    /// Number of samples pushed.
    pub fn count(&self) -> u64 {
        self.seen
    }

    /// Sample dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Sample period in seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Forgets every sample.
    pub fn reset(&mut self) {
        self.seen = 0;
        self.sum = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn cubic_motion_has_constant_jerk() {
        // x(t) = t^3: third derivative 6, so J = 36 exactly (finite differences are exact).
        let dt = 0.01;
        let traj: Vec<f32> = (0..50).map(|i| ((i as f64 * dt).powi(3)) as f32).collect();
        let j = jerk(&traj, 50, 1, dt).unwrap();
        assert!((j - 36.0).abs() / 36.0 < 2e-2, "{j}");
    }

    #[test]
    fn hand_computed_value() {
        // One window: d3 = 1 - 0 + 0 - 0 = 1 in dim 0, d3 = 0 in dim 1, dt = 1.
        let traj = [0.0, 2.0, 0.0, 2.0, 0.0, 2.0, 1.0, 2.0];
        assert_eq!(jerk(&traj, 4, 2, 1.0).unwrap(), 1.0);
        // dt = 0.5 scales by 1 / 0.5^6 = 64.
        assert_eq!(jerk(&traj, 4, 2, 0.5).unwrap(), 64.0);
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(jerk(&[0.0; 3], 3, 1, 0.1).unwrap_err().arg(), Some("traj"));
        assert_eq!(jerk(&[0.0; 8], 4, 2, 0.0).unwrap_err().arg(), Some("dt"));
        assert_eq!(jerk(&[0.0; 8], 4, 3, 0.1).unwrap_err().arg(), Some("traj"));
        let mut t = [0.0f32; 8];
        t[5] = f32::INFINITY;
        assert!(matches!(
            jerk(&t, 4, 2, 0.1),
            Err(CoreError::NonFinite {
                arg: "traj",
                index: 5
            })
        ));
        let mut acc = JerkAccumulator::new(2, 0.1).unwrap();
        assert_eq!(acc.push(&[0.0]).unwrap_err().arg(), Some("x"));
        assert_eq!(acc.push(&[f32::NAN, 0.0]).unwrap_err().arg(), Some("x"));
        assert_eq!(acc.count(), 0);
        assert!(JerkAccumulator::new(0, 0.1).is_err());
        assert!(JerkAccumulator::new(1, f64::NAN).is_err());
    }

    proptest! {
        #[test]
        fn streaming_equals_batch(
            dim in 1usize..5,
            len in 4usize..60,
            dt in 0.001f64..0.1,
            vals in prop::collection::vec(-2.0f32..2.0, 300),
        ) {
            let traj: Vec<f32> = (0..len * dim).map(|i| vals[i % vals.len()]).collect();
            let batch = jerk(&traj, len, dim, dt).unwrap();
            let mut acc = JerkAccumulator::new(dim, dt).unwrap();
            for (i, row) in traj.chunks_exact(dim).enumerate() {
                prop_assert_eq!(acc.value().is_some(), i >= 4);
                acc.push(row).unwrap();
            }
            let s = acc.value().unwrap();
            prop_assert!((s - batch).abs() <= 1e-9 * batch.abs().max(1.0));
        }

        #[test]
        fn quadratics_have_zero_jerk_and_offsets_do_not_matter(
            a in -3.0f64..3.0, b in -3.0f64..3.0, c in -3.0f64..3.0, len in 4usize..40,
        ) {
            let dt = 0.05;
            let traj: Vec<f32> = (0..len).map(|i| { let t = i as f64 * dt; (a * t * t + b * t + c) as f32 }).collect();
            let j = jerk(&traj, len, 1, dt).unwrap();
            // Only f32 rounding of the samples remains: |d3| <= 8 ulp-ish of the magnitude.
            let bound = (8.0 * 4.0 * f32::EPSILON as f64 * 20.0).powi(2) / dt.powi(6);
            prop_assert!(j <= bound, "{}", j);
        }
    }
}
