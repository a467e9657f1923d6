//! A precise periodic timer for the control tick (docs/design.md section 6).
//!
//! Tick `k` is due at `start + k / control_hz` on the monotonic clock ([`Instant`]), so the
//! deadlines never drift however late a single tick is. [`Ticker::wait`] sleeps
//! (`std::thread::sleep`) until `spin_s` before the deadline, then busy-waits the rest
//! (`std::hint::spin_loop`), which makes the tick start within a few microseconds of its deadline
//! instead of the tens to hundreds of microseconds a plain sleep overshoots by.
//!
//! A timer that has fallen more than one whole period behind does not try to catch up with a
//! burst of back-to-back ticks: it jumps to the most recent deadline not after now and counts the
//! ticks it skipped.

use crate::error::{CoreError, Result};
use std::time::{Duration, Instant};

/// Lowest accepted control rate (Hz): a period of at most 10^6 s (about 11.6 days).
pub const MIN_CONTROL_HZ: f64 = 1e-6;
/// Highest accepted control rate (Hz): a period of at least 1 ns, the clock's resolution.
pub const MAX_CONTROL_HZ: f64 = 1e9;
/// Longest accepted spin window (s).
pub const MAX_SPIN_S: f64 = 1e6;

/// What one [`Ticker::wait`] returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickInfo {
    /// Index of the tick that is due now (its deadline is `start + index / control_hz`).
    pub index: u64,
    /// How late the return is against that tick's deadline, in seconds (`>= 0`).
    pub lateness_s: f64,
    /// Ticks skipped by this call because the timer was more than one period behind (0 normally).
    pub skipped: u64,
}

/// Periodic timer: call [`start`](Ticker::start) once, then [`wait`](Ticker::wait) at the top of
/// every control tick.
#[derive(Clone, Debug)]
pub struct Ticker {
    control_hz: f64,
    period_s: f64,
    spin: Duration,
    start: Option<Instant>,
    /// Index of the next tick `wait` returns (unless it has to skip).
    index: u64,
    total_skipped: u64,
}

impl Ticker {
    /// A timer at `control_hz` (Hz, finite, in `[1e-6, 1e9]`) that busy-waits the last `spin_s`
    /// seconds (finite, `>= 0`) before each deadline. It is not started.
    pub fn new(control_hz: f64, spin_s: f64) -> Result<Self> {
        if !control_hz.is_finite() || control_hz <= 0.0 {
            return Err(CoreError::value(
                "control_hz",
                format!("must be finite and > 0, got {control_hz}"),
            ));
        }
        if !(MIN_CONTROL_HZ..=MAX_CONTROL_HZ).contains(&control_hz) {
            return Err(CoreError::value(
                "control_hz",
                format!("must be in [{MIN_CONTROL_HZ:e}, {MAX_CONTROL_HZ:e}] Hz, got {control_hz}"),
            ));
        }
        if !spin_s.is_finite() || spin_s < 0.0 {
            return Err(CoreError::value(
                "spin_s",
                format!("must be finite and >= 0, got {spin_s}"),
            ));
        }
        if spin_s > MAX_SPIN_S {
            return Err(CoreError::value(
                "spin_s",
                format!("must be <= {MAX_SPIN_S:e} s, got {spin_s}"),
            ));
        }
        Ok(Ticker {
            control_hz,
            period_s: 1.0 / control_hz,
            spin: Duration::from_secs_f64(spin_s),
            start: None,
            index: 0,
            total_skipped: 0,
        })
    }

    /// (Re)starts the timer now: tick 0 is due immediately; the tick index and the skipped
    /// total go back to 0.
    pub fn start(&mut self) {
        self.start_at(Instant::now());
    }

    fn start_at(&mut self, now: Instant) -> Instant {
        self.start = Some(now);
        self.index = 0;
        self.total_skipped = 0;
        now
    }

    /// Time of tick `index` after the start. Exact to the nanosecond (`index / control_hz` in
    /// `f64`, not a sum of rounded periods), saturating instead of overflowing.
    fn offset(&self, index: u64) -> Duration {
        Duration::try_from_secs_f64(index as f64 / self.control_hz).unwrap_or(Duration::MAX)
    }

