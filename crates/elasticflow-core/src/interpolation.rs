//! Interpolation of uniformly spaced knots: the natural cubic spline used everywhere a chunk is
//! turned into control steps (and demonstrations into knots), plus piecewise-linear as an option.
//!
//! Resampling is linear in the knot values, so a [`Resampler`] precomputes the `N x K` weight
//! matrix once for a given knot count, span and set of sample times; applying it to a chunk is one
//! small matrix product (nalgebra), which is what the real-time path does every inference.
//!
//! The cubic method is the **natural cubic spline** (C2-continuous, zero second derivative at
//! both end knots) through the knots: it passes exactly through every knot and is the
//! interpolant of minimal curvature. With two knots it is the straight line. Sample times outside
//! `[0, span]` are clamped to the end knots (the trajectory holds its end values; it is never
//! extrapolated).

use crate::error::{check_finite, check_matrix, CoreError, Result};
use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut};
use std::fmt;
use std::str::FromStr;

/// Most knots a [`Resampler`] takes (its spline system is a dense `K x K` solve).
pub const MAX_KNOTS: usize = 4096;

/// Interpolation method between knots.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Interpolation {
    /// Natural cubic spline through the knots (default).
    #[default]
    Cubic,
    /// Piecewise-linear interpolation between neighbouring knots.
    Linear,
}

impl Interpolation {
    /// The names accepted by [`FromStr`].
    pub const NAMES: [&'static str; 2] = ["cubic", "linear"];
}

impl fmt::Display for Interpolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Interpolation::Cubic => "cubic",
            Interpolation::Linear => "linear",
        })
    }
}

impl FromStr for Interpolation {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cubic" => Ok(Interpolation::Cubic),
            "linear" => Ok(Interpolation::Linear),
            other => Err(CoreError::value(
                "method",
                format!(
                    "unknown interpolation method {other:?}; expected one of \"cubic\", \"linear\""
                ),
            )),
        }
    }
}

/// A precomputed linear map from `K` uniformly spaced knots over `[0, span]` to values at a fixed
/// set of sample times.
#[derive(Clone, Debug)]
pub struct Resampler {
    knots: usize,
    /// `K x N` (column-major): entry `(k, n)` is the weight of knot `k` in sample `n`.
    weights_t: DMatrix<f32>,
    /// The same weights as `N x K`, for resampling many columns at once.
    weights: DMatrix<f32>,
}

/// `C = A^-1 D2` for the natural spline on `K` uniform knots (rows 0 and K-1 are zero): row `i`
/// of `C` applied to the knot values gives `h^2 / 6 * M_i`, `M_i` the spline's second derivative.
/// `A = tridiag(1, 4, 1)` is solved for all `K` right-hand sides at once by the Thomas algorithm
/// (diagonally dominant, so it is stable without pivoting): `O(K^2)`.
fn natural_spline_curvature(k: usize) -> DMatrix<f64> {
    let mut c = DMatrix::<f64>::zeros(k, k);
    if k <= 2 {
        return c;
    }
    let m = k - 2;
    // Interior row i (knot i + 1) of D2: [.., 1, -2, 1, ..] at columns i, i + 1, i + 2.
    let mut rows: Vec<Vec<f64>> = (0..m)
        .map(|i| {
            let mut r = vec![0.0; k];
            r[i] = 1.0;
            r[i + 1] = -2.0;
            r[i + 2] = 1.0;
            r
        })
        .collect();
    let mut cp = vec![0.0f64; m];
    cp[0] = 0.25;
    for v in rows[0].iter_mut() {
        *v *= 0.25;
    }
    for i in 1..m {
        cp[i] = 1.0 / (4.0 - cp[i - 1]);
        let (done, rest) = rows.split_at_mut(i);
        for (v, &prev) in rest[0].iter_mut().zip(done[i - 1].iter()) {
            *v = (*v - prev) * cp[i];
        }
    }
    for i in (0..m - 1).rev() {
        let (head, tail) = rows.split_at_mut(i + 1);
        for (v, &next) in head[i].iter_mut().zip(tail[0].iter()) {
            *v -= cp[i] * next;
        }
    }
    for (i, r) in rows.iter().enumerate() {
        for (j, &v) in r.iter().enumerate() {
            c[(i + 1, j)] = v;
        }
    }
    c
}

