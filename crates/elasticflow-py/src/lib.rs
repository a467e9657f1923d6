//! `elasticflow._core`: thin PyO3 bindings of `elasticflow-core`. This crate only converts
//! types, maps errors to `ValueError`/`TypeError` naming the argument, and releases the GIL
//! around work longer than a few microseconds. All logic lives in the core crate.

mod convert;

use convert::{
    core_err, payload_to_json, read_counts, read_f64_array, read_f64_vector, read_floats,
    read_matrix, read_vector, to_matrix, to_vector, DETACH_ABOVE,
};
use elasticflow_core as core;
use numpy::{PyArray1, PyArray2, PyReadwriteArray1};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Duration;

fn run<T: Send>(py: Python<'_>, big: bool, f: impl FnOnce() -> T + Send) -> T {
    if big {
        py.detach(f)
    } else {
        f()
    }
}

fn method(name: &str) -> PyResult<core::Interpolation> {
    name.parse().map_err(core_err)
}

/// Gaussian Fourier features `[sin(2 pi x b), cos(2 pi x b)]` of `x` (shape `[N]`) with
/// frequencies `b` (shape `[M]`): float32 `[N, 2M]`, sin block first.
#[pyfunction]
fn fourier_features<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    b: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let x = read_vector(x, "x")?;
    let b = read_vector(b, "b")?;
    let (n, m) = (x.len(), b.len());
    let out = run(py, n * m > DETACH_ABOVE, || core::fourier_features(&x, &b)).map_err(core_err)?;
    to_matrix(py, out, n, 2 * m)
}

/// Resamples a chunk of `K` knots (`[K, D]`, knot `k` at `k T / (K - 1)`) over `horizon_s`
/// seconds to `N = round(horizon_s * control_hz)` control steps at
/// `start_s + i / control_hz`: float32 `[N, D]` (halves round away from zero). `method`: `"cubic"` (natural cubic spline
/// through the knots) or `"linear"`. Times past the horizon hold the last knot.
#[pyfunction]
#[pyo3(signature = (knots, horizon_s, control_hz, start_s = 0.0, method = "cubic"))]
fn resample_chunk<'py>(
    py: Python<'py>,
    knots: &Bound<'py, PyAny>,
    horizon_s: f64,
    control_hz: f64,
    start_s: f64,
    method: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let m = self::method(method)?;
    let (k, _rows, dim) = read_matrix(knots, "knots", false)?;
    let big = (horizon_s * control_hz).abs() * dim as f64 > DETACH_ABOVE as f64;
    let out = run(py, big, || {
        core::resample_chunk(&k, dim, horizon_s, control_hz, start_s, m)
    })
    .map_err(core_err)?;
    let n = out.len() / dim.max(1);
    to_matrix(py, out, n, dim)
}

/// Evaluates the trajectory through `knots` (`[K, D]`, uniformly spaced over `[0, span_s]`:
/// knot `k` at `k span_s / (K - 1)`) at arbitrary `times_s` (`[N]`, seconds, clamped to the
/// span): float32 `[N, D]`. The same interpolation as `resample_chunk` (which is this function
/// at `start_s + i / control_hz`).
#[pyfunction]
#[pyo3(signature = (knots, span_s, times_s, method = "cubic"))]
fn interpolate<'py>(
    py: Python<'py>,
    knots: &Bound<'py, PyAny>,
    span_s: f64,
    times_s: &Bound<'py, PyAny>,
    method: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let m = self::method(method)?;
    core::error::check_positive("span_s", span_s).map_err(core_err)?;
    let (k, rows, dim) = read_matrix(knots, "knots", false)?;
    let times = read_f64_vector(times_s, "times_s")?;
    let big = times.len() * dim > DETACH_ABOVE;
    let out = run(py, big, || {
        core::Resampler::new(rows, span_s, &times, m)?.apply_checked(&k, dim)
    })
    .map_err(core_err)?;
    to_matrix(py, out, times.len(), dim)
}

