//! Errors of the core crate. Every variant names the argument that was wrong, so the Python
//! bindings can turn it into a `ValueError` / `TypeError` that tells the user what to fix.

use thiserror::Error;

/// Result alias used across the crate.
pub type Result<T> = std::result::Result<T, CoreError>;

/// An error raised by a core function. `arg` is the name of the offending argument as the
/// user sees it (e.g. `"knots"`, `"horizon_s"`).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CoreError {
    /// A value is outside its allowed range or otherwise invalid.
    #[error("{arg}: {msg}")]
    Value { arg: &'static str, msg: String },
    /// An array has the wrong number of rows/columns.
    #[error("{arg}: expected shape {expected}, got {got}")]
    Shape {
        arg: &'static str,
        expected: String,
        got: String,
    },
    /// An array holds NaN or +/-inf.
    #[error("{arg}: contains a non-finite value (NaN or inf) at flat index {index}")]
    NonFinite { arg: &'static str, index: usize },
    /// An I/O failure (file creation, writing, closing).
    #[error("{arg}: {msg}")]
    Io { arg: &'static str, msg: String },
    /// An operation on an object that has already been closed.
    #[error("{0}")]
    Closed(String),
}

impl CoreError {
    pub(crate) fn value(arg: &'static str, msg: impl Into<String>) -> Self {
        CoreError::Value {
            arg,
            msg: msg.into(),
        }
    }

    /// The argument the error is about, if any.
    pub fn arg(&self) -> Option<&'static str> {
        match self {
            CoreError::Value { arg, .. }
            | CoreError::Shape { arg, .. }
            | CoreError::NonFinite { arg, .. }
            | CoreError::Io { arg, .. } => Some(arg),
            CoreError::Closed(_) => None,
        }
    }
}

/// Largest number of elements any output or internal buffer may have (2^28 f32 = 1 GiB), so
/// absurd sizes are an error rather than an allocation failure (which would abort the process).
pub const MAX_ELEMENTS: usize = 1 << 28;

/// Errors unless `a * b * c` elements stay within [`MAX_ELEMENTS`].
pub fn check_size(arg: &'static str, a: usize, b: usize, c: usize) -> Result<()> {
    match a.checked_mul(b).and_then(|ab| ab.checked_mul(c)) {
        Some(n) if n <= MAX_ELEMENTS => Ok(()),
        _ => Err(CoreError::value(
            arg,
            format!("size {a} x {b} x {c} exceeds the limit of {MAX_ELEMENTS} elements"),
        )),
    }
}

/// Checks that every element of `values` is finite.
pub fn check_finite(arg: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(CoreError::NonFinite { arg, index }),
        None => Ok(()),
    }
}

/// Checks that a scalar is finite and strictly positive.
pub fn check_positive(arg: &'static str, value: f64) -> Result<()> {
    if !value.is_finite() {
        return Err(CoreError::value(
            arg,
            format!("must be finite, got {value}"),
        ));
    }
    if value <= 0.0 {
        return Err(CoreError::value(arg, format!("must be > 0, got {value}")));
    }
    Ok(())
}

/// Checks that a scalar is finite.
pub fn check_finite_scalar(arg: &'static str, value: f64) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(CoreError::value(
            arg,
            format!("must be finite, got {value}"),
        ))
    }
}

/// Checks that a vector has `dim` elements.
pub fn check_len(arg: &'static str, v: &[f32], dim: usize) -> Result<()> {
    if v.len() != dim {
        return Err(CoreError::Shape {
            arg,
            expected: format!("({dim},)"),
            got: format!("({},)", v.len()),
        });
    }
    Ok(())
}

/// Checks that a flat row-major buffer holds `rows x cols` elements, with `cols` fixed.
pub fn check_matrix(arg: &'static str, data: &[f32], rows: usize, cols: usize) -> Result<()> {
    if rows.checked_mul(cols) != Some(data.len()) {
        return Err(CoreError::Shape {
            arg,
            expected: format!("({rows}, {cols}) = {} elements", rows.saturating_mul(cols)),
            got: format!("{} elements", data.len()),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absurd_sizes_are_errors_not_aborts() {
        use crate::*;
        assert_eq!(
            check_size("x", usize::MAX, 2, 1).unwrap_err().arg(),
            Some("x")
        );
        assert_eq!(
            ActionScheduler::new(1 << 20, 1 << 20, 10.0, 0)
                .unwrap_err()
                .arg(),
            Some("capacity")
        );
        assert_eq!(
            JerkAccumulator::new(usize::MAX / 2, 0.1).unwrap_err().arg(),
            Some("dim")
        );
        assert_eq!(
            Resampler::new(100_000, 1.0, &[0.0], Interpolation::Cubic)
                .unwrap_err()
                .arg(),
            Some("knots")
        );
        assert_eq!(
            num_control_steps(1e9, 1000.0).unwrap_err().arg(),
            Some("horizon_s")
        );
        let a = [0.0f32; 8];
        assert_eq!(
            horizon_labels(&a, 8, 1, 0.01, 4, &[1e9], 0.1, Interpolation::Cubic)
                .unwrap_err()
                .arg(),
            Some("grid_s")
        );
    }
}
