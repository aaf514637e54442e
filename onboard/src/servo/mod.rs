//! The camera servo on Linux sysfs PWM (`/sys/class/pwm/pwmchipN/pwmM/{period,duty_cycle,enable}`):
//! a hobby servo whose angle is set by the pulse width, 50 Hz frames of 0.5–2.5 ms typically.
//!
//! [`PwmServo`] maps angles to pulses linearly between two calibration points
//! ([`PwmConfig::min_pulse_ns`] at `servo.min_angle_rad`, [`PwmConfig::max_pulse_ns`] at
//! `servo.max_angle_rad`), clamps commands to the range, and limits the turning rate: a command
//! starts a ramp at `servo.rate_radps` from where the previous one had got to, and every
//! [`PwmServo::update`] writes the ramp's pulse for `now`. A hobby servo has no feedback, so the
//! angle mapping uses for `T_bc(θ)` is this commanded ramp: [`PwmServo::angle_at`] gives it for
//! any time (the last ramps are kept, so a frame captured a moment ago gets the angle it was
//! taken at), and [`PwmServo::settled_at`] says when a scan view may be taken. Keep `rate_radps`
//! below the servo's own speed so the servo keeps up with the ramp.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Duration;

use gta_proto::clock::{add_duration, duration_between};
use gta_proto::wire::Timestamp;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::Servo;

/// Ramps kept for [`PwmServo::angle_at`].
const HISTORY: usize = 32;

/// `[servo.pwm]`: where the servo's PWM is and its calibration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PwmConfig {
    /// The sysfs PWM class folder (tests point it at a temporary tree).
    pub sysfs_root: PathBuf,
    /// `pwmchipN`.
    pub chip: u32,
    /// `pwmM` of that chip.
    pub channel: u32,
    /// The PWM period, nanoseconds (20 ms: 50 Hz).
    pub period_ns: u64,
    /// Pulse at `servo.min_angle_rad`, nanoseconds.
    pub min_pulse_ns: u64,
    /// Pulse at `servo.max_angle_rad`, nanoseconds (below `min_pulse_ns` for a servo turning
    /// the other way).
    pub max_pulse_ns: u64,
}

impl Default for PwmConfig {
    fn default() -> Self {
        Self {
            sysfs_root: PathBuf::from("/sys/class/pwm"),
            chip: 0,
            channel: 0,
            period_ns: 20_000_000,
            min_pulse_ns: 500_000,
            max_pulse_ns: 2_500_000,
        }
    }
}

impl PwmConfig {
    /// What is wrong with the values, if anything.
    pub fn check(&self) -> Result<(), String> {
        if self.period_ns == 0 {
            return Err("period_ns must be positive".to_owned());
        }
        if self.min_pulse_ns == self.max_pulse_ns {
            return Err("min_pulse_ns and max_pulse_ns must differ".to_owned());
        }
        if self.min_pulse_ns.max(self.max_pulse_ns) >= self.period_ns {
            return Err(format!(
                "pulses must be shorter than the period ({} ns)",
                self.period_ns
            ));
        }
        Ok(())
    }

    /// `…/pwmchipN`.
    pub fn chip_dir(&self) -> PathBuf {
        self.sysfs_root.join(format!("pwmchip{}", self.chip))
    }

    /// `…/pwmchipN/pwmM`.
    pub fn channel_dir(&self) -> PathBuf {
        self.chip_dir().join(format!("pwm{}", self.channel))
    }
}

/// Errors of the servo driver.
#[derive(Debug, Error)]
pub enum Error {
    /// A sysfs file could not be written.
    #[error("servo PWM {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The channel's folder did not appear after writing `export`.
    #[error(
        "servo PWM {dir} does not exist after exporting the channel (is the PWM overlay enabled, \
         and may this user write the chip's export file?)"
    )]
    NotExported {
        /// The channel's folder.
        dir: PathBuf,
    },
    /// Bad calibration or limits.
    #[error("servo config: {0}")]
    Config(String),
}

/// One rate-limited move.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Ramp {
    start: Timestamp,
    from: f64,
    to: f64,
}

/// A hobby servo on a sysfs PWM channel.
#[derive(Debug)]
pub struct PwmServo {
    dir: PathBuf,
    pwm: PwmConfig,
    min_angle: f64,
    max_angle: f64,
    rate_radps: f64,
    settle: Duration,
    ramps: VecDeque<Ramp>,
    last_duty: Option<u64>,
}

fn write(path: &Path, value: u64) -> Result<(), Error> {
    std::fs::write(path, value.to_string()).map_err(|source| Error::Io {
        path: path.to_owned(),
        source,
    })
}