/// Evaluates a batch of windows in one call, each as `interpolate` would: window `b` is the
/// first `rows[b]` rows of `windows[b]` (`[B, W, D]`; later rows are padding, not read),
/// uniformly spaced over `[0, span_s[b]]` seconds, evaluated at `times_s[b]` (`[B, N]`,
/// seconds). float32 `[B, N, D]`. Training uses it to resample a batch whose horizons, and so
/// window lengths, differ per sample.
#[pyfunction]
#[pyo3(signature = (windows, rows, span_s, times_s, method = "cubic"))]
fn interpolate_windows<'py>(
    py: Python<'py>,
    windows: &Bound<'py, PyAny>,
    rows: &Bound<'py, PyAny>,
    span_s: &Bound<'py, PyAny>,
    times_s: &Bound<'py, PyAny>,
    method: &str,
) -> PyResult<Bound<'py, numpy::PyArray3<f32>>> {
    let m = self::method(method)?;
    let w = read_floats(windows, "windows", &[3])?;
    let (batch, width, dim) = (w.shape[0], w.shape[1], w.shape[2]);
    let rows = read_counts(rows, "rows")?;
    let spans = read_f64_vector(span_s, "span_s")?;
    let (times, tshape) = read_f64_array(times_s, "times_s", 2)?;
    if rows.len() != batch || spans.len() != batch || tshape[0] != batch {
        return Err(PyValueError::new_err(format!(
            "rows / span_s / times_s: expected {batch} entries (the windows' batch), got {}, {} \
             and {}",
            rows.len(),
            spans.len(),
            tshape[0]
        )));
    }
    let n = tshape[1];
    let big = batch * n * dim > DETACH_ABOVE;
    let data = w.data;
    let out = run(py, big, || {
        core::interpolate_windows(&data, width, dim, &rows, &spans, &times, m)
    })
    .map_err(core_err)?;
    let arr = numpy::ndarray::Array3::from_shape_vec((batch, n, dim), out)
        .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
    Ok(numpy::IntoPyArray::into_pyarray(arr, py))
}

/// Elastic-horizon label of every step of a demonstration `actions` (`[L, D]`, one row every
/// `dt` s): the longest horizon in `grid_s` (seconds) whose next-`T` actions survive resampling
/// to `knots` knots and back within `tol` (max abs error); the shortest one if none does.
/// float32 `[L]`, seconds.
#[pyfunction]
#[pyo3(signature = (actions, dt, knots, grid_s, tol, method = "cubic"))]
fn horizon_labels<'py>(
    py: Python<'py>,
    actions: &Bound<'py, PyAny>,
    dt: f64,
    knots: usize,
    grid_s: &Bound<'py, PyAny>,
    tol: f64,
    method: &str,
) -> PyResult<Bound<'py, PyArray1<f32>>> {
    let m = self::method(method)?;
    let (a, len, dim) = read_matrix(actions, "actions", true)?;
    let grid = read_vector(grid_s, "grid_s")?;
    let out = py
        .detach(|| core::horizon_labels(&a, len, dim, dt, knots, &grid, tol, m))
        .map_err(core_err)?;
    Ok(to_vector(py, out))
}

/// Elastic-horizon label of the first step of each window `windows` (`[B, W, D]`: row `j` of
/// window `b` the action `j` steps of `dt` s after its start, the last action held past a
/// demonstration's end): the label `horizon_labels` gives that step, computed for one step per
/// window. `W` must cover the longest horizon of `grid_s`. float32 `[B]`, seconds.
#[pyfunction]
#[pyo3(signature = (windows, dt, knots, grid_s, tol, method = "cubic"))]
fn window_horizon_labels<'py>(
    py: Python<'py>,
    windows: &Bound<'py, PyAny>,
    dt: f64,
    knots: usize,
    grid_s: &Bound<'py, PyAny>,
    tol: f64,
    method: &str,
) -> PyResult<Bound<'py, PyArray1<f32>>> {
    let m = self::method(method)?;
    let w = read_floats(windows, "windows", &[3])?;
    let (batch, width, dim) = (w.shape[0], w.shape[1], w.shape[2]);
    let grid = read_vector(grid_s, "grid_s")?;
    let data = w.data;
    let out = py
        .detach(|| core::window_horizon_labels(&data, batch, width, dim, dt, knots, &grid, tol, m))
        .map_err(core_err)?;
    Ok(to_vector(py, out))
}

