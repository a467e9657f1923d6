//! Elastic control horizons (docs/design.md section 4): turning a chunk of `K` knots over a horizon
//! `T` into control steps, and labelling demonstrations with the longest horizon they allow.
//!
//! A chunk is a trajectory `a(s)`, `s in [0, T]`, given by `K` knots at `s_k = k T / (K - 1)`.
//! At a control rate `f` it is executed as `N = round(T f)` steps at `start_s + i / f`.

use crate::error::{
    check_finite, check_finite_scalar, check_matrix, check_positive, CoreError, Result,
};
use crate::interpolation::{check_knots, Interpolation, Resampler};
use nalgebra::DMatrix;

/// Elements per block of windows in [`horizon_labels`] (bounds its memory to a few MB).
const LABEL_BLOCK_ELEMS: usize = 1 << 20;

/// Most control (or demonstration) steps one horizon may cover.
pub const MAX_STEPS: usize = 1_000_000;

/// Number of control steps `N = round(horizon_s * control_hz)` a horizon covers; errors unless
/// both are finite and > 0 and `N >= 1`.
pub fn num_control_steps(horizon_s: f64, control_hz: f64) -> Result<usize> {
    check_positive("horizon_s", horizon_s)?;
    check_positive("control_hz", control_hz)?;
    let n = (horizon_s * control_hz).round();
    if n < 1.0 {
        return Err(CoreError::value(
            "horizon_s",
            format!("horizon {horizon_s} s at {control_hz} Hz is shorter than one control step"),
        ));
    }
    if n > MAX_STEPS as f64 {
        return Err(CoreError::value(
            "horizon_s",
            format!(
                "horizon {horizon_s} s at {control_hz} Hz gives {n} steps (more than {MAX_STEPS})"
            ),
        ));
    }
    Ok(n as usize)
}

/// The resampler that executes a `K`-knot chunk over `horizon_s` at `control_hz`, sampling at
/// `start_s + i / control_hz`, `i = 0..N`. Build it once per (K, T, rate) and reuse it.
pub fn chunk_resampler(
    num_knots: usize,
    horizon_s: f64,
    control_hz: f64,
    start_s: f64,
    method: Interpolation,
) -> Result<Resampler> {
    let n = num_control_steps(horizon_s, control_hz)?;
    check_finite_scalar("start_s", start_s)?;
    let times: Vec<f64> = (0..n).map(|i| start_s + i as f64 / control_hz).collect();
    Resampler::new(num_knots, horizon_s, &times, method)
}

/// Resamples row-major knots `[K, dim]` over `horizon_s` to `N = round(horizon_s * control_hz)`
/// control steps at `start_s + i / control_hz`; returns row-major `[N, dim]`.
pub fn resample_chunk(
    knots: &[f32],
    dim: usize,
    horizon_s: f64,
    control_hz: f64,
    start_s: f64,
    method: Interpolation,
) -> Result<Vec<f32>> {
    if dim == 0 {
        return Err(CoreError::value("knots", "action dimension must be >= 1"));
    }
    if knots.len() % dim != 0 {
        return Err(CoreError::Shape {
            arg: "knots",
            expected: format!("(K, {dim})"),
            got: format!("{} elements", knots.len()),
        });
    }
    check_finite("knots", knots)?;
    chunk_resampler(knots.len() / dim, horizon_s, control_hz, start_s, method)?.apply(knots, dim)
}

