//! The control tick's work in one place: pop the action due now from the [`ActionScheduler`],
//! clamp it to the robot's bounds, feed the streaming jerk metric, and log the step (action,
//! resulting observation, timing) through the [`McapLogger`].
//!
//! The real-time runner calls [`ControlTick::begin`] right after its [`crate::Ticker`] deadline
//! and [`ControlTick::log_step`] after the robot has stepped, so one control step costs two calls
//! into Rust and no Python-side payload building.

use crate::error::{check_len, CoreError, Result};
use crate::jerk::JerkAccumulator;
use crate::logger::McapLogger;
use crate::scheduler::{ActionScheduler, PopStatus};
use serde_json::{Map, Number, Value};

/// Bounds, jerk accumulator and counters of one run's control tick.
#[derive(Debug, Clone)]
pub struct ControlTick {
    low: Vec<f32>,
    high: Vec<f32>,
    control_hz: f64,
    jerk: JerkAccumulator,
    action: Vec<f32>,
    fresh: u64,
    ticks: u64,
}

fn number(x: f64, arg: &'static str, index: usize) -> Result<Value> {
    Number::from_f64(x)
        .map(Value::Number)
        .ok_or(CoreError::NonFinite { arg, index })
}

fn array(xs: &[f32], arg: &'static str) -> Result<Value> {
    xs.iter()
        .enumerate()
        .map(|(i, &x)| number(f64::from(x), arg, i))
        .collect::<Result<Vec<_>>>()
        .map(Value::Array)
}

impl ControlTick {
    /// A tick for `low.len()`-dimensional actions at `control_hz`; actions are clamped to
    /// `[low, high]` (finite, `low <= high`).
    pub fn new(low: &[f32], high: &[f32], control_hz: f64) -> Result<Self> {
        let dim = low.len();
        if dim == 0 {
            return Err(CoreError::value("low", "needs at least one dimension"));
        }
        check_len("high", high, dim)?;
        for (i, (&l, &h)) in low.iter().zip(high).enumerate() {
            if !l.is_finite() {
                return Err(CoreError::NonFinite {
                    arg: "low",
                    index: i,
                });
            }
            if !h.is_finite() {
                return Err(CoreError::NonFinite {
                    arg: "high",
                    index: i,
                });
            }
            if l > h {
                return Err(CoreError::value(
                    "low",
                    format!("low[{i}] = {l} is above high[{i}] = {h}"),
                ));
            }
        }
        if !(control_hz.is_finite() && control_hz > 0.0) {
            return Err(CoreError::value(
                "control_hz",
                format!("must be finite and > 0, got {control_hz}"),
            ));
        }
        Ok(ControlTick {
            low: low.to_vec(),
            high: high.to_vec(),
            control_hz,
            jerk: JerkAccumulator::new(dim, 1.0 / control_hz)?,
            action: vec![0.0; dim],
            fresh: 0,
            ticks: 0,
        })
    }

    /// Action size.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Pops the action of control step `step` (due at `step / control_hz`; popped at the middle
    /// of its period), clamps it, adds it to the jerk metric, and returns it with its status.
    pub fn begin(&mut self, scheduler: &ActionScheduler, step: u64) -> Result<(&[f32], PopStatus)> {
        if scheduler.dim() != self.dim() {
            return Err(CoreError::Shape {
                arg: "scheduler",
                expected: format!("{} action dimensions", self.dim()),
                got: format!("{}", scheduler.dim()),
            });
        }
        let t = (step as f64 + 0.5) / self.control_hz;
        let status = scheduler.pop_into(t, &mut self.action)?;
        for ((a, &l), &h) in self.action.iter_mut().zip(&self.low).zip(&self.high) {
            *a = a.clamp(l, h);
        }
        self.jerk.push(&self.action)?;
        self.ticks += 1;
        self.fresh += u64::from(status == PopStatus::Fresh);
        Ok((&self.action, status))
    }

    /// The action of the last [`begin`](Self::begin) (zeros before the first).
    pub fn action(&self) -> &[f32] {
        &self.action
    }