/// Mean squared jerk `1/(T-3) sum ||d3 x||^2 / dt^6` of `traj` (`[T, D]` or `[T]`, `T >= 4`)
/// sampled every `dt` seconds.
#[pyfunction]
fn jerk(py: Python<'_>, traj: &Bound<'_, PyAny>, dt: f64) -> PyResult<f64> {
    let (t, len, dim) = read_matrix(traj, "traj", true)?;
    run(py, t.len() > DETACH_ABOVE, || core::jerk(&t, len, dim, dt)).map_err(core_err)
}

/// A precomputed resampling of `num_knots`-knot chunks over `horizon_s` to control steps at
/// `control_hz` (see `resample_chunk`); call it on `[K, D]` knots. Build once, call per chunk.
#[pyclass(module = "elasticflow._core", frozen)]
struct ChunkResampler {
    inner: core::Resampler,
    horizon_s: f64,
    control_hz: f64,
    method: core::Interpolation,
}

#[pymethods]
impl ChunkResampler {
    #[new]
    #[pyo3(signature = (num_knots, horizon_s, control_hz, start_s = 0.0, method = "cubic"))]
    fn new(
        num_knots: usize,
        horizon_s: f64,
        control_hz: f64,
        start_s: f64,
        method: &str,
    ) -> PyResult<Self> {
        let m = self::method(method)?;
        let inner = core::chunk_resampler(num_knots, horizon_s, control_hz, start_s, m)
            .map_err(core_err)?;
        Ok(ChunkResampler {
            inner,
            horizon_s,
            control_hz,
            method: m,
        })
    }

    /// Resamples `knots` (`[K, D]`) to `[N, D]` float32 control steps.
    fn __call__<'py>(
        &self,
        py: Python<'py>,
        knots: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (k, _rows, dim) = read_matrix(knots, "knots", false)?;
        let out = self.inner.apply_checked(&k, dim).map_err(core_err)?;
        to_matrix(py, out, self.inner.num_samples(), dim)
    }

    /// Number of knots `K` expected.
    #[getter]
    fn num_knots(&self) -> usize {
        self.inner.num_knots()
    }
    /// Number of control steps `N` produced.
    #[getter]
    fn num_steps(&self) -> usize {
        self.inner.num_samples()
    }
    /// Horizon `T` in seconds.
    #[getter]
    fn horizon_s(&self) -> f64 {
        self.horizon_s
    }
    /// Control rate in Hz.
    #[getter]
    fn control_hz(&self) -> f64 {
        self.control_hz
    }
    fn __repr__(&self) -> String {
        format!(
            "ChunkResampler(num_knots={}, horizon_s={}, control_hz={}, method={:?}) -> {} steps",
            self.inner.num_knots(),
            self.horizon_s,
            self.control_hz,
            self.method.to_string(),
            self.inner.num_samples()
        )
    }
}

/// Streaming jerk of a signal sampled every `dt` seconds: `push` one `[dim]` sample per tick.
#[pyclass(module = "elasticflow._core")]
struct JerkAccumulator {
    inner: core::JerkAccumulator,
}

#[pymethods]
impl JerkAccumulator {
    #[new]
    fn new(dim: usize, dt: f64) -> PyResult<Self> {
        Ok(JerkAccumulator {
            inner: core::JerkAccumulator::new(dim, dt).map_err(core_err)?,
        })
    }
    /// Adds one sample `x` (`[dim]`); rejects (and ignores) a wrong shape or NaN/inf.
    fn push(&mut self, x: &Bound<'_, PyAny>) -> PyResult<()> {
        let x = read_vector(x, "x")?;
        self.inner.push(&x).map_err(core_err)
    }
    /// Jerk of all samples so far ((unit)^2 / s^6), `None` before 4 samples.
    #[getter]
    fn value(&self) -> Option<f64> {
        self.inner.value()
    }
    /// Number of samples pushed.
    #[getter]
    fn count(&self) -> u64 {
        self.inner.count()
    }
    /// Sample dimension.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    /// Sample period in seconds.
    #[getter]
    fn dt(&self) -> f64 {
        self.inner.dt()
    }
    /// Forgets all samples.
    fn reset(&mut self) {
        self.inner.reset()
    }
    fn __repr__(&self) -> String {
        format!(
            "JerkAccumulator(dim={}, dt={}, count={}, value={:?})",
            self.inner.dim(),
            self.inner.dt(),
            self.inner.count(),
            self.inner.value()
        )
    }
}