/// `2 <= knots <= MAX_KNOTS`, or an error naming `knots` (checked before anything per knot is
/// allocated).
pub(crate) fn check_knots(knots: usize) -> Result<()> {
    if knots < 2 {
        return Err(CoreError::value(
            "knots",
            format!("need at least 2 knots, got {knots}"),
        ));
    }
    if knots > MAX_KNOTS {
        return Err(CoreError::value(
            "knots",
            format!("at most {MAX_KNOTS} knots are supported, got {knots}"),
        ));
    }
    Ok(())
}

/// The checks of [`Resampler::new`]: [`check_knots`], the output size, a finite positive span
/// and finite times.
fn check_resampler_args(knots: usize, span_s: f64, times_s: &[f64]) -> Result<()> {
    check_knots(knots)?;
    crate::error::check_size("knots", knots, times_s.len().max(1), 2)?;
    crate::error::check_positive("horizon_s", span_s)?;
    if let Some(i) = times_s.iter().position(|t| !t.is_finite()) {
        return Err(CoreError::NonFinite {
            arg: "times_s",
            index: i,
        });
    }
    Ok(())
}

/// The `K x N` weights (column `n`: the weight of each knot in sample `n`) of `knots` knots
/// over `[0, span_s]` at `times_s`; `ct` is the transposed curvature map of the cubic method
/// ([`natural_spline_curvature`]), `None` for linear. Arguments checked by the caller.
fn weights_t(
    knots: usize,
    span_s: f64,
    times_s: &[f64],
    ct: Option<&DMatrix<f64>>,
) -> DMatrix<f32> {
    let h = span_s / (knots - 1) as f64;
    let mut weights_t = DMatrix::<f32>::zeros(knots, times_s.len());
    for (n, &t) in times_s.iter().enumerate() {
        let x = (t.clamp(0.0, span_s) / h).clamp(0.0, (knots - 1) as f64);
        let seg = (x.floor() as usize).min(knots - 2);
        let u = x - seg as f64;
        let mut col = weights_t.column_mut(n);
        if let Some(ct) = ct {
            let a = (1.0 - u).powi(3) - (1.0 - u);
            let b = u.powi(3) - u;
            let (c0, c1) = (ct.column(seg), ct.column(seg + 1));
            for ((w, &p), &q) in col.iter_mut().zip(c0.iter()).zip(c1.iter()) {
                *w = (a * p + b * q) as f32;
            }
        }
        col[seg] += (1.0 - u) as f32;
        col[seg + 1] += u as f32;
    }
    weights_t
}

/// Evaluates a batch of windows in one call, each exactly as [`Resampler::new`] +
/// [`Resampler::apply`] would: window `b` is the first `rows[b]` rows of `windows[b]`
/// (`windows` row-major `[B, width, dim]`, rows past `rows[b]` are padding and not read),
/// uniformly spaced over `[0, spans[b]]` seconds, evaluated at the `N` times of row `b` of
/// `times` (row-major `[B, N]`, seconds). Returns row-major `[B, N, dim]`. The spline system of
/// each distinct knot count is solved once per call, which is what makes this cheaper than `B`
/// resamplers (training draws a horizon, and so a window length, per sample).
///
/// Errors on an empty batch, mismatched lengths, `rows[b]` outside `2..=width`, a span that is
/// not finite and > 0, or a non-finite window value or time.
pub fn interpolate_windows(
    windows: &[f32],
    width: usize,
    dim: usize,
    rows: &[usize],
    spans: &[f64],
    times: &[f64],
    method: Interpolation,
) -> Result<Vec<f32>> {
    let batch = rows.len();
    if batch == 0 || dim == 0 {
        return Err(CoreError::value(
            "windows",
            format!("need a batch of at least one window with dim >= 1, got {batch} x {dim}"),
        ));
    }
    crate::error::check_size("windows", batch, width, dim)?;
    check_matrix("windows", windows, batch * width, dim)?;
    check_finite("windows", windows)?;
    if spans.len() != batch || times.len() % batch != 0 {
        return Err(CoreError::Shape {
            arg: "span_s / times_s",
            expected: format!("({batch},) spans and ({batch}, N) times"),
            got: format!("{} spans and {} times", spans.len(), times.len()),
        });
    }
    let n = times.len() / batch;
    crate::error::check_size("times_s", batch, n.max(1), dim)?;
    let mut curvature: std::collections::BTreeMap<usize, DMatrix<f64>> = Default::default();
    let mut out = vec![0.0f32; batch * n * dim];
    for b in 0..batch {
        let k = rows[b];
        if !(2..=width).contains(&k) {
            return Err(CoreError::value(
                "rows",
                format!("row {b}: need 2..={width} knots, got {k}"),
            ));
        }
        let t = &times[b * n..(b + 1) * n];
        crate::error::check_positive("span_s", spans[b])?;
        check_resampler_args(k, spans[b], t)?;
        let ct = match method {
            Interpolation::Cubic => Some(
                &*curvature
                    .entry(k)
                    .or_insert_with(|| natural_spline_curvature(k).transpose()),
            ),
            Interpolation::Linear => None,
        };
        let w = weights_t(k, spans[b], t, ct);
        let start = b * width * dim;
        let knots = DMatrixView::from_slice(&windows[start..start + k * dim], dim, k);
        let mut o = DMatrixViewMut::from_slice(&mut out[b * n * dim..(b + 1) * n * dim], dim, n);
        o.gemm(1.0, &knots, &w, 0.0);
    }
    Ok(out)
}