    /// Logs control step `step` at `t_ns`: `/action` (the last action sent), `/observation`
    /// (`state` read after it: the state at step `step + 1`, and the robot's success flag) and
    /// `/timing` (lateness of the tick, the robot's step time and the previous tick's own
    /// overhead, in milliseconds / microseconds).
    #[allow(clippy::too_many_arguments)]
    pub fn log_step(
        &self,
        logger: &McapLogger,
        step: u64,
        t_ns: u64,
        state: &[f32],
        success: Option<bool>,
        late_s: f64,
        robot_s: f64,
        prev_overhead_s: f64,
    ) -> Result<()> {
        let mut a = Map::with_capacity(2);
        a.insert("step".into(), Value::from(step));
        a.insert("action".into(), array(&self.action, "action")?);
        logger.log("/action", t_ns, Value::Object(a))?;
        let mut o = Map::with_capacity(3);
        o.insert("step".into(), Value::from(step + 1));
        o.insert("state".into(), array(state, "state")?);
        o.insert("success".into(), success.map_or(Value::Null, Value::Bool));
        logger.log("/observation", t_ns, Value::Object(o))?;
        let mut t = Map::with_capacity(4);
        t.insert("step".into(), Value::from(step));
        t.insert("late_ms".into(), number(late_s * 1e3, "late_s", 0)?);
        t.insert("robot_ms".into(), number(robot_s * 1e3, "robot_s", 0)?);
        t.insert(
            "prev_overhead_us".into(),
            number(prev_overhead_s * 1e6, "prev_overhead_s", 0)?,
        );
        logger.log("/timing", t_ns, Value::Object(t))
    }

    /// Jerk of the executed (clamped) actions so far, `None` before 4 ticks.
    pub fn jerk(&self) -> Option<f64> {
        self.jerk.value()
    }

    /// Ticks so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Ticks that executed a planned (fresh) action.
    pub fn fresh(&self) -> u64 {
        self.fresh
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jerk::jerk;
    use crate::logger::LoggerOptions;

    #[test]
    fn clamps_counts_and_measures_jerk() {
        let hz = 80.0;
        let sch = ActionScheduler::new(2, 64, hz, 0).unwrap();
        let rows: Vec<f32> = (0..20).flat_map(|i| [i as f32 * 0.2 - 1.5, 0.5]).collect();
        sch.submit(&rows, 20, 0.0).unwrap();
        let mut tick = ControlTick::new(&[-1.0, -1.0], &[1.0, 0.25], hz).unwrap();
        let mut seen = Vec::new();
        for k in 0..25 {
            let (a, st) = tick.begin(&sch, k).unwrap();
            assert!(a[0] >= -1.0 && a[0] <= 1.0 && a[1] <= 0.25);
            assert_eq!(st == PopStatus::Fresh, k < 20, "step {k}");
            seen.extend_from_slice(a);
        }
        assert_eq!(seen[0], -1.0); // -1.5 clamped
        assert_eq!(seen[1], 0.25); // 0.5 clamped
        assert_eq!((tick.ticks(), tick.fresh()), (25, 20));
        let batch = jerk(&seen, 25, 2, 1.0 / hz).unwrap();
        let streamed = tick.jerk().unwrap();
        assert!((batch - streamed).abs() <= 1e-9 * batch.abs().max(1.0));
    }

    #[test]
    fn bad_arguments_name_themselves() {
        let e = ControlTick::new(&[0.0, 1.0], &[1.0], 80.0).unwrap_err();
        assert_eq!(e.arg(), Some("high"));
        let e = ControlTick::new(&[2.0], &[1.0], 80.0).unwrap_err();
        assert_eq!(e.arg(), Some("low"));
        let e = ControlTick::new(&[f32::NAN], &[1.0], 80.0).unwrap_err();
        assert_eq!(e.arg(), Some("low"));
        let e = ControlTick::new(&[0.0], &[1.0], 0.0).unwrap_err();
        assert_eq!(e.arg(), Some("control_hz"));
        let sch = ActionScheduler::new(3, 8, 80.0, 0).unwrap();
        let mut t = ControlTick::new(&[0.0], &[1.0], 80.0).unwrap();
        assert_eq!(t.begin(&sch, 0).unwrap_err().arg(), Some("scheduler"));
    }

    #[test]
    fn logs_three_topics_and_rejects_nan_state() {
        let dir = tempfile::tempdir().unwrap();
        let log = McapLogger::create(dir.path().join("t.mcap"), LoggerOptions::default()).unwrap();
        let sch = ActionScheduler::new(1, 8, 80.0, 0).unwrap();
        let mut tick = ControlTick::new(&[-1.0], &[1.0], 80.0).unwrap();
        tick.begin(&sch, 0).unwrap();
        tick.log_step(&log, 0, 1, &[0.5, 1.0], Some(false), 1e-4, 5e-4, 2e-5)
            .unwrap();
        let e = tick
            .log_step(&log, 1, 2, &[f32::NAN, 1.0], None, 0.0, 0.0, 0.0)
            .unwrap_err();
        assert_eq!(e.arg(), Some("state"));
        log.close().unwrap();
        // /action, /observation and /timing of step 0; the NaN step stopped at /observation.
        assert_eq!(log.stats().written, 4);
    }
}