/// Elastic-horizon labels of a demonstration ("spectral zoom lens", docs/design.md section 4).
///
/// `actions` is row-major `[L, dim]`, recorded every `dt` seconds. For each step `l` and each
/// horizon `T` in `grid_s`, the next `n = round(T / dt)` steps (`n + 1` samples, the last action
/// held past the end of the demonstration) are resampled to `num_knots` knots over `n * dt` with
/// `method` and back to the demonstration's step times. The label of step `l` is the longest `T`
/// whose reconstruction error (maximum absolute difference over the window and all dimensions)
/// is `<= tol`; if no horizon qualifies, the shortest one on the grid. Returns `[L]` in seconds.
/// The labels' settings checked (`dt` > 0, the knot count, `tol` finite and >= 0; before any
/// knot times are allocated) and their grid ([`checked_grid`]).
fn label_settings(dt: f64, num_knots: usize, grid_s: &[f32], tol: f64) -> Result<Vec<f32>> {
    check_positive("dt", dt)?;
    check_knots(num_knots)?;
    check_finite_scalar("tol", tol)?;
    if tol < 0.0 {
        return Err(CoreError::value("tol", format!("must be >= 0, got {tol}")));
    }
    checked_grid(grid_s, dt)
}

/// The label grid, checked (finite, each at least one and at most `MAX_STEPS` steps of `dt`),
/// sorted ascending and without repeats.
fn checked_grid(grid_s: &[f32], dt: f64) -> Result<Vec<f32>> {
    if grid_s.is_empty() {
        return Err(CoreError::value("grid_s", "needs at least one horizon"));
    }
    let mut grid: Vec<f32> = Vec::with_capacity(grid_s.len());
    for (i, &g) in grid_s.iter().enumerate() {
        if !g.is_finite() {
            return Err(CoreError::NonFinite {
                arg: "grid_s",
                index: i,
            });
        }
        let steps = (f64::from(g) / dt).round();
        if steps > MAX_STEPS as f64 {
            return Err(CoreError::value(
                "grid_s",
                format!("horizon {g} s is more than {MAX_STEPS} demonstration steps (dt = {dt} s)"),
            ));
        }
        if steps < 1.0 {
            return Err(CoreError::value(
                "grid_s",
                format!("horizon {g} s is shorter than one demonstration step (dt = {dt} s)"),
            ));
        }
        grid.push(g);
    }
    grid.sort_by(|a, b| a.total_cmp(b));
    grid.dedup();

    Ok(grid)
}

/// The resamplers of a label's round trip over `n = round(horizon / dt)` steps: down to
/// `num_knots` knots over `n * dt` and back to the `n + 1` step times.
fn label_resamplers(
    horizon: f32,
    dt: f64,
    num_knots: usize,
    method: Interpolation,
) -> Result<(usize, Resampler, Resampler)> {
    let n = (f64::from(horizon) / dt).round() as usize;
    let span = n as f64 * dt;
    let knot_times: Vec<f64> = (0..num_knots)
        .map(|k| k as f64 * span / (num_knots - 1) as f64)
        .collect();
    let step_times: Vec<f64> = (0..=n).map(|j| j as f64 * dt).collect();
    let down = Resampler::new(n + 1, span, &knot_times, method)?;
    let up = Resampler::new(num_knots, span, &step_times, method)?;
    Ok((n, down, up))
}

/// Whether each window (`dim` columns of `windows` per window) survives the round trip
/// within `tol` (maximum absolute error over the window and its dimensions).
fn within_tol(
    windows: &DMatrix<f32>,
    down: &Resampler,
    up: &Resampler,
    dim: usize,
    tol: f64,
) -> Result<Vec<bool>> {
    let recon = up.apply_columns(&down.apply_columns(windows)?)?;
    Ok((0..windows.ncols() / dim)
        .map(|i| {
            let cols = i * dim..(i + 1) * dim;
            windows
                .columns_range(cols.clone())
                .iter()
                .zip(recon.columns_range(cols).iter())
                .map(|(a, b)| f64::from((a - b).abs()))
                .fold(0.0, f64::max)
                <= tol
        })
        .collect())
}