/// Ring buffer of scheduled actions between the inference thread (`submit`) and the control
/// tick (`pop`). Step `k` is due at `k / control_hz` seconds on the caller's clock.
#[pyclass(module = "elasticflow._core", frozen)]
struct ActionScheduler {
    inner: core::ActionScheduler,
}

#[pymethods]
impl ActionScheduler {
    #[new]
    #[pyo3(signature = (dim, capacity, control_hz, blend_steps = 0))]
    fn new(dim: usize, capacity: usize, control_hz: f64, blend_steps: usize) -> PyResult<Self> {
        Ok(ActionScheduler {
            inner: core::ActionScheduler::new(dim, capacity, control_hz, blend_steps)
                .map_err(core_err)?,
        })
    }

    /// Schedules `chunk` (`[N, dim]`; row `i` due at `t_start_s + i / control_hz`). Rows already
    /// in the past are dropped, the overlap with buffered steps is cross-faded over
    /// `blend_steps`. Returns the number of rows accepted.
    fn submit(&self, py: Python<'_>, chunk: &Bound<'_, PyAny>, t_start_s: f64) -> PyResult<usize> {
        let (c, rows, cols) = read_matrix(chunk, "chunk", false)?;
        if cols != self.inner.dim() {
            return Err(PyValueError::new_err(format!(
                "chunk: expected shape (N, {}), got ({rows}, {cols})",
                self.inner.dim()
            )));
        }
        let r = py
            .detach(|| self.inner.submit(&c, rows, t_start_s))
            .map_err(core_err)?;
        Ok(r.accepted)
    }

    /// The action due at `t_now_s` (float32 `[dim]`); holds the last action on underrun.
    fn pop<'py>(&self, py: Python<'py>, t_now_s: f64) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let (a, _) = self.inner.pop(t_now_s).map_err(core_err)?;
        Ok(to_vector(py, a))
    }

    /// Writes the action due at `t_now_s` into `out` (float32 `[dim]`, writable) without
    /// allocating. Returns True if it was a buffered action, False on underrun or repeat.
    fn pop_into(&self, t_now_s: f64, mut out: PyReadwriteArray1<'_, f32>) -> PyResult<bool> {
        let slice = out
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("out: must be a contiguous float32 array"))?;
        let status = self.inner.pop_into(t_now_s, slice).map_err(core_err)?;
        Ok(status == core::PopStatus::Fresh)
    }

    /// Sets the action held on underruns (starts as zeros).
    fn set_hold_action(&self, action: &Bound<'_, PyAny>) -> PyResult<()> {
        let a = read_vector(action, "action")?;
        self.inner.set_hold_action(&a).map_err(core_err)
    }

    /// Discards every pending step (counted as overwritten).
    fn clear(&self) {
        self.inner.clear()
    }

    /// Back to the freshly constructed state, counters included.
    fn reset(&self) {
        self.inner.reset()
    }

    /// All counters: chunks, submitted_steps, dropped, truncated, overwritten, executed,
    /// underruns, skipped.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.stats();
        let d = PyDict::new(py);
        d.set_item("chunks", s.chunks)?;
        d.set_item("submitted_steps", s.submitted_steps)?;
        d.set_item("dropped", s.dropped)?;
        d.set_item("truncated", s.truncated)?;
        d.set_item("overwritten", s.overwritten)?;
        d.set_item("executed", s.executed)?;
        d.set_item("underruns", s.underruns)?;
        d.set_item("skipped", s.skipped)?;
        Ok(d)
    }

    /// Pops that found nothing due and held the last action.
    #[getter]
    fn underruns(&self) -> u64 {
        self.inner.stats().underruns
    }
    /// Submitted rows dropped because their step was already in the past.
    #[getter]
    fn dropped(&self) -> u64 {
        self.inner.stats().dropped
    }
    /// Buffered steps replaced by a newer chunk.
    #[getter]
    fn overwritten(&self) -> u64 {
        self.inner.stats().overwritten
    }
    /// Number of buffered future steps.
    #[getter]
    fn pending(&self) -> usize {
        self.inner.pending()
    }
    /// Time (s) of the last buffered step, None when empty.
    #[getter]
    fn buffered_until_s(&self) -> Option<f64> {
        self.inner.buffered_until_s()
    }
    /// The last action popped (or the hold action), float32 `[dim]`.
    #[getter]
    fn last_action<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        to_vector(py, self.inner.last_action())
    }
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    #[getter]
    fn capacity(&self) -> usize {
        self.inner.capacity()
    }
    #[getter]
    fn control_hz(&self) -> f64 {
        self.inner.control_hz()
    }
    #[getter]
    fn blend_steps(&self) -> usize {
        self.inner.blend_steps()
    }
    fn __repr__(&self) -> String {
        format!(
            "ActionScheduler(dim={}, capacity={}, control_hz={}, blend_steps={}, pending={})",
            self.inner.dim(),
            self.inner.capacity(),
            self.inner.control_hz(),
            self.inner.blend_steps(),
            self.inner.pending()
        )
    }
}