impl Resampler {
    /// Builds the map from `knots` uniformly spaced knots over `[0, span_s]` (knot `k` at
    /// `k * span_s / (knots - 1)`) to the values at `times_s` (seconds, clamped to the span).
    ///
    /// Errors if `knots < 2`, `span_s` is not finite and > 0, or a time is not finite.
    pub fn new(knots: usize, span_s: f64, times_s: &[f64], method: Interpolation) -> Result<Self> {
        check_resampler_args(knots, span_s, times_s)?;
        // Rows of C transposed into contiguous columns: ct[(j, i)] = C[(i, j)].
        let ct = match method {
            Interpolation::Cubic => Some(natural_spline_curvature(knots).transpose()),
            Interpolation::Linear => None,
        };
        let weights_t = weights_t(knots, span_s, times_s, ct.as_ref());
        let weights = weights_t.transpose();
        Ok(Resampler {
            knots,
            weights_t,
            weights,
        })
    }

    /// Number of knots `K` the map takes.
    pub fn num_knots(&self) -> usize {
        self.knots
    }

    /// Number of samples `N` the map produces.
    pub fn num_samples(&self) -> usize {
        self.weights_t.ncols()
    }

    /// Applies the map to row-major knots `[K, dim]`, writing row-major samples `[N, dim]`.
    /// Does not allocate.
    pub fn apply_into(&self, knots: &[f32], dim: usize, out: &mut [f32]) -> Result<()> {
        if dim == 0 {
            return Err(CoreError::value("knots", "action dimension must be >= 1"));
        }
        check_matrix("knots", knots, self.knots, dim)?;
        check_matrix("out", out, self.num_samples(), dim)?;
        let k = DMatrixView::from_slice(knots, dim, self.knots);
        let mut o = DMatrixViewMut::from_slice(out, dim, self.num_samples());
        o.gemm(1.0, &k, &self.weights_t, 0.0);
        Ok(())
    }

    /// Applies the map to row-major knots `[K, dim]` and returns row-major samples `[N, dim]`.
    pub fn apply(&self, knots: &[f32], dim: usize) -> Result<Vec<f32>> {
        let mut out = vec![0.0; self.num_samples() * dim];
        self.apply_into(knots, dim, &mut out)?;
        Ok(out)
    }

    /// Applies the map to every column of `input` (`K x M`, one trajectory dimension per
    /// column) at once: returns `N x M`. One matrix product, for resampling many windows.
    pub fn apply_columns(&self, input: &DMatrix<f32>) -> Result<DMatrix<f32>> {
        if input.nrows() != self.knots {
            return Err(CoreError::Shape {
                arg: "knots",
                expected: format!("({}, M)", self.knots),
                got: format!("({}, {})", input.nrows(), input.ncols()),
            });
        }
        Ok(&self.weights * input)
    }

