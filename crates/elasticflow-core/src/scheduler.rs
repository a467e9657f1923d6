//! The action scheduler (docs/design.md section 6): a ring buffer of future control steps between the
//! inference thread, which submits resampled chunks, and the control tick, which pops the action
//! due now.
//!
//! Time is discretised to the control grid: step `k` is due at `k / control_hz` seconds (on the
//! caller's clock, e.g. `time.monotonic()`). A chunk submitted with `t_start_s` puts row `i` at
//! step `round(t_start_s * control_hz) + i`.
//!
//! * `submit` drops rows whose step was already popped (inference delay: they are in the past),
//!   keeps what is buffered before the chunk's first step, cross-fades the first `blend_steps`
//!   overlapping steps from the old plan to the new one, and replaces the rest of the old plan.
//! * `pop(t_now_s)` returns the action of step `floor(t_now_s * control_hz)`. With nothing
//!   buffered for that step it *holds the last action* (an underrun). Steps left behind because
//!   the caller popped late are discarded (counted as skipped). A second pop within the same step
//!   returns the same action and counts nothing.
//!
//! Every submitted row ends up in exactly one counter or is still pending:
//! `submitted_steps = dropped + truncated + overwritten + executed + skipped + pending`.
//!
//! One thread may submit while another pops: both take one mutex for a few microseconds at most
//! (`submit` copies and blends at most `capacity x dim` floats; `pop_into` copies `dim` floats and
//! allocates nothing).

use crate::error::{check_finite, check_finite_scalar, check_positive, CoreError, Result};
use std::sync::{Mutex, MutexGuard};

/// Counters of an [`ActionScheduler`] since construction (or the last [`ActionScheduler::reset`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SchedulerStats {
    /// Chunks passed to `submit`.
    pub chunks: u64,
    /// Rows passed to `submit`, in total.
    pub submitted_steps: u64,
    /// Rows dropped at submit because their step had already been popped.
    pub dropped: u64,
    /// Rows that did not fit in the buffer's capacity.
    pub truncated: u64,
    /// Buffered steps replaced (blended or discarded) by a newer chunk.
    pub overwritten: u64,
    /// Pops that returned a buffered action for their step.
    pub executed: u64,
    /// Pops that found nothing for their step and held the last action.
    pub underruns: u64,
    /// Buffered steps discarded because the caller popped a later step first.
    pub skipped: u64,
}

/// What a pop returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PopStatus {
    /// The buffered action for this step.
    Fresh,
    /// Nothing was buffered for this step: the last action is held.
    Underrun,
    /// This step was already popped: the same action again, nothing counted.
    Repeat,
}

/// What a submit did with the chunk's rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SubmitReport {
    /// Rows now buffered.
    pub accepted: usize,
    /// Rows in the past (dropped).
    pub dropped: usize,
    /// Rows beyond the capacity (truncated).
    pub truncated: usize,
    /// Previously buffered steps replaced by this chunk.
    pub overwritten: usize,
}

#[derive(Debug)]
struct State {
    /// `capacity x dim`; step `s` lives in slot `s.rem_euclid(capacity)`.
    buf: Vec<f32>,
    /// Whether the slot holds a submitted action (false: a gap between two plans).
    valid: Vec<bool>,
    /// Step of the first pending slot.
    start: i64,
    /// Pending slots, `start .. start + len`.
    len: usize,
    last: Vec<f32>,
    last_step: Option<i64>,
    stats: SchedulerStats,
}

/// Ring buffer of scheduled actions. See the module documentation for the semantics.
#[derive(Debug)]
pub struct ActionScheduler {
    dim: usize,
    capacity: usize,
    control_hz: f64,
    blend_steps: usize,
    state: Mutex<State>,
}

/// Largest |t * control_hz| accepted, so step indices stay exact in f64 and i64.
const MAX_STEP: f64 = 1.0e15;