/// MCAP log written by a background thread: `log` queues and returns at once. Topics are JSON
/// channels with a JSON schema inferred from their first message. Use as a context manager.
/// The file is valid MCAP after every flush, so a killed process loses nothing flushed; a write
/// that fails (a full disk) leaves it as it was at the last good write, and the next call
/// raises one `ValueError` naming the file and the cause ("no space left on device").
/// `log` never waits for the writer: with `when_full="drop"` (default) a message that finds
/// `queue_messages` messages (or 64 MiB) queued is dropped and counted in `stats()["dropped"]`;
/// `"block"` waits for room instead (bulk copies, never a control tick).
/// `message_indexes=True` also writes per-chunk message indexes (more memory per chunk until
/// close, ~150 bytes; readers do not need them); `writer_nice` (0..19) lowers the writer
/// thread's priority (Linux). An existing file at `path` is refused unless `overwrite=True`,
/// and even then only an MCAP log ElasticFlow wrote is replaced: nothing else is truncated.
#[pyclass(module = "elasticflow._core", frozen)]
struct McapLogger {
    inner: core::McapLogger,
}

#[pymethods]
impl McapLogger {
    #[new]
    #[pyo3(signature = (path, compression = Some("zstd"), flush_every_s = 0.5, when_full = "drop", queue_messages = None, message_indexes = false, writer_nice = 0, overwrite = false), text_signature = "(path, compression='zstd', flush_every_s=0.5, when_full='drop', queue_messages=8192, message_indexes=False, writer_nice=0, overwrite=False)")]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        compression: Option<&str>,
        flush_every_s: f64,
        when_full: &str,
        queue_messages: Option<&Bound<'_, PyAny>>,
        message_indexes: bool,
        writer_nice: i32,
        overwrite: bool,
    ) -> PyResult<Self> {
        let compression = core::LogCompression::from_name(compression).map_err(core_err)?;
        let when_full = core::WhenFull::from_name(when_full).map_err(core_err)?;
        let queue_messages = match queue_messages {
            None => core::LoggerOptions::default().queue_messages,
            Some(n) => match n.extract::<usize>() {
                Ok(n) if (1..=1 << 24).contains(&n) => n,
                _ => {
                    let got = n.repr().map(|r| r.to_string()).unwrap_or_default();
                    return Err(PyValueError::new_err(format!(
                        "queue_messages: expected an int from 1 to {}, got {got}",
                        1 << 24
                    )));
                }
            },
        };
        if !(flush_every_s.is_finite() && flush_every_s > 0.0 && flush_every_s < 1e6) {
            return Err(PyValueError::new_err(format!(
                "flush_every_s: must be finite and > 0, got {flush_every_s}"
            )));
        }
        let opts = core::LoggerOptions {
            compression,
            flush_every: Duration::from_secs_f64(flush_every_s),
            queue_messages,
            when_full,
            message_indexes,
            writer_nice,
            overwrite,
            ..Default::default()
        };
        let inner = py
            .detach(|| core::McapLogger::create(&path, opts))
            .map_err(core_err)?;
        Ok(McapLogger { inner })
    }

    /// Queues `payload` on `topic` at `t_ns` (int, nanoseconds). `payload` is a dict of JSON
    /// values (numpy arrays and scalars allowed inside) or a numpy array, logged as
    /// `{"shape": [...], "data": [...]}`. NaN/inf, non-str keys and unknown types are rejected.
    /// The GIL stays held: the call is a few microseconds and takes no lock the writer holds,
    /// while releasing the GIL would let another Python thread keep it for up to its switch
    /// interval (5 ms) before this call could return.
    fn log(
        &self,
        topic: &str,
        t_ns: &Bound<'_, PyAny>,
        payload: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let t: u64 = t_ns.extract().map_err(|_| {
            PyValueError::new_err(format!(
                "t_ns: expected a non-negative int of nanoseconds, got {}",
                t_ns.repr().map(|r| r.to_string()).unwrap_or_default()
            ))
        })?;
        let value = payload_to_json(payload).map_err(|e| {
            let msg = format!("{} (topic {topic:?})", e.value(payload.py()));
            if e.is_instance_of::<PyValueError>(payload.py()) {
                PyValueError::new_err(msg)
            } else {
                PyTypeError::new_err(msg)
            }
        })?;
        self.inner.log(topic, t, value).map_err(core_err)
    }

    /// Bytes of `payload` as `log` would queue it: the same conversion and JSON serialisation,
    /// with no queue and no writer (a baseline for timing `log`). Errors as `log`'s.
    #[staticmethod]
    fn serialised_size(payload: &Bound<'_, PyAny>) -> PyResult<usize> {
        let value = payload_to_json(payload)?;
        let mut buf = Vec::with_capacity(256);
        serde_json::to_writer(&mut buf, &value)
            .map_err(|e| PyValueError::new_err(format!("payload: cannot serialise: {e}")))?;
        Ok(buf.len())
    }

    /// Writes a metadata record `name` with string keys and values.
    fn add_metadata(&self, name: &str, entries: BTreeMap<String, String>) -> PyResult<()> {
        self.inner.add_metadata(name, entries).map_err(core_err)
    }

    /// Blocks until everything logged so far is written and handed to the OS.
    fn flush(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.inner.flush()).map_err(core_err)
    }

    /// Writes what is queued, the summary and footer, `fsync`s and closes the file. Idempotent.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.inner.close()).map_err(core_err)
    }

    /// Counters: logged (queued), written, flushes, dropped (the queue was full).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.stats();
        let d = PyDict::new(py);
        d.set_item("logged", s.logged)?;
        d.set_item("written", s.written)?;
        d.set_item("flushes", s.flushes)?;
        d.set_item("dropped", s.dropped)?;
        Ok(d)
    }

    /// The file being written.
    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.path().to_path_buf()
    }
    /// Whether `close` was called.
    #[getter]
    fn closed(&self) -> bool {
        self.inner.is_closed()
    }
    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }
    #[pyo3(signature = (*_exc))]
    fn __exit__(&self, py: Python<'_>, _exc: &Bound<'_, PyTuple>) -> PyResult<bool> {
        self.close(py)?;
        Ok(false)
    }
    fn __repr__(&self) -> String {
        format!(
            "McapLogger({:?}, closed={})",
            self.inner.path().display().to_string(),
            self.closed()
        )
    }
}