    /// Waits for the next tick and returns it. Starts the timer first if it was not started.
    ///
    /// Sleeps until `spin_s` before the tick's deadline, then spins until the deadline. If the
    /// timer is already a whole period or more behind (the previous tick overran), it returns at
    /// once with the most recent tick whose deadline has passed, counting the ones in between as
    /// skipped. A tick less than a period late is returned at once, unskipped, with its lateness.
    pub fn wait(&mut self) -> TickInfo {
        let start = match self.start {
            Some(s) => s,
            None => self.start_at(Instant::now()),
        };
        let now = Instant::now();
        let elapsed = now.saturating_duration_since(start);
        let mut index = self.index;
        let mut skipped = 0;
        if elapsed >= self.offset(index.saturating_add(1)) {
            // Behind by a whole period or more: jump to floor(elapsed / period), correcting the
            // float estimate so that offset(k) <= elapsed < offset(k + 1).
            let mut k = (elapsed.as_secs_f64() * self.control_hz).floor() as u64;
            while k > 0 && self.offset(k) > elapsed {
                k -= 1;
            }
            while k < u64::MAX && self.offset(k + 1) <= elapsed {
                k += 1;
            }
            let k = k.max(index.saturating_add(1));
            skipped = k - index;
            self.total_skipped = self.total_skipped.saturating_add(skipped);
            index = k;
        }
        let deadline = start.checked_add(self.offset(index));
        let lateness = match deadline {
            Some(deadline) if now < deadline => {
                if let Some(wake) = deadline.checked_sub(self.spin) {
                    if let Some(sleep) = wake.checked_duration_since(now) {
                        if !sleep.is_zero() {
                            std::thread::sleep(sleep);
                        }
                    }
                }
                let mut t = Instant::now();
                while t < deadline {
                    std::hint::spin_loop();
                    t = Instant::now();
                }
                t.saturating_duration_since(deadline)
            }
            Some(deadline) => now.saturating_duration_since(deadline),
            None => Duration::ZERO, // unreachable in practice: ~10^19 s after the start
        };
        self.index = index.saturating_add(1);
        TickInfo {
            index,
            lateness_s: lateness.as_secs_f64(),
            skipped,
        }
    }

    /// Seconds since the start (0.0 before the timer is started).
    pub fn now_s(&self) -> f64 {
        self.start.map_or(0.0, |s| s.elapsed().as_secs_f64())
    }

    /// The instant tick 0 was due, if started.
    pub fn start_instant(&self) -> Option<Instant> {
        self.start
    }

    /// Whether [`start`](Ticker::start) (or a first [`wait`](Ticker::wait)) happened.
    pub fn is_started(&self) -> bool {
        self.start.is_some()
    }

    /// The tick period `1 / control_hz`, in seconds.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// The tick rate, in Hz.
    pub fn control_hz(&self) -> f64 {
        self.control_hz
    }

    /// The busy-wait window before each deadline, in seconds.
    pub fn spin_s(&self) -> f64 {
        self.spin.as_secs_f64()
    }

    /// Index of the next tick (the one the next `wait` returns unless it has to skip).
    pub fn index(&self) -> u64 {
        self.index
    }

