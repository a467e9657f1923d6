//! # elasticflow-core
//!
//! The pure-Rust hot path of ElasticFlow, shared by the real-time runner and the training
//! pipeline (through the `elasticflow._core` Python module). Conventions follow the project's
//! docs/design.md:
//!
//! | module | concept |
//! | --- | --- |
//! | [`time_embedding`] | Gaussian Fourier features `[sin(2 pi x B), cos(2 pi x B)]` |
//! | [`interpolation`] | natural cubic / linear resampling of uniformly spaced knots |
//! | [`horizon`] | elastic control horizons: chunk discretisation, horizon labels |
//! | [`jerk`] | the jerk metric, batch and streaming |
//! | [`scheduler`] | the ring-buffer action scheduler between inference and the control tick |
//! | [`logger`] | MCAP logging from a background writer thread |
//! | [`control_tick`] | one control step: pop, clamp, jerk, log |
//! | [`ticker`] | the precise periodic timer of the control tick (sleep, then spin) |
//!
//! Arrays are flat row-major `f32` slices with their shape passed alongside; every fallible
//! function returns [`CoreError`] naming the offending argument and never panics on user input.

pub mod control_tick;
pub mod error;
pub mod horizon;
pub mod interpolation;
pub mod jerk;
pub mod logger;
pub mod scheduler;
pub mod ticker;
pub mod time_embedding;

pub use control_tick::ControlTick;
pub use error::{CoreError, Result};
pub use horizon::{
    chunk_resampler, horizon_labels, num_control_steps, resample_chunk, window_horizon_labels,
};
pub use interpolation::{interpolate_windows, Interpolation, Resampler};
pub use jerk::{jerk, JerkAccumulator};
pub use logger::{infer_schema, LogCompression, LoggerOptions, LoggerStats, McapLogger, WhenFull};
pub use scheduler::{ActionScheduler, PopStatus, SchedulerStats, SubmitReport};
pub use ticker::{TickInfo, Ticker};
pub use time_embedding::{fourier_features, fourier_features_into};