/// Precise periodic timer of the control tick: tick `k` is due at `k / control_hz` seconds after
/// `start()` on the monotonic clock. `wait()` sleeps until `spin_s` seconds before the deadline,
/// then busy-waits; the GIL is released meanwhile. A timer a whole period or more behind skips
/// to the latest passed deadline instead of catching up.
#[pyclass(module = "elasticflow._core", frozen)]
struct Ticker {
    inner: Mutex<core::Ticker>,
    control_hz: f64,
    period_s: f64,
    spin_s: f64,
}

impl Ticker {
    /// Runs `f` on the locked timer with the GIL released (the lock may be held by a `wait` in
    /// another thread for up to a period). A poisoned lock is a `RuntimeError`, never a panic.
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut core::Ticker) -> T + Send,
    ) -> PyResult<T> {
        py.detach(|| self.inner.lock().map(|mut t| f(&mut t)).map_err(|_| ()))
            .map_err(|()| {
                PyRuntimeError::new_err("Ticker: internal lock poisoned by an earlier failure")
            })
    }
}

#[pymethods]
impl Ticker {
    #[new]
    #[pyo3(signature = (control_hz, spin_s = 0.0005))]
    fn new(control_hz: f64, spin_s: f64) -> PyResult<Self> {
        let t = core::Ticker::new(control_hz, spin_s).map_err(core_err)?;
        Ok(Ticker {
            control_hz: t.control_hz(),
            period_s: t.period_s(),
            spin_s: t.spin_s(),
            inner: Mutex::new(t),
        })
    }