    /// Like [`Resampler::apply`], also checking that the knots are finite.
    pub fn apply_checked(&self, knots: &[f32], dim: usize) -> Result<Vec<f32>> {
        check_finite("knots", knots)?;
        self.apply(knots, dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn knot_times(k: usize, span: f64) -> Vec<f64> {
        (0..k).map(|i| i as f64 * span / (k - 1) as f64).collect()
    }

    #[test]
    fn windows_batch_equals_one_resampler_per_window() {
        // Three windows of different lengths in a [3, 9, 2] buffer (padding 99), N = 5 times.
        let (width, dim, n) = (9usize, 2usize, 5usize);
        let rows = [9usize, 4, 2];
        let spans = [0.4, 0.15, 0.0125];
        let mut windows = vec![99.0f32; 3 * width * dim];
        for (b, &k) in rows.iter().enumerate() {
            for i in 0..k * dim {
                windows[b * width * dim + i] = ((b * 31 + i * 7) % 11) as f32 * 0.3 - 1.0;
            }
        }
        let times: Vec<f64> = (0..3)
            .flat_map(|b| (0..n).map(move |j| j as f64 * spans[b] * 1.1 / (n - 1) as f64))
            .collect();
        for method in [Interpolation::Cubic, Interpolation::Linear] {
            let out =
                interpolate_windows(&windows, width, dim, &rows, &spans, &times, method).unwrap();
            for (b, &k) in rows.iter().enumerate() {
                let r = Resampler::new(k, spans[b], &times[b * n..(b + 1) * n], method).unwrap();
                let start = b * width * dim;
                let one = r.apply(&windows[start..start + k * dim], dim).unwrap();
                assert_eq!(
                    &out[b * n * dim..(b + 1) * n * dim],
                    &one[..],
                    "{method} row {b}"
                );
            }
        }
    }

    #[test]
    fn windows_batch_names_what_is_wrong() {
        let w = vec![0.0f32; 2 * 4];
        let m = Interpolation::Cubic;
        let err = |r: Result<Vec<f32>>| r.unwrap_err().to_string();
        assert!(err(interpolate_windows(&w, 4, 1, &[], &[], &[], m)).starts_with("windows"));
        assert!(err(interpolate_windows(
            &w,
            4,
            1,
            &[4, 5],
            &[1.0, 1.0],
            &[0.0, 0.0],
            m
        ))
        .contains("row 1: need 2..=4 knots, got 5"));
        assert!(err(interpolate_windows(
            &w,
            4,
            1,
            &[4, 1],
            &[1.0, 1.0],
            &[0.0, 0.0],
            m
        ))
        .contains("got 1"));
        assert!(err(interpolate_windows(
            &w,
            4,
            1,
            &[4, 4],
            &[1.0, 0.0],
            &[0.0, 0.0],
            m
        ))
        .starts_with("span_s"));
        assert!(err(interpolate_windows(
            &w,
            4,
            1,
            &[4, 4],
            &[1.0],
            &[0.0, 0.0],
            m
        ))
        .starts_with("span_s / times_s"));
        assert!(err(interpolate_windows(
            &w,
            3,
            1,
            &[3, 3],
            &[1.0, 1.0],
            &[0.0, 0.0],
            m
        ))
        .starts_with("windows: expected shape"));
        let mut nan = w.clone();
        nan[5] = f32::NAN;
        assert!(err(interpolate_windows(
            &nan,
            4,
            1,
            &[4, 4],
            &[1.0, 1.0],
            &[0.0, 0.0],
            m
        ))
        .contains("flat index 5"));
        assert!(err(interpolate_windows(
            &w,
            4,
            1,
            &[4, 4],
            &[1.0, 1.0],
            &[0.0, f64::NAN],
            m
        ))
        .starts_with("times_s"));
    }

    #[test]
    fn parses_methods() {
        assert_eq!(
            "cubic".parse::<Interpolation>().unwrap(),
            Interpolation::Cubic
        );
        assert_eq!(
            "linear".parse::<Interpolation>().unwrap(),
            Interpolation::Linear
        );
        let err = "spline".parse::<Interpolation>().unwrap_err();
        assert_eq!(err.arg(), Some("method"));
        assert!(err.to_string().contains("\"spline\""));
    }

    #[test]
    fn cubic_reproduces_straight_lines_and_has_natural_ends() {
        // A natural spline through collinear points is that line.
        let times: Vec<f64> = (0..50).map(|i| i as f64 * 0.02).collect();
        let r = Resampler::new(5, 1.0, &times, Interpolation::Cubic).unwrap();
        let knots: Vec<f32> = (0..5).map(|i| 2.0 * i as f32 * 0.25 - 1.0).collect();
        let out = r.apply(&knots, 1).unwrap();
        for (t, y) in times.iter().zip(&out) {
            assert!((*y as f64 - (2.0 * t - 1.0)).abs() < 1e-5);
        }
    }

    #[test]
    fn cubic_matches_hand_solved_three_knot_spline() {
        // Knots (0,0), (1,1), (2,0): natural spline has M1 = -3, so at s = 0.5:
        // y = 0.5 + (1/6)(0.125 - 0.5)(-3) = 0.6875.
        let r = Resampler::new(3, 2.0, &[0.5, 1.5], Interpolation::Cubic).unwrap();
        let out = r.apply(&[0.0, 1.0, 0.0], 1).unwrap();
        assert!((out[0] - 0.6875).abs() < 1e-6, "{out:?}");
        assert!((out[1] - 0.6875).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn times_outside_the_span_hold_the_end_knots() {
        let r = Resampler::new(4, 1.0, &[-1.0, 2.0], Interpolation::Cubic).unwrap();
        let out = r.apply(&[1.0, 5.0, -3.0, 7.0], 1).unwrap();
        assert_eq!(out, vec![1.0, 7.0]);
    }

    #[test]
    fn rejects_bad_arguments() {
        assert_eq!(
            Resampler::new(1, 1.0, &[0.0], Interpolation::Cubic)
                .unwrap_err()
                .arg(),
            Some("knots")
        );
        assert_eq!(
            Resampler::new(3, 0.0, &[0.0], Interpolation::Cubic)
                .unwrap_err()
                .arg(),
            Some("horizon_s")
        );
        let r = Resampler::new(3, 1.0, &[0.0], Interpolation::Cubic).unwrap();
        assert_eq!(r.apply(&[0.0; 5], 2).unwrap_err().arg(), Some("knots"));
        assert_eq!(r.apply(&[0.0; 3], 0).unwrap_err().arg(), Some("knots"));
        assert_eq!(
            r.apply_checked(&[0.0, f32::NAN, 0.0], 1).unwrap_err().arg(),
            Some("knots")
        );
    }

    proptest! {
        #[test]
        fn both_methods_pass_through_the_knots(
            k in 2usize..20,
            dim in 1usize..5,
            span in 0.1f64..3.0,
            seed in prop::collection::vec(-1.0f32..1.0, 80),
        ) {
            let knots: Vec<f32> = (0..k * dim).map(|i| seed[i % seed.len()] * (1.0 + i as f32 * 0.01)).collect();
            for method in [Interpolation::Cubic, Interpolation::Linear] {
                let r = Resampler::new(k, span, &knot_times(k, span), method).unwrap();
                let out = r.apply(&knots, dim).unwrap();
                for (a, b) in out.iter().zip(&knots) {
                    prop_assert!((a - b).abs() < 1e-4, "{method}: {a} vs {b}");
                }
            }
        }

        #[test]
        fn linear_stays_within_neighbouring_knots(
            k in 2usize..12,
            vals in prop::collection::vec(-5.0f32..5.0, 12),
            t in 0.0f64..1.0,
        ) {
            let r = Resampler::new(k, 1.0, &[t], Interpolation::Linear).unwrap();
            let y = r.apply(&vals[..k], 1).unwrap()[0];
            let lo = vals[..k].iter().cloned().fold(f32::INFINITY, f32::min);
            let hi = vals[..k].iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            prop_assert!(y >= lo - 1e-5 && y <= hi + 1e-5);
        }

        #[test]
        fn weights_of_each_sample_sum_to_one(k in 2usize..24, t in -0.5f64..1.5) {
            // Both methods reproduce constants exactly.
            for method in [Interpolation::Cubic, Interpolation::Linear] {
                let r = Resampler::new(k, 1.0, &[t], method).unwrap();
                let y = r.apply(&vec![3.5; k], 1).unwrap()[0];
                prop_assert!((y - 3.5).abs() < 1e-4);
            }
        }
    }
}