#[allow(clippy::too_many_arguments)]
pub fn horizon_labels(
    actions: &[f32],
    len: usize,
    dim: usize,
    dt: f64,
    num_knots: usize,
    grid_s: &[f32],
    tol: f64,
    method: Interpolation,
) -> Result<Vec<f32>> {
    if dim == 0 {
        return Err(CoreError::value("actions", "action dimension must be >= 1"));
    }
    check_matrix("actions", actions, len, dim)?;
    if len == 0 {
        return Err(CoreError::value("actions", "needs at least one step"));
    }
    check_finite("actions", actions)?;
    let grid = label_settings(dt, num_knots, grid_s, tol)?;

    let mut labels = vec![grid[0]; len];
    for &horizon in &grid {
        let (n, down, up) = label_resamplers(horizon, dt, num_knots, method)?;
        // Windows of many steps at once: column (l, d) holds actions[l..=l+n, d] (the last
        // action held past the end), so each pass is two matrix products.
        let block = (LABEL_BLOCK_ELEMS / ((n + 1) * dim)).clamp(1, len);
        for first in (0..len).step_by(block) {
            let steps = block.min(len - first);
            let mut data = Vec::with_capacity((n + 1) * steps * dim);
            for l in first..first + steps {
                for d in 0..dim {
                    data.extend((l..=l + n).map(|src| actions[src.min(len - 1) * dim + d]));
                }
            }
            let windows = DMatrix::<f32>::from_vec(n + 1, steps * dim, data);
            let fits = within_tol(&windows, &down, &up, dim, tol)?;
            for (label, fit) in labels[first..first + steps].iter_mut().zip(fits) {
                if fit {
                    *label = horizon; // grid ascending: the last one that fits is the longest
                }
            }
        }
    }
    Ok(labels)
}