impl ActionScheduler {
    /// A scheduler for `dim`-dimensional actions holding at most `capacity` future steps at
    /// `control_hz`, cross-fading `blend_steps` steps when a chunk replaces buffered ones.
    pub fn new(dim: usize, capacity: usize, control_hz: f64, blend_steps: usize) -> Result<Self> {
        if dim == 0 {
            return Err(CoreError::value("dim", "must be >= 1"));
        }
        if capacity == 0 {
            return Err(CoreError::value("capacity", "must be >= 1"));
        }
        crate::error::check_size("capacity", capacity, dim, 1)?;
        check_positive("control_hz", control_hz)?;
        if blend_steps > capacity {
            return Err(CoreError::value(
                "blend_steps",
                format!("must be <= capacity ({capacity}), got {blend_steps}"),
            ));
        }
        Ok(ActionScheduler {
            dim,
            capacity,
            control_hz,
            blend_steps,
            state: Mutex::new(State {
                buf: vec![0.0; capacity * dim],
                valid: vec![false; capacity],
                start: 0,
                len: 0,
                last: vec![0.0; dim],
                last_step: None,
                stats: SchedulerStats::default(),
            }),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // Nothing panics while holding the lock; recover the data if it ever did.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn step_of(&self, arg: &'static str, t_s: f64) -> Result<f64> {
        check_finite_scalar(arg, t_s)?;
        let x = t_s * self.control_hz;
        if x.abs() > MAX_STEP {
            return Err(CoreError::value(
                arg,
                format!("time {t_s} s is out of range at {} Hz", self.control_hz),
            ));
        }
        Ok(x)
    }

    fn slot(&self, step: i64) -> usize {
        step.rem_euclid(self.capacity as i64) as usize
    }

    /// Schedules a row-major chunk `[rows, dim]` whose row `i` is due at
    /// `t_start_s + i / control_hz`. Validates everything before changing anything.
    pub fn submit(&self, chunk: &[f32], rows: usize, t_start_s: f64) -> Result<SubmitReport> {
        if rows == 0 {
            return Err(CoreError::value("chunk", "needs at least one step"));
        }
        crate::error::check_matrix("chunk", chunk, rows, self.dim)?;
        check_finite("chunk", chunk)?;
        let s0 = self.step_of("t_start_s", t_start_s)?.round() as i64;
        let dim = self.dim;
        let mut st = self.lock();
        st.stats.chunks += 1;
        st.stats.submitted_steps += rows as u64;

        let first_allowed = st.last_step.map_or(i64::MIN, |s| s + 1);
        let a = s0.max(first_allowed);
        let dropped = (a - s0).clamp(0, rows as i64) as usize;
        st.stats.dropped += dropped as u64;
        let mut report = SubmitReport {
            accepted: 0,
            dropped,
            truncated: 0,
            overwritten: 0,
        };
        if dropped == rows {
            return Ok(report);
        }
        let e = s0 + rows as i64;
        let (old_start, old_end) = (st.start, st.start + st.len as i64);
        let has_old = st.len > 0;
        let new_start = if has_old && old_start < a {
            old_start
        } else {
            a
        };
        let mut end = e.min(new_start + self.capacity as i64);
        if end <= a {
            // A gap longer than the buffer: the chunk cannot be placed behind what is pending.
            end = a;
        }
        report.truncated = (e - end) as usize;
        st.stats.truncated += report.truncated as u64;

        // Old steps at or after `a` are replaced; count the ones that held real actions.
        let overlap_start = old_start.max(a);
        if has_old {
            for step in overlap_start..old_end {
                if st.valid[self.slot(step)] {
                    report.overwritten += 1;
                }
            }
        }
        st.stats.overwritten += report.overwritten as u64;
        if end == a {
            return Ok(report);
        }

        // Gap between the end of the old plan and the new chunk: no actions there.
        if has_old {
            for step in old_end..a {
                let s = self.slot(step);
                st.valid[s] = false;
            }
        }
        let blend = self.blend_steps as i64;
        for step in a..end {
            let row = (step - s0) as usize;
            let src = &chunk[row * dim..(row + 1) * dim];
            let s = self.slot(step);
            let in_old = has_old && step >= old_start && step < old_end && st.valid[s];
            let k = step - overlap_start;
            let dst = &mut st.buf[s * dim..(s + 1) * dim];
            if in_old && k < blend {
                let alpha = (k + 1) as f32 / (blend + 1) as f32;
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = (1.0 - alpha) * *d + alpha * v;
                }
            } else {
                dst.copy_from_slice(src);
            }
            st.valid[s] = true;
        }
        st.start = new_start;
        st.len = (end - new_start) as usize;
        report.accepted = (end - a) as usize;
        Ok(report)
    }

    /// Writes the action due at `t_now_s` into `out` (length `dim`) and says where it came from.
    /// Allocates nothing.
    pub fn pop_into(&self, t_now_s: f64, out: &mut [f32]) -> Result<PopStatus> {
        crate::error::check_len("out", out, self.dim)?;
        let k = (self.step_of("t_now_s", t_now_s)? + 1e-6).floor() as i64;
        let dim = self.dim;
        let mut st = self.lock();
        let status = if st.last_step.is_some_and(|s| k <= s) {
            PopStatus::Repeat
        } else {
            if st.len > 0 && st.start < k {
                let n = ((k - st.start) as usize).min(st.len);
                let mut skipped = 0u64;
                for step in st.start..st.start + n as i64 {
                    if st.valid[self.slot(step)] {
                        skipped += 1;
                    }
                }
                st.stats.skipped += skipped;
                st.start += n as i64;
                st.len -= n;
            }
            let mut status = PopStatus::Underrun;
            if st.len > 0 && st.start == k {
                let s = self.slot(k);
                if st.valid[s] {
                    let State { buf, last, .. } = &mut *st;
                    last.copy_from_slice(&buf[s * dim..(s + 1) * dim]);
                    status = PopStatus::Fresh;
                }
                st.start += 1;
                st.len -= 1;
            }
            match status {
                PopStatus::Fresh => st.stats.executed += 1,
                _ => st.stats.underruns += 1,
            }
            st.last_step = Some(k);
            status
        };
        out.copy_from_slice(&st.last);
        Ok(status)
    }

    /// The action due at `t_now_s` (see [`ActionScheduler::pop_into`]).
    pub fn pop(&self, t_now_s: f64) -> Result<(Vec<f32>, PopStatus)> {
        let mut out = vec![0.0; self.dim];
        let status = self.pop_into(t_now_s, &mut out)?;
        Ok((out, status))
    }

    /// Sets the action held on underruns until the next fresh pop (e.g. a zero delta, or the
    /// robot's current command). Starts as zeros.
    pub fn set_hold_action(&self, action: &[f32]) -> Result<()> {
        crate::error::check_len("action", action, self.dim)?;
        check_finite("action", action)?;
        self.lock().last.copy_from_slice(action);
        Ok(())
    }

    /// The last action popped (or the hold action).
    pub fn last_action(&self) -> Vec<f32> {
        self.lock().last.clone()
    }

    /// Number of buffered future steps (including gap steps between plans).
    pub fn pending(&self) -> usize {
        self.lock().len
    }

    /// Time (s) of the last buffered step, `None` if nothing is buffered.
    pub fn buffered_until_s(&self) -> Option<f64> {
        let st = self.lock();
        (st.len > 0).then(|| (st.start + st.len as i64 - 1) as f64 / self.control_hz)
    }

    /// The counters.
    pub fn stats(&self) -> SchedulerStats {
        self.lock().stats
    }

    /// Discards every pending step (counted as overwritten); keeps the counters and the clock.
    pub fn clear(&self) {
        let mut st = self.lock();
        let mut n = 0;
        for step in st.start..st.start + st.len as i64 {
            if st.valid[self.slot(step)] {
                n += 1;
            }
        }
        st.stats.overwritten += n;
        st.len = 0;
    }

    /// Back to the freshly constructed state: empty, zero hold action, zero counters, no clock.
    pub fn reset(&self) {
        let mut st = self.lock();
        st.len = 0;
        st.start = 0;
        st.last.iter_mut().for_each(|v| *v = 0.0);
        st.last_step = None;
        st.stats = SchedulerStats::default();
    }

    /// Action dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Maximum number of buffered steps.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Control rate in Hz.
    pub fn control_hz(&self) -> f64 {
        self.control_hz
    }
    /// Steps cross-faded when a chunk replaces buffered steps.
    pub fn blend_steps(&self) -> usize {
        self.blend_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::sync::Arc;

    const HZ: f64 = 10.0;

    fn ramp(rows: usize, base: f32) -> Vec<f32> {
        (0..rows).map(|i| base + i as f32).collect()
    }

    fn conserved(s: &SchedulerStats, pending_valid: u64) -> bool {
        s.submitted_steps
            == s.dropped + s.truncated + s.overwritten + s.executed + s.skipped + pending_valid
    }

    /// Pops steps `range` of a 1-D scheduler: (value, status) of each.
    fn pops(sch: &ActionScheduler, range: std::ops::Range<i64>) -> Vec<(f32, PopStatus)> {
        range
            .map(|i| {
                let (a, s) = sch.pop(i as f64 / HZ).unwrap();
                (a[0], s)
            })
            .collect()
    }

    #[test]
    fn pops_in_order_then_holds_on_underrun() {
        let sch = ActionScheduler::new(1, 16, HZ, 0).unwrap();
        sch.submit(&ramp(3, 10.0), 3, 0.0).unwrap();
        let got = pops(&sch, 0..5);
        use PopStatus::*;
        assert_eq!(
            got,
            vec![
                (10.0, Fresh),
                (11.0, Fresh),
                (12.0, Fresh),
                (12.0, Underrun),
                (12.0, Underrun)
            ]
        );
        let s = sch.stats();
        assert_eq!((s.executed, s.underruns), (3, 2));
        assert!(conserved(&s, 0));
    }

    #[test]
    fn repeated_pop_in_the_same_step_counts_nothing() {
        let sch = ActionScheduler::new(1, 8, HZ, 0).unwrap();
        sch.submit(&ramp(2, 1.0), 2, 0.0).unwrap();
        assert_eq!(sch.pop(0.0).unwrap(), (vec![1.0], PopStatus::Fresh));
        assert_eq!(sch.pop(0.05).unwrap(), (vec![1.0], PopStatus::Repeat));
        assert_eq!(sch.pop(0.1).unwrap(), (vec![2.0], PopStatus::Fresh));
        assert_eq!(sch.stats().executed, 2);
    }

    #[test]
    fn late_chunks_drop_their_past_steps() {
        let sch = ActionScheduler::new(1, 16, HZ, 0).unwrap();
        sch.pop(0.0).unwrap();
        sch.pop(0.1).unwrap();
        sch.pop(0.2).unwrap(); // steps 0..=2 are past
        let r = sch.submit(&ramp(5, 0.0), 5, 0.0).unwrap(); // rows for steps 0..5
        assert_eq!((r.dropped, r.accepted), (3, 2));
        assert_eq!(sch.pop(0.3).unwrap().0, vec![3.0]);
    }

    #[test]
    fn overlap_is_cross_faded_then_replaced() {
        let sch = ActionScheduler::new(1, 32, HZ, 3).unwrap();
        sch.submit(&[0.0; 10], 10, 0.0).unwrap();
        // New plan of ones from step 2: weights 1/4, 2/4, 3/4, then 1.
        let r = sch.submit(&[1.0; 6], 6, 0.2).unwrap();
        assert_eq!(r.overwritten, 8); // old steps 2..10 replaced
        let vals: Vec<f32> = (0..9)
            .map(|i| sch.pop(i as f64 / HZ).unwrap().0[0])
            .collect();
        assert_eq!(vals, vec![0.0, 0.0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0, 1.0]);
        let s = sch.stats();
        assert_eq!(s.underruns, 1); // the new plan ends at step 7, the old tail is gone
        assert!(conserved(&s, 0));
    }

    #[test]
    fn gap_between_plans_underruns() {
        let sch = ActionScheduler::new(1, 32, HZ, 2).unwrap();
        sch.submit(&[5.0; 2], 2, 0.0).unwrap(); // steps 0, 1
        sch.submit(&[7.0; 2], 2, 0.4).unwrap(); // steps 4, 5: steps 2, 3 are a gap
        let got = pops(&sch, 0..6);
        use PopStatus::*;
        assert_eq!(
            got,
            vec![
                (5.0, Fresh),
                (5.0, Fresh),
                (5.0, Underrun),
                (5.0, Underrun),
                (7.0, Fresh),
                (7.0, Fresh)
            ]
        );
    }

    #[test]
    fn late_pops_skip_and_capacity_truncates() {
        let sch = ActionScheduler::new(2, 4, HZ, 0).unwrap();
        let chunk: Vec<f32> = (0..12).map(|i| i as f32).collect(); // 6 rows
        let r = sch.submit(&chunk, 6, 0.0).unwrap();
        assert_eq!((r.accepted, r.truncated), (4, 2));
        assert_eq!(sch.pop(0.2).unwrap().0, vec![4.0, 5.0]); // steps 0, 1 skipped
        let s = sch.stats();
        assert_eq!((s.skipped, s.executed), (2, 1));
        assert!(conserved(&s, 1));
        assert_eq!(sch.buffered_until_s(), Some(0.3));
    }

    #[test]
    fn negative_and_unaligned_times() {
        let sch = ActionScheduler::new(1, 8, HZ, 0).unwrap();
        sch.submit(&ramp(4, 0.0), 4, -0.1).unwrap(); // steps -1..=2
        assert_eq!(sch.pop(-0.1).unwrap().0, vec![0.0]);
        // 0.04 s rounds to step 0 on submit; pops use floor (step due now).
        sch.submit(&[9.0], 1, 0.04).unwrap();
        assert_eq!(sch.pop(0.099).unwrap().0, vec![9.0]);
    }

    #[test]
    fn bad_input_changes_nothing() {
        assert_eq!(
            ActionScheduler::new(0, 4, HZ, 0).unwrap_err().arg(),
            Some("dim")
        );
        assert_eq!(
            ActionScheduler::new(1, 0, HZ, 0).unwrap_err().arg(),
            Some("capacity")
        );
        assert_eq!(
            ActionScheduler::new(1, 4, 0.0, 0).unwrap_err().arg(),
            Some("control_hz")
        );
        assert_eq!(
            ActionScheduler::new(1, 4, HZ, 5).unwrap_err().arg(),
            Some("blend_steps")
        );
        let sch = ActionScheduler::new(2, 4, HZ, 0).unwrap();
        sch.submit(&[1.0, 2.0], 1, 0.0).unwrap();
        assert_eq!(
            sch.submit(&[1.0, f32::NAN], 1, 0.0).unwrap_err().arg(),
            Some("chunk")
        );
        assert_eq!(
            sch.submit(&[1.0, 2.0, 3.0], 1, 0.0).unwrap_err().arg(),
            Some("chunk")
        );
        assert_eq!(sch.submit(&[], 0, 0.0).unwrap_err().arg(), Some("chunk"));
        assert_eq!(
            sch.submit(&[1.0, 2.0], 1, f64::NAN).unwrap_err().arg(),
            Some("t_start_s")
        );
        assert_eq!(
            sch.submit(&[1.0, 2.0], 1, 1e300).unwrap_err().arg(),
            Some("t_start_s")
        );
        assert_eq!(sch.pop(f64::INFINITY).unwrap_err().arg(), Some("t_now_s"));
        assert_eq!(
            sch.set_hold_action(&[0.0]).unwrap_err().arg(),
            Some("action")
        );
        assert_eq!(sch.pending(), 1);
        assert_eq!(sch.stats().chunks, 1);
        assert_eq!(sch.pop(0.0).unwrap(), (vec![1.0, 2.0], PopStatus::Fresh));
    }

    #[test]
    fn hold_action_clear_and_reset() {
        let sch = ActionScheduler::new(1, 4, HZ, 0).unwrap();
        sch.set_hold_action(&[3.0]).unwrap();
        assert_eq!(sch.pop(0.0).unwrap(), (vec![3.0], PopStatus::Underrun));
        sch.submit(&[1.0, 1.0], 2, 0.1).unwrap();
        sch.clear();
        assert_eq!(sch.stats().overwritten, 2);
        sch.reset();
        assert_eq!(sch.stats(), SchedulerStats::default());
        assert_eq!(sch.last_action(), vec![0.0]);
    }

    #[test]
    fn concurrent_submit_and_pop_keep_the_books() {
        let sch = Arc::new(ActionScheduler::new(4, 64, 1000.0, 4).unwrap());
        let producer = {
            let sch = Arc::clone(&sch);
            std::thread::spawn(move || {
                for i in 0..2000 {
                    let t = i as f64 * 0.004;
                    let chunk = vec![i as f32; 40 * 4];
                    sch.submit(&chunk, 40, t).unwrap();
                }
            })
        };
        let mut out = [0.0f32; 4];
        for k in 0..8000 {
            sch.pop_into(k as f64 / 1000.0, &mut out).unwrap();
            // Every row is written whole under the lock: a pop never sees a torn row.
            assert!(out.iter().all(|&v| v == out[0]), "{out:?}");
        }
        producer.join().unwrap();
        let st = sch.stats();
        let pending_valid = {
            let s = sch.lock();
            (s.start..s.start + s.len as i64)
                .filter(|&step| s.valid[sch.slot(step)])
                .count() as u64
        };
        assert!(conserved(&st, pending_valid), "{st:?}");
        assert_eq!(st.chunks, 2000);
    }

    proptest! {
        #[test]
        fn books_balance_under_random_traffic(
            ops in prop::collection::vec((any::<bool>(), 0i64..60, 1usize..12), 1..80),
            capacity in 1usize..20,
            blend in 0usize..4,
        ) {
            let sch = ActionScheduler::new(1, capacity, HZ, blend.min(capacity)).unwrap();
            let mut now = 0i64;
            for (is_pop, t, rows) in ops {
                if is_pop {
                    now += (t % 4) + 1;
                    let (a, _) = sch.pop(now as f64 / HZ).unwrap();
                    prop_assert!(a[0].is_finite());
                } else {
                    sch.submit(&vec![t as f32; rows], rows, (now + t % 8 - 2) as f64 / HZ).unwrap();
                }
                prop_assert!(sch.pending() <= capacity);
            }
            let st = sch.stats();
            let pending_valid = {
                let s = sch.lock();
                (s.start..s.start + s.len as i64).filter(|&step| s.valid[sch.slot(step)]).count() as u64
            };
            prop_assert!(conserved(&st, pending_valid), "{:?}", st);
        }
    }
}
