//! Time for every part of gta (DESIGN §4): nanosecond [`Timestamp`]s from one [`Clock`].
//!
//! Logic never reads the OS clock; it gets `now` as an argument, and whatever produces that
//! argument holds a `Clock`. On hardware that is [`SystemClock`], in tests and replay a
//! [`ManualClock`] stepped by hand (or by the recording), in software-in-the-loop the
//! simulator's clock.

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::wire::Timestamp;

/// A source of time.
pub trait Clock: Send + Sync {
    /// The current time, nanoseconds. Never decreases between calls on the same clock.
    fn now(&self) -> Timestamp;
}

/// The machine's clock: Unix time (so stamps line up with ROS 2 message stamps and log files)
/// that never goes backwards (a monotonic clock measures the time since construction, so a
/// wall-clock step while running does not move it).
#[derive(Debug, Clone, Copy)]
pub struct SystemClock {
    start_unix_ns: i64,
    start: Instant,
}

impl SystemClock {
    /// Reads the wall clock once, as the origin.
    #[allow(
        clippy::disallowed_methods,
        reason = "the one place gta reads the OS clock (DESIGN §4)"
    )]
    pub fn new() -> Self {
        let start = Instant::now();
        // A clock before 1970 reads as 1970: `clock_is_sane` reports it.
        let since_epoch = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or(Duration::ZERO);
        Self {
            start_unix_ns: i64::try_from(since_epoch.as_nanos()).unwrap_or(i64::MAX),
            start,
        }
    }

    /// Unix time of the origin, nanoseconds.
    pub fn start_unix_ns(&self) -> i64 {
        self.start_unix_ns
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Timestamp {
        let elapsed = i64::try_from(self.start.elapsed().as_nanos()).unwrap_or(i64::MAX);
        Timestamp::from_ns(self.start_unix_ns.saturating_add(elapsed))
    }
}

/// A clock that moves only when told to. Clones share the same time, so a test keeps one
/// handle and gives another to the code under test.
#[derive(Debug, Clone, Default)]
pub struct ManualClock {
    ns: Arc<AtomicI64>,
}

impl ManualClock {
    /// A clock standing at `t`.
    pub fn new(t: Timestamp) -> Self {
        Self {
            ns: Arc::new(AtomicI64::new(t.ns)),
        }
    }

    /// Moves the clock to `t`; a `t` earlier than the current time is ignored (the clock
    /// never goes backwards). Returns the time now.
    pub fn set(&self, t: Timestamp) -> Timestamp {
        let prev = self.ns.fetch_max(t.ns, Ordering::SeqCst);
        Timestamp::from_ns(prev.max(t.ns))
    }

    /// Moves the clock forward by `d` (saturating). Returns the time now.
    pub fn advance(&self, d: Duration) -> Timestamp {
        let step = i64::try_from(d.as_nanos()).unwrap_or(i64::MAX);
        let mut cur = self.ns.load(Ordering::SeqCst);
        loop {
            let next = cur.saturating_add(step);
            match self
                .ns
                .compare_exchange(cur, next, Ordering::SeqCst, Ordering::SeqCst)
            {
                Ok(_) => return Timestamp::from_ns(next),
                Err(actual) => cur = actual,
            }
        }
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Timestamp {
        Timestamp::from_ns(self.ns.load(Ordering::SeqCst))
    }
}

/// `t + d`, saturating at the largest timestamp.
pub fn add_duration(t: Timestamp, d: Duration) -> Timestamp {
    let step = i64::try_from(d.as_nanos()).unwrap_or(i64::MAX);
    Timestamp::from_ns(t.ns.saturating_add(step))
}

/// The time from `earlier` to `later`; zero if `later` is not after `earlier`.
pub fn duration_between(earlier: Timestamp, later: Timestamp) -> Duration {
    let ns = later.ns.saturating_sub(earlier.ns);
    Duration::from_nanos(u64::try_from(ns).unwrap_or(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_forward_and_clones_share_time() {
        let clock = ManualClock::new(Timestamp::from_ns(100));
        let other = clock.clone();
        assert_eq!(clock.now().ns, 100);
        assert_eq!(other.advance(Duration::from_nanos(50)).ns, 150);
        assert_eq!(clock.now().ns, 150);
        assert_eq!(
            clock.set(Timestamp::from_ns(120)).ns,
            150,
            "never backwards"
        );
        assert_eq!(clock.set(Timestamp::from_ns(1_000)).ns, 1_000);
        assert_eq!(other.now().ns, 1_000);
        assert_eq!(clock.advance(Duration::MAX).ns, i64::MAX, "saturates");
    }

    #[test]
    fn system_clock_is_unix_time_and_monotonic() {
        let clock = SystemClock::new();
        let a = clock.now();
        let b = clock.now();
        assert!(b.ns >= a.ns);
        assert!(a.ns >= clock.start_unix_ns());
        // 2020-01-01 in Unix nanoseconds: any machine running this is later.
        assert!(clock.start_unix_ns() > 1_577_836_800_000_000_000);
    }

    #[test]
    fn duration_helpers_saturate_and_clamp() {
        let t = Timestamp::from_ns(1_000);
        assert_eq!(add_duration(t, Duration::from_micros(1)).ns, 2_000);
        assert_eq!(add_duration(t, Duration::MAX).ns, i64::MAX);
        assert_eq!(
            duration_between(t, Timestamp::from_ns(3_500)),
            Duration::from_nanos(2_500)
        );
        assert_eq!(
            duration_between(Timestamp::from_ns(3_500), t),
            Duration::ZERO
        );
    }
}