/// The elastic-horizon label of the first step of each of `batch` windows, `windows`
/// `[batch, width, dim]` row-major: row `j` of window `b` is the action `j` steps after its
/// start, the last action already held past a demonstration's end (what LeRobot's action
/// window of `delta_indices` `0..width` holds). A label reads only the next
/// `round(T / dt)` steps, so this is the label [`horizon_labels`] gives that step of the
/// demonstration, computed for one step per window instead of every step. `width` must cover
/// the grid's longest horizon (`round(T_max / dt) + 1` rows). Returns `[batch]` in seconds.
#[allow(clippy::too_many_arguments)]
pub fn window_horizon_labels(
    windows: &[f32],
    batch: usize,
    width: usize,
    dim: usize,
    dt: f64,
    num_knots: usize,
    grid_s: &[f32],
    tol: f64,
    method: Interpolation,
) -> Result<Vec<f32>> {
    if dim == 0 || batch == 0 || width == 0 {
        return Err(CoreError::value(
            "windows",
            "needs batch, width and dim >= 1",
        ));
    }
    check_matrix("windows", windows, batch * width, dim)?;
    check_finite("windows", windows)?;
    let grid = label_settings(dt, num_knots, grid_s, tol)?;
    let longest = (f64::from(grid[grid.len() - 1]) / dt).round() as usize;
    if width < longest + 1 {
        return Err(CoreError::value(
            "windows",
            format!(
                "{width} rows per window; the longest horizon reads {}",
                longest + 1
            ),
        ));
    }
    let mut labels = vec![grid[0]; batch];
    for &horizon in &grid {
        let (n, down, up) = label_resamplers(horizon, dt, num_knots, method)?;
        let mut data = Vec::with_capacity((n + 1) * batch * dim);
        for b in 0..batch {
            for d in 0..dim {
                data.extend((0..=n).map(|j| windows[(b * width + j) * dim + d]));
            }
        }
        let w = DMatrix::<f32>::from_vec(n + 1, batch * dim, data);
        for (label, fit) in labels.iter_mut().zip(within_tol(&w, &down, &up, dim, tol)?) {
            if fit {
                *label = horizon;
            }
        }
    }
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn step_count_and_sample_times() {
        assert_eq!(num_control_steps(1.0, 100.0).unwrap(), 100);
        assert_eq!(num_control_steps(0.2, 80.0).unwrap(), 16);
        assert_eq!(
            num_control_steps(0.0, 80.0).unwrap_err().arg(),
            Some("horizon_s")
        );
        assert_eq!(
            num_control_steps(1.0, -1.0).unwrap_err().arg(),
            Some("control_hz")
        );
        assert_eq!(
            num_control_steps(0.001, 80.0).unwrap_err().arg(),
            Some("horizon_s")
        );
        assert_eq!(
            num_control_steps(f64::NAN, 80.0).unwrap_err().arg(),
            Some("horizon_s")
        );
    }

    #[test]
    fn linear_chunk_on_a_ramp_is_exact() {
        // Knots of a ramp a(s) = s over 1 s; 10 Hz: samples at 0.0 .. 0.9.
        let knots: Vec<f32> = (0..5).map(|k| k as f32 * 0.25).collect();
        let out = resample_chunk(&knots, 1, 1.0, 10.0, 0.0, Interpolation::Linear).unwrap();
        assert_eq!(out.len(), 10);
        for (i, v) in out.iter().enumerate() {
            assert!((v - i as f32 * 0.1).abs() < 1e-6);
        }
        // start_s shifts the sample times; past T the end knot is held.
        let out = resample_chunk(&knots, 1, 1.0, 10.0, 0.5, Interpolation::Cubic).unwrap();
        assert!((out[0] - 0.5).abs() < 1e-6);
        assert!((out[9] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn resample_rejects_bad_input() {
        let k = [0.0f32; 14];
        let e = |r: Result<Vec<f32>>| r.unwrap_err().arg();
        assert_eq!(
            e(resample_chunk(
                &k,
                7,
                -1.0,
                100.0,
                0.0,
                Interpolation::Cubic
            )),
            Some("horizon_s")
        );
        assert_eq!(
            e(resample_chunk(&k, 7, 1.0, 0.0, 0.0, Interpolation::Cubic)),
            Some("control_hz")
        );
        assert_eq!(
            e(resample_chunk(
                &k,
                7,
                1.0,
                10.0,
                f64::INFINITY,
                Interpolation::Cubic
            )),
            Some("start_s")
        );
        assert_eq!(
            e(resample_chunk(&k, 3, 1.0, 10.0, 0.0, Interpolation::Cubic)),
            Some("knots")
        );
        assert_eq!(
            e(resample_chunk(
                &k[..7],
                7,
                1.0,
                10.0,
                0.0,
                Interpolation::Cubic
            )),
            Some("knots")
        );
        let mut bad = k;
        bad[3] = f32::NAN;
        assert_eq!(
            e(resample_chunk(
                &bad,
                7,
                1.0,
                10.0,
                0.0,
                Interpolation::Cubic
            )),
            Some("knots")
        );
    }

    #[test]
    fn smooth_motion_gets_long_horizons_and_jittery_motion_short_ones() {
        let dt = 0.0125;
        let len = 400;
        // First half: slow sine (smooth); second half: alternating +-1 (high frequency).
        let actions: Vec<f32> = (0..len)
            .map(|i| {
                if i < 200 {
                    (i as f32 * dt as f32 * 1.5).sin()
                } else if i % 2 == 0 {
                    1.0
                } else {
                    -1.0
                }
            })
            .collect();
        let grid = [0.1f32, 0.2, 0.4, 0.8];
        let labels =
            horizon_labels(&actions, len, 1, dt, 8, &grid, 0.02, Interpolation::Cubic).unwrap();
        assert_eq!(labels.len(), len);
        assert_eq!(
            labels[0], 0.8,
            "smooth segment should allow the longest horizon"
        );
        assert_eq!(
            labels[300], 0.1,
            "alternating segment should force the shortest horizon"
        );
        for l in &labels {
            assert!(grid.contains(l));
        }
    }

    #[test]
    fn labels_reject_bad_input() {
        let a = [0.0f32; 10];
        let e = |r: Result<Vec<f32>>| r.unwrap_err().arg();
        let m = Interpolation::Cubic;
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.0, 4, &[0.1], 0.01, m)),
            Some("dt")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, 1, &[0.1], 0.01, m)),
            Some("knots")
        );
        // sizes are checked before anything is allocated (10^12 knots would be 8 TB of times)
        assert_eq!(
            e(horizon_labels(
                &a,
                5,
                2,
                0.01,
                1_000_000_000_000,
                &[0.1],
                0.01,
                m
            )),
            Some("knots")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, usize::MAX, &[0.1], 0.01, m)),
            Some("knots")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, 4, &[], 0.01, m)),
            Some("grid_s")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, 4, &[0.001], 0.01, m)),
            Some("grid_s")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, 4, &[f32::NAN], 0.01, m)),
            Some("grid_s")
        );
        assert_eq!(
            e(horizon_labels(&a, 5, 2, 0.01, 4, &[0.1], -1.0, m)),
            Some("tol")
        );
        assert_eq!(
            e(horizon_labels(&a, 4, 2, 0.01, 4, &[0.1], 0.01, m)),
            Some("actions")
        );
        assert_eq!(
            e(horizon_labels(&a, 0, 0, 0.01, 4, &[0.1], 0.01, m)),
            Some("actions")
        );
    }

    /// Each step's sliding window of a demonstration (`[len, width, dim]`, the last action
    /// held past its end).
    fn sliding_windows(a: &[f32], len: usize, dim: usize, width: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(len * width * dim);
        for l in 0..len {
            for j in 0..width {
                let src = (l + j).min(len - 1);
                out.extend_from_slice(&a[src * dim..(src + 1) * dim]);
            }
        }
        out
    }

    #[test]
    fn window_labels_are_the_demonstrations_labels() {
        let (len, dim, dt, k) = (90usize, 3usize, 0.0125, 8usize);
        let grid = [0.2f32, 0.4, 0.6, 1.0];
        // a curve whose smoothness changes along the demonstration, so the labels vary
        let a: Vec<f32> = (0..len * dim)
            .map(|i| {
                let (l, d) = ((i / dim) as f32, (i % dim) as f32);
                (l * 0.05 * (1.0 + d)).sin() + if l > 40.0 { 0.3 * (l * 0.7).sin() } else { 0.0 }
            })
            .collect();
        let m = Interpolation::Cubic;
        let want = horizon_labels(&a, len, dim, dt, k, &grid, 0.02, m).unwrap();
        let width = 81;
        let w = sliding_windows(&a, len, dim, width);
        let got = window_horizon_labels(&w, len, width, dim, dt, k, &grid, 0.02, m).unwrap();
        assert_eq!(got, want);
        assert!(
            want.iter().any(|&l| l != want[0]),
            "the test curve gives one label only"
        );
        let short =
            window_horizon_labels(&w[..len * 80 * dim], len, 80, dim, dt, k, &grid, 0.02, m);
        assert_eq!(short.unwrap_err().arg(), Some("windows"));
        let e = window_horizon_labels(&w, len, width, 0, dt, k, &grid, 0.02, m).unwrap_err();
        assert_eq!(e.arg(), Some("windows"));
    }

    proptest! {
        #[test]
        fn sample_count_is_rounded_horizon_times_rate(
            k in 2usize..20, dim in 1usize..8, horizon in 0.05f64..3.0, hz in 5.0f64..500.0,
        ) {
            prop_assume!((horizon * hz).round() >= 1.0);
            let knots = vec![0.5f32; k * dim];
            let out = resample_chunk(&knots, dim, horizon, hz, 0.0, Interpolation::Cubic).unwrap();
            prop_assert_eq!(out.len(), (horizon * hz).round() as usize * dim);
        }

        #[test]
        fn constant_demonstrations_allow_the_longest_horizon(
            c in -1.0f32..1.0, len in 1usize..60, k in 2usize..10,
        ) {
            let grid = [0.05f32, 0.1, 0.3];
            let a = vec![c; len * 2];
            let labels = horizon_labels(&a, len, 2, 0.0125, k, &grid, 1e-4, Interpolation::Cubic).unwrap();
            prop_assert!(labels.iter().all(|&l| l == 0.3));
        }
    }
}