    /// Ticks skipped since the start.
    pub fn total_skipped(&self) -> u64 {
        self.total_skipped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::thread::sleep;

    fn percentile(v: &[f64], q: f64) -> f64 {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[((s.len() - 1) as f64 * q).round() as usize]
    }

    #[test]
    fn ticks_are_periodic_consecutive_and_on_time() {
        // 50 Hz: a 20 ms period, so the test thread losing the CPU for a few milliseconds on
        // a busy 2-core machine (seen: 7 ms) is lateness, not a skipped tick. Worst-case
        // jitter is measured by the benchmarks (docs/runtime.md), not asserted here.
        const HZ: f64 = 50.0;
        const N: u64 = 40;
        let mut t = Ticker::new(HZ, 0.0005).unwrap();
        t.start();
        let origin = t.start_instant().unwrap();
        let mut returns = Vec::new();
        let mut lateness = Vec::new();
        for want in 0..N {
            let info = t.wait();
            let at = Instant::now();
            assert_eq!(info.index, want, "tiny work must never skip");
            assert_eq!(info.skipped, 0);
            assert!(info.lateness_s >= 0.0);
            // Never early: the return is at or after the tick's deadline.
            let deadline = origin + Duration::from_secs_f64(want as f64 / HZ);
            assert!(at >= deadline, "tick {want} returned before its deadline");
            returns.push(at);
            lateness.push(info.lateness_s);
            std::hint::black_box((0..100).sum::<u64>()); // a tiny bit of work
        }
        assert_eq!(t.index(), N);
        assert_eq!(t.total_skipped(), 0);
        let span = returns[N as usize - 1]
            .duration_since(returns[0])
            .as_secs_f64();
        let mean_period = span / (N - 1) as f64;
        assert!(
            (mean_period * HZ - 1.0).abs() < 0.05,
            "mean period {mean_period} s vs {} s",
            1.0 / HZ
        );
        let max = lateness.iter().copied().fold(0.0, f64::max);
        assert!(
            max < 1.0 / HZ,
            "max lateness {max} s: a tick was a whole period late"
        );
        // Loose: the median tick is well within a millisecond of its deadline on a busy machine.
        assert!(percentile(&lateness, 0.5) < 1e-3, "{lateness:?}");
        // The whole run took ~(N - 1) periods: the timer waited instead of returning at once.
        assert!(span >= (N - 1) as f64 / HZ * 0.99);
    }

    #[test]
    fn falling_behind_skips_to_the_latest_deadline_instead_of_catching_up() {
        const HZ: f64 = 100.0;
        let period = 1.0 / HZ;
        let mut t = Ticker::new(HZ, 0.0005).unwrap();
        t.start();
        let origin = t.start_instant().unwrap();
        for want in 0..5 {
            assert_eq!(t.wait().index, want);
        }
        // The body of tick 4 overruns by 3.5 periods: ticks 5 and 6 are missed; tick 7's
        // deadline (at 7 periods) is the most recent one when wait is called at ~7.5 periods.
        sleep(Duration::from_secs_f64(3.5 * period));
        let info = t.wait();
        let elapsed = origin.elapsed().as_secs_f64();
        let expected = (elapsed / period).floor() as u64;
        assert!(info.skipped >= 2, "{info:?}");
        assert_eq!(
            info.index,
            5 + info.skipped,
            "index jumps by the skipped ticks"
        );
        // Allow for the moment between wait's clock read and ours crossing a tick boundary.
        assert!(
            info.index == expected || info.index + 1 == expected,
            "{info:?} vs floor(elapsed / period) = {expected}"
        );
        assert!(info.lateness_s < period, "{info:?}");
        assert_eq!(t.total_skipped(), info.skipped);
        // On a quiet machine exactly ticks 5 and 6 are skipped.
        if elapsed < 7.9 * period {
            assert_eq!((info.index, info.skipped), (7, 2), "{info:?}");
        }
        // Afterwards it ticks normally again from the new index.
        let next = t.wait();
        assert_eq!((next.index, next.skipped), (info.index + 1, 0));
        assert_eq!(t.total_skipped(), info.skipped);
    }

    #[test]
    fn less_than_a_period_late_is_returned_without_skipping() {
        let mut t = Ticker::new(50.0, 0.0).unwrap();
        t.start();
        assert_eq!(t.wait().index, 0);
        sleep(Duration::from_millis(25)); // tick 1 due at 20 ms, tick 2 at 40 ms
        let info = t.wait();
        assert_eq!((info.index, info.skipped), (1, 0));
        assert!(info.lateness_s > 0.003, "{info:?}");
    }

    #[test]
    fn wait_before_start_starts_and_restart_resets() {
        let mut t = Ticker::new(1000.0, 0.0).unwrap();
        assert!(!t.is_started());
        assert_eq!(t.now_s(), 0.0);
        let first = t.wait();
        assert_eq!((first.index, first.skipped), (0, 0));
        assert!(t.is_started());
        assert_eq!(t.index(), 1);
        assert_eq!(t.wait().index, 1);
        sleep(Duration::from_millis(10));
        assert!(t.wait().skipped > 0);
        assert!(t.now_s() >= 0.010);
        t.start();
        assert_eq!((t.index(), t.total_skipped()), (0, 0));
        assert!(t.now_s() < 0.010);
        assert_eq!(t.wait().index, 0);
    }

    #[test]
    fn accessors() {
        let t = Ticker::new(80.0, 0.001).unwrap();
        assert_eq!(t.control_hz(), 80.0);
        assert_eq!(t.period_s(), 0.0125);
        assert!((t.spin_s() - 0.001).abs() < 1e-12);
        assert_eq!((t.index(), t.total_skipped()), (0, 0));
    }

    #[test]
    fn bad_arguments_are_errors_naming_them() {
        for hz in [
            0.0,
            -1.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e-300,
            1e300,
        ] {
            let e = Ticker::new(hz, 0.0).unwrap_err();
            assert_eq!(e.arg(), Some("control_hz"), "{hz}");
            assert!(e.to_string().starts_with("control_hz: "), "{e}");
        }
        for spin in [-1e-9, -1.0, f64::NAN, f64::INFINITY, 1e300] {
            let e = Ticker::new(100.0, spin).unwrap_err();
            assert_eq!(e.arg(), Some("spin_s"), "{spin}");
            assert!(e.to_string().starts_with("spin_s: "), "{e}");
        }
        assert!(Ticker::new(100.0, 0.0).is_ok());
        assert!(Ticker::new(MAX_CONTROL_HZ, MAX_SPIN_S).is_ok());
        assert!(Ticker::new(MIN_CONTROL_HZ, 0.0).is_ok());
    }
}