    /// (Re)starts the timer now: tick 0 is due immediately; `index` and `skipped` go back to 0.
    fn start(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |t| t.start())
    }

    /// Blocks (GIL released) until the next tick's deadline and returns
    /// `(index, lateness_s, skipped)`: the tick index, how late the return is in seconds
    /// (>= 0), and the number of ticks skipped by this call because the timer was a whole
    /// period or more behind (then it returns at once with the latest passed tick). Starts the
    /// timer if `start()` was not called.
    fn wait(&self, py: Python<'_>) -> PyResult<(u64, f64, u64)> {
        let info = self.with(py, |t| t.wait())?;
        Ok((info.index, info.lateness_s, info.skipped))
    }

    /// Seconds since `start()` on the monotonic clock (0.0 before the timer is started).
    fn now_s(&self, py: Python<'_>) -> PyResult<f64> {
        self.with(py, |t| t.now_s())
    }

    /// The tick period `1 / control_hz`, in seconds.
    #[getter]
    fn period_s(&self) -> f64 {
        self.period_s
    }
    /// The tick rate, in Hz.
    #[getter]
    fn control_hz(&self) -> f64 {
        self.control_hz
    }
    /// The busy-wait window before each deadline, in seconds.
    #[getter]
    fn spin_s(&self) -> f64 {
        self.spin_s
    }
    /// Index of the next tick (the one the next `wait()` returns unless it has to skip).
    #[getter]
    fn index(&self, py: Python<'_>) -> PyResult<u64> {
        self.with(py, |t| t.index())
    }
    /// Total number of ticks skipped since the start.
    #[getter]
    fn skipped(&self, py: Python<'_>) -> PyResult<u64> {
        self.with(py, |t| t.total_skipped())
    }
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let (index, skipped) = self.with(py, |t| (t.index(), t.total_skipped()))?;
        Ok(format!(
            "Ticker(control_hz={}, spin_s={}, index={index}, skipped={skipped})",
            self.control_hz, self.spin_s
        ))
    }
}

/// The control tick's Rust path for one run: `begin` pops the action due at a step from the
/// scheduler, clamps it to the robot's bounds and adds it to the jerk metric; `log_step` logs the
/// step's action, the observation read after it and the tick's timing. Two calls per tick.
#[pyclass(module = "elasticflow._core")]
struct ControlTick {
    inner: core::ControlTick,
    scheduler: Py<ActionScheduler>,
    logger: Option<Py<McapLogger>>,
}

