//! The rover's camera servo as a hobby servo on a Linux sysfs PWM channel: the simulator plays
//! the exported channel (`pwmchip0/pwm0/{period,duty_cycle,enable}` in a folder of the caller's
//! choosing) and turns its servo to the angle the duty cycle encodes, so that `gta-onboard`'s
//! PWM driver (`[servo.pwm]`) is exercised by its real file writes.
//!
//! The tree is made ready-exported (the kernel would make `pwm0` when `0` is written to
//! `export`; here nothing watches that file). A channel that is disabled, has no period yet, or
//! whose files cannot be read or parsed (a write in progress: the driver truncates, then
//! writes) leaves the servo where it is, as a limp hobby servo stays.

use std::path::{Path, PathBuf};

/// How pulse widths map to servo angles (linear between two points).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PwmCalibration {
    /// Pulse at `min_angle_rad`, nanoseconds.
    pub min_pulse_ns: u64,
    /// Pulse at `max_angle_rad`, nanoseconds.
    pub max_pulse_ns: u64,
    /// Servo angle at `min_pulse_ns`, radians.
    pub min_angle_rad: f64,
    /// Servo angle at `max_pulse_ns`, radians.
    pub max_angle_rad: f64,
}

impl Default for PwmCalibration {
    /// 0.5–2.5 ms over ±π: `gta-onboard`'s `[servo.pwm]` defaults with the servo range of
    /// `onboard/config/sim-rover.toml`.
    fn default() -> Self {
        Self {
            min_pulse_ns: 500_000,
            max_pulse_ns: 2_500_000,
            min_angle_rad: -std::f64::consts::PI,
            max_angle_rad: std::f64::consts::PI,
        }
    }
}

impl PwmCalibration {
    /// The angle a pulse of `pulse_ns` encodes, clamped to the range.
    pub fn angle_rad(&self, pulse_ns: u64) -> f64 {
        #[allow(clippy::cast_precision_loss, reason = "pulses are far below 2^52 ns")]
        let (p, lo, hi) = (
            pulse_ns as f64,
            self.min_pulse_ns as f64,
            self.max_pulse_ns as f64,
        );
        let s = ((p - lo) / (hi - lo)).clamp(0.0, 1.0);
        self.min_angle_rad + s * (self.max_angle_rad - self.min_angle_rad)
    }
}

/// The emulated channel.
#[derive(Debug, Clone, PartialEq)]
pub struct PwmChannel {
    channel: PathBuf,
    calibration: PwmCalibration,
}

impl PwmChannel {
    /// Makes `root/pwmchip0` (`export`, `unexport`, `npwm`) with channel `pwm0` exported,
    /// disabled, period and duty cycle 0, as the kernel leaves a newly exported channel.
    pub fn create(root: &Path, calibration: PwmCalibration) -> std::io::Result<Self> {
        let chip = root.join("pwmchip0");
        let channel = chip.join("pwm0");
        std::fs::create_dir_all(&channel)?;
        for (file, text) in [
            (chip.join("export"), ""),
            (chip.join("unexport"), ""),
            (chip.join("npwm"), "1\n"),
            (channel.join("period"), "0\n"),
            (channel.join("duty_cycle"), "0\n"),
            (channel.join("enable"), "0\n"),
        ] {
            std::fs::write(file, text)?;
        }
        Ok(Self {
            channel,
            calibration,
        })
    }

    /// The channel's folder (`…/pwmchip0/pwm0`).
    pub fn dir(&self) -> &Path {
        &self.channel
    }

    fn read(&self, file: &str) -> Option<u64> {
        std::fs::read_to_string(self.channel.join(file))
            .ok()?
            .trim()
            .parse()
            .ok()
    }

    /// The angle the channel drives the servo to now; `None` while it drives nothing (disabled,
    /// no period, a duty cycle above the period) or a file is mid-write.
    pub fn angle_rad(&self) -> Option<f64> {
        if self.read("enable")? != 1 {
            return None;
        }
        let period = self.read("period")?;
        let duty = self.read("duty_cycle")?;
        (period > 0 && duty > 0 && duty <= period).then(|| self.calibration.angle_rad(duty))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, reason = "test code")]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gta-sim-pwm-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn the_duty_cycle_of_an_enabled_channel_sets_the_angle() {
        let root = temp("angle");
        let ch = PwmChannel::create(&root, PwmCalibration::default()).unwrap();
        assert_eq!(ch.angle_rad(), None, "a new channel drives nothing");
        let write = |f: &str, v: &str| std::fs::write(ch.dir().join(f), v).unwrap();
        write("period", "20000000");
        write("duty_cycle", "1500000");
        assert_eq!(ch.angle_rad(), None, "still disabled");
        write("enable", "1");
        assert!(ch.angle_rad().unwrap().abs() < 1e-12);
        write("duty_cycle", "2000000");
        let a = ch.angle_rad().unwrap();
        assert!((a - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{a}");
        write("duty_cycle", "100000");
        assert!(
            (ch.angle_rad().unwrap() + std::f64::consts::PI).abs() < 1e-12,
            "clamped"
        );
        write("duty_cycle", "");
        assert_eq!(ch.angle_rad(), None, "mid-write: no change");
        write("duty_cycle", "30000000");
        assert_eq!(ch.angle_rad(), None, "above the period");
        let _ = std::fs::remove_dir_all(&root);
    }
}