impl PwmServo {
    /// Exports the channel if needed, sets the period, puts the servo at `angle_rad` and enables
    /// the output.
    pub fn open(
        pwm: &PwmConfig,
        servo: &Servo,
        angle_rad: f64,
        now: Timestamp,
    ) -> Result<Self, Error> {
        pwm.check().map_err(Error::Config)?;
        if !(servo.min_angle_rad.is_finite()
            && servo.max_angle_rad.is_finite()
            && servo.min_angle_rad < servo.max_angle_rad)
        {
            return Err(Error::Config(
                "servo.min_angle_rad must be below servo.max_angle_rad".to_owned(),
            ));
        }
        if !(servo.rate_radps.is_finite() && servo.rate_radps > 0.0) {
            return Err(Error::Config(
                "servo.rate_radps must be positive".to_owned(),
            ));
        }
        let dir = pwm.channel_dir();
        if !dir.is_dir() {
            write(&pwm.chip_dir().join("export"), u64::from(pwm.channel))?;
            if !dir.is_dir() {
                return Err(Error::NotExported { dir });
            }
        }
        let start = angle_rad.clamp(servo.min_angle_rad, servo.max_angle_rad);
        let mut s = Self {
            dir,
            pwm: pwm.clone(),
            min_angle: servo.min_angle_rad,
            max_angle: servo.max_angle_rad,
            rate_radps: servo.rate_radps,
            settle: Duration::try_from_secs_f64(servo.settle_s).unwrap_or(Duration::ZERO),
            ramps: VecDeque::from([Ramp {
                start: now,
                from: start,
                to: start,
            }]),
            last_duty: None,
        };
        // A new channel has period 0, and the kernel refuses a duty cycle above the period.
        write(&s.dir.join("duty_cycle"), 0)?;
        write(&s.dir.join("period"), s.pwm.period_ns)?;
        s.write_duty(s.pulse_ns(start))?;
        write(&s.dir.join("enable"), 1)?;
        Ok(s)
    }

    /// The pulse width for `angle_rad` (clamped to the range), nanoseconds.
    pub fn pulse_ns(&self, angle_rad: f64) -> u64 {
        let a = angle_rad.clamp(self.min_angle, self.max_angle);
        let s = (a - self.min_angle) / (self.max_angle - self.min_angle);
        #[allow(clippy::cast_precision_loss)]
        let (lo, hi) = (self.pwm.min_pulse_ns as f64, self.pwm.max_pulse_ns as f64);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let ns = (lo + (hi - lo) * s).round() as u64;
        ns
    }

    /// Turns toward `angle_rad` (clamped to the range) at the rate limit, from where the
    /// servo is at `now`; returns the clamped target. Call [`Self::update`] to move.
    pub fn command(&mut self, angle_rad: f64, now: Timestamp) -> f64 {
        let to = if angle_rad.is_finite() {
            angle_rad.clamp(self.min_angle, self.max_angle)
        } else {
            self.target()
        };
        let from = self.angle_at(now);
        if self.ramps.back().is_some_and(|r| r.start.ns > now.ns) {
            // a command stamped before the last one: start it where that one starts
            self.ramps.retain(|r| r.start.ns <= now.ns);
        }
        self.ramps.push_back(Ramp {
            start: now,
            from,
            to,
        });
        while self.ramps.len() > HISTORY {
            self.ramps.pop_front();
        }
        to
    }

    /// Writes the pulse of the commanded angle at `now` (only when it changed) and returns
    /// that angle. Call it at the PWM rate or at least every 20 ms while moving.
    pub fn update(&mut self, now: Timestamp) -> Result<f64, Error> {
        let a = self.angle_at(now);
        let duty = self.pulse_ns(a);
        if self.last_duty != Some(duty) {
            self.write_duty(duty)?;
        }
        Ok(a)
    }

    /// The last command's (clamped) target.
    pub fn target(&self) -> f64 {
        self.ramps.back().map_or(self.min_angle, |r| r.to)
    }

    /// The commanded angle at `t`: what mapping uses for `T_bc(θ)` of a frame captured at `t`.
    /// Before the oldest ramp kept: that ramp's start angle.
    pub fn angle_at(&self, t: Timestamp) -> f64 {
        let Some(r) = self.ramps.iter().rev().find(|r| r.start.ns <= t.ns) else {
            return self.ramps.front().map_or(self.min_angle, |r| r.from);
        };
        let moved = self.rate_radps * duration_between(r.start, t).as_secs_f64();
        let left = r.to - r.from;
        if moved >= left.abs() {
            r.to
        } else {
            r.from + moved.copysign(left)
        }
    }

    /// When the last command's target is reached.
    pub fn arrives_at(&self) -> Timestamp {
        let Some(r) = self.ramps.back() else {
            return Timestamp::from_ns(0);
        };
        let secs = (r.to - r.from).abs() / self.rate_radps;
        add_duration(
            r.start,
            Duration::try_from_secs_f64(secs).unwrap_or(Duration::ZERO),
        )
    }

    /// When the last command's target is reached and the camera has settled (`servo.settle_s`):
    /// frames from then on are a scan view.
    pub fn settled_at(&self) -> Timestamp {
        add_duration(self.arrives_at(), self.settle)
    }

    /// Turns the PWM output off (the servo goes limp).
    pub fn disable(&mut self) -> Result<(), Error> {
        write(&self.dir.join("enable"), 0)
    }

    fn write_duty(&mut self, duty: u64) -> Result<(), Error> {
        write(&self.dir.join("duty_cycle"), duty)?;
        self.last_duty = Some(duty);
        Ok(())
    }
}

#[cfg(test)]
mod tests;