#[pymethods]
impl ControlTick {
    #[new]
    #[pyo3(signature = (scheduler, low, high, logger = None))]
    fn new(
        scheduler: Py<ActionScheduler>,
        low: &Bound<'_, PyAny>,
        high: &Bound<'_, PyAny>,
        logger: Option<Py<McapLogger>>,
    ) -> PyResult<Self> {
        let low = read_vector(low, "low")?;
        let high = read_vector(high, "high")?;
        let sch = &scheduler.get().inner;
        if low.len() != sch.dim() {
            return Err(PyValueError::new_err(format!(
                "low: expected {} values (the scheduler's action size), got {}",
                sch.dim(),
                low.len()
            )));
        }
        let inner = core::ControlTick::new(&low, &high, sch.control_hz()).map_err(core_err)?;
        Ok(ControlTick {
            inner,
            scheduler,
            logger,
        })
    }

    /// Pops the action of control step `step` into `out` (float32 `[dim]`, writable), clamped
    /// to the bounds, and adds it to the jerk metric. Returns True for a planned action, False
    /// on an underrun (the last action held) or a repeat.
    fn begin(&mut self, step: u64, mut out: PyReadwriteArray1<'_, f32>) -> PyResult<bool> {
        let slice = out
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("out: must be a contiguous float32 array"))?;
        if slice.len() != self.inner.dim() {
            return Err(PyValueError::new_err(format!(
                "out: expected shape ({},), got ({},)",
                self.inner.dim(),
                slice.len()
            )));
        }
        let (a, status) = self
            .inner
            .begin(&self.scheduler.get().inner, step)
            .map_err(core_err)?;
        slice.copy_from_slice(a);
        Ok(status == core::PopStatus::Fresh)
    }

    /// Logs step `step` at `t_ns` (int, ns): `/action`, `/observation` (`state`, float
    /// `[S]`, the state at step `step + 1`; `success` bool or None) and `/timing` (`late_s`,
    /// `robot_s`, `prev_overhead_s` in seconds, logged as ms / ms / us). No-op without a logger.
    #[pyo3(signature = (step, t_ns, state, success, late_s, robot_s, prev_overhead_s))]
    #[allow(clippy::too_many_arguments)]
    fn log_step(
        &self,
        step: u64,
        t_ns: u64,
        state: &Bound<'_, PyAny>,
        success: Option<bool>,
        late_s: f64,
        robot_s: f64,
        prev_overhead_s: f64,
    ) -> PyResult<()> {
        let Some(logger) = &self.logger else {
            return Ok(());
        };
        let state = read_vector(state, "state")?;
        self.inner
            .log_step(
                &logger.get().inner,
                step,
                t_ns,
                &state,
                success,
                late_s,
                robot_s,
                prev_overhead_s,
            )
            .map_err(core_err)
    }

    /// Jerk of the executed (clamped) actions ((action unit)^2 / s^6), None before 4 ticks.
    #[getter]
    fn jerk(&self) -> Option<f64> {
        self.inner.jerk()
    }

    /// Ticks so far.
    #[getter]
    fn ticks(&self) -> u64 {
        self.inner.ticks()
    }

    /// Ticks that executed a planned action.
    #[getter]
    fn fresh(&self) -> u64 {
        self.inner.fresh()
    }

    /// Action size.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    fn __repr__(&self) -> String {
        format!(
            "ControlTick(dim={}, ticks={}, fresh={})",
            self.inner.dim(),
            self.inner.ticks(),
            self.inner.fresh()
        )
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(fourier_features, m)?)?;
    m.add_function(wrap_pyfunction!(resample_chunk, m)?)?;
    m.add_function(wrap_pyfunction!(horizon_labels, m)?)?;
    m.add_function(wrap_pyfunction!(window_horizon_labels, m)?)?;
    m.add_function(wrap_pyfunction!(interpolate, m)?)?;
    m.add_function(wrap_pyfunction!(interpolate_windows, m)?)?;
    m.add_function(wrap_pyfunction!(jerk, m)?)?;
    m.add_class::<ChunkResampler>()?;
    m.add_class::<JerkAccumulator>()?;
    m.add_class::<ActionScheduler>()?;
    m.add_class::<McapLogger>()?;
    m.add_class::<Ticker>()?;
    m.add_class::<ControlTick>()?;
    Ok(())
}
