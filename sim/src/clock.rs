//! The simulation clock: lockstep simulation time in nanoseconds.
//!
//! Everything the simulator emits is stamped with [`SimClock::now`]. Physics advances in fixed
//! steps ([`SimClock::step_ns`], ≥ 500 Hz); the clock advances exactly one step per physics step,
//! so simulation time never depends on the machine. How simulation time relates to the wall
//! clock is a [`Pacing`]: real time times a speed factor, as fast as possible, or paused (and
//! stepped by hand). Only [`Pacer`] reads the OS clock, in one small function.

use std::time::{Duration, Instant};

use gta_proto::wire::Timestamp;

/// How simulation time relates to wall-clock time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// Simulation time runs at `speed` × real time (1.0 is real time).
    RealTime {
        /// The speed factor, > 0.
        speed: f64,
    },
    /// Steps run back to back, as fast as the machine allows.
    AsFastAsPossible,
    /// Time stands still until stepped by hand ([`SimClock::advance`]).
    Paused,
}

impl Pacing {
    /// `RealTime { speed }` for a finite positive speed, [`Pacing::AsFastAsPossible`] for an
    /// infinite one, and [`Pacing::Paused`] for zero or a negative or NaN speed.
    pub fn from_speed(speed: f64) -> Self {
        if speed.is_infinite() && speed > 0.0 {
            Self::AsFastAsPossible
        } else if speed > 0.0 {
            Self::RealTime { speed }
        } else {
            Self::Paused
        }
    }
}

/// Lockstep simulation time.
#[derive(Debug, Clone)]
pub struct SimClock {
    now_ns: i64,
    step_ns: i64,
    steps: u64,
}

impl SimClock {
    /// A clock at time zero that advances `step_s` seconds per physics step.
    ///
    /// # Panics
    /// If the step is not between 1 µs and 2 ms (physics must run at ≥ 500 Hz).
    pub fn new(step_s: f64) -> Self {
        let step_ns = (step_s * 1e9).round() as i64;
        assert!(
            (1_000..=2_000_000).contains(&step_ns),
            "the physics step must be between 1 µs and 2 ms (≥ 500 Hz), not {step_s} s"
        );
        Self {
            now_ns: 0,
            step_ns,
            steps: 0,
        }
    }

    /// The current simulation time.
    pub fn now(&self) -> Timestamp {
        Timestamp::from_ns(self.now_ns)
    }

    /// The current simulation time in nanoseconds.
    pub fn now_ns(&self) -> i64 {
        self.now_ns
    }

    /// The current simulation time in seconds.
    pub fn now_s(&self) -> f64 {
        self.now_ns as f64 * 1e-9
    }

    /// Milliseconds since boot, as `MAVLink`'s `time_boot_ms` (wraps after 49 days).
    pub fn boot_ms(&self) -> u32 {
        (self.now_ns / 1_000_000) as u32
    }

    /// Microseconds since boot, as `MAVLink`'s `time_usec`.
    pub fn boot_us(&self) -> u64 {
        (self.now_ns / 1_000).max(0) as u64
    }

    /// The length of one step in nanoseconds.
    pub fn step_ns(&self) -> i64 {
        self.step_ns
    }

    /// The length of one step in seconds.
    pub fn step_s(&self) -> f64 {
        self.step_ns as f64 * 1e-9
    }

    /// How many steps the clock has advanced.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Advances the clock by one step (call once per physics step).
    pub fn advance(&mut self) {
        self.now_ns += self.step_ns;
        self.steps += 1;
    }
}

/// Keeps simulation time in step with the wall clock for a [`Pacing`].
///
/// Call [`Pacer::pace`] after each step with the clock's time; it sleeps while simulation time
/// is ahead of `speed` × the wall time since the pacer started. A simulation slower than asked
/// is not made to catch up in bursts beyond [`Pacer::MAX_LAG`]: it just runs as fast as it can.
#[derive(Debug)]
pub struct Pacer {
    pacing: Pacing,
    /// Wall-clock origin and the simulation time (ns) at it.
    origin: Option<(Instant, i64)>,
}

impl Pacer {
    /// How far (wall time) the simulation may fall behind before the pacer re-anchors.
    pub const MAX_LAG: Duration = Duration::from_millis(200);

    /// A pacer for this pacing; the wall-clock origin is set at the first [`Pacer::pace`].
    pub fn new(pacing: Pacing) -> Self {
        Self {
            pacing,
            origin: None,
        }
    }

    /// The pacing.
    pub fn pacing(&self) -> Pacing {
        self.pacing
    }

    /// Sleeps as needed so that simulation time `sim_ns` is not ahead of the wall clock ×
    /// speed. Returns at once for [`Pacing::AsFastAsPossible`]; for [`Pacing::Paused`] it
    /// sleeps one millisecond (the caller steps by hand).
    pub fn pace(&mut self, sim_ns: i64) {
        let speed = match self.pacing {
            Pacing::AsFastAsPossible => return,
            Pacing::Paused => {
                std::thread::sleep(Duration::from_millis(1));
                return;
            }
            Pacing::RealTime { speed } => speed,
        };
        let now = wall_now();
        let (t0, sim0) = *self.origin.get_or_insert((now, sim_ns));
        let wall_due = Duration::from_secs_f64(((sim_ns - sim0) as f64 * 1e-9 / speed).max(0.0));
        let elapsed = now.saturating_duration_since(t0);
        if let Some(ahead) = wall_due.checked_sub(elapsed) {
            std::thread::sleep(ahead);
        } else if elapsed.saturating_sub(wall_due) > Self::MAX_LAG {
            self.origin = Some((now, sim_ns));
        }
    }
}

/// The wall clock: the only place the simulator's time logic reads the OS clock.
#[expect(
    clippy::disallowed_methods,
    reason = "pacing simulation time against real time is the OS-clock boundary"
)]
pub(crate) fn wall_now() -> Instant {
    Instant::now()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_advances_in_whole_steps() {
        let mut clock = SimClock::new(0.002);
        assert_eq!(clock.step_ns(), 2_000_000);
        for _ in 0..1500 {
            clock.advance();
        }
        assert_eq!(clock.now_ns(), 3_000_000_000);
        assert_eq!(clock.now(), Timestamp::from_ns(3_000_000_000));
        assert_eq!(clock.boot_ms(), 3000);
        assert_eq!(clock.boot_us(), 3_000_000);
        assert_eq!(clock.steps(), 1500);
        assert!((clock.now_s() - 3.0).abs() < 1e-12);
    }

    #[test]
    #[should_panic(expected = "500 Hz")]
    fn physics_slower_than_500_hz_is_refused() {
        let _ = SimClock::new(0.004);
    }

    #[test]
    fn speed_maps_to_pacing() {
        assert_eq!(Pacing::from_speed(2.0), Pacing::RealTime { speed: 2.0 });
        assert_eq!(Pacing::from_speed(f64::INFINITY), Pacing::AsFastAsPossible);
        assert_eq!(Pacing::from_speed(0.0), Pacing::Paused);
        assert_eq!(Pacing::from_speed(f64::NAN), Pacing::Paused);
    }

    #[test]
    fn a_real_time_pacer_sleeps_until_the_wall_clock_catches_up() {
        // 50 ms of simulation at 1× takes at least 50 ms of wall time.
        let mut real = Pacer::new(Pacing::RealTime { speed: 1.0 });
        let t1 = wall_now();
        for k in 0..=25 {
            real.pace(k * 2_000_000);
        }
        assert!(t1.elapsed() >= Duration::from_millis(50));
    }
}
