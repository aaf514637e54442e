//! The driver against a fake sysfs PWM tree in a temporary folder (plain files, as the kernel's
//! attributes read back).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

use super::*;

struct Tree(PathBuf);

impl Tree {
    /// `pwmchip0` with an `export` file; with `exported`, also `pwm0/` as the kernel makes it.
    fn new(exported: bool) -> Self {
        static N: AtomicU32 = AtomicU32::new(0);
        let root = std::env::temp_dir().join(format!(
            "gta-servo-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::SeqCst)
        ));
        let chip = root.join("pwmchip0");
        std::fs::create_dir_all(&chip).expect("temp dir");
        std::fs::write(chip.join("export"), "").expect("export");
        if exported {
            let ch = chip.join("pwm0");
            std::fs::create_dir_all(&ch).expect("channel dir");
            for f in ["period", "duty_cycle", "enable"] {
                std::fs::write(ch.join(f), "0").expect("attr");
            }
        }
        Self(root)
    }

    fn read(&self, file: &str) -> String {
        std::fs::read_to_string(self.0.join("pwmchip0").join(file)).expect("read attr")
    }

    fn pwm(&self) -> PwmConfig {
        PwmConfig {
            sysfs_root: self.0.clone(),
            ..PwmConfig::default()
        }
    }
}

impl Drop for Tree {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn servo() -> Servo {
    Servo {
        enabled: true,
        min_angle_rad: -1.0,
        max_angle_rad: 1.0,
        rate_radps: 1.0,
        settle_s: 0.25,
        ..Servo::default()
    }
}

fn t(s: f64) -> Timestamp {
    #[allow(clippy::cast_possible_truncation)]
    Timestamp::from_ns((s * 1e9).round() as i64)
}

#[test]
fn open_sets_period_pulse_and_enables() {
    let tree = Tree::new(true);
    let s = PwmServo::open(&tree.pwm(), &servo(), 0.0, t(0.0)).expect("open");
    assert_eq!(tree.read("pwm0/period"), "20000000");
    // 0 rad is the middle of -1..1: the middle of 0.5..2.5 ms
    assert_eq!(tree.read("pwm0/duty_cycle"), "1500000");
    assert_eq!(tree.read("pwm0/enable"), "1");
    assert_eq!(s.pulse_ns(-1.0), 500_000);
    assert_eq!(s.pulse_ns(1.0), 2_500_000);
    assert_eq!(s.pulse_ns(5.0), 2_500_000, "clamped to the range");
    // nothing was exported: the channel existed
    assert_eq!(tree.read("export"), "");
}

#[test]
fn open_exports_a_missing_channel_and_says_when_it_does_not_appear() {
    let tree = Tree::new(false);
    let err = PwmServo::open(&tree.pwm(), &servo(), 0.0, t(0.0)).expect_err("no channel");
    assert!(matches!(err, Error::NotExported { .. }), "{err}");
    assert!(err.to_string().contains("pwm0"), "{err}");
    assert_eq!(tree.read("export"), "0", "channel 0 was exported");
}

#[test]
fn reversed_calibration_turns_the_other_way() {
    let tree = Tree::new(true);
    let pwm = PwmConfig {
        min_pulse_ns: 2_400_000,
        max_pulse_ns: 600_000,
        ..tree.pwm()
    };
    let s = PwmServo::open(&pwm, &servo(), -1.0, t(0.0)).expect("open");
    assert_eq!(tree.read("pwm0/duty_cycle"), "2400000");
    assert_eq!(s.pulse_ns(0.5), 1_050_000);
}

#[test]
fn commands_ramp_at_the_rate_limit_and_angle_at_follows_the_ramp() {
    let tree = Tree::new(true);
    let mut s = PwmServo::open(&tree.pwm(), &servo(), 0.0, t(0.0)).expect("open");
    assert!((s.command(0.8, t(1.0)) - 0.8).abs() < 1e-12);
    assert!(
        (s.angle_at(t(0.5)) - 0.0).abs() < 1e-12,
        "before the command"
    );
    assert!((s.angle_at(t(1.5)) - 0.5).abs() < 1e-9, "1 rad/s for 0.5 s");
    assert!((s.angle_at(t(3.0)) - 0.8).abs() < 1e-12, "arrived");
    assert_eq!(s.arrives_at().ns, t(1.8).ns);
    assert_eq!(s.settled_at().ns, t(2.05).ns);

    // the pulse written follows the ramp
    let a = s.update(t(1.25)).expect("update");
    assert!((a - 0.25).abs() < 1e-9);
    assert_eq!(tree.read("pwm0/duty_cycle"), "1750000");

    // a new command mid-ramp starts where the servo is, and goes back down
    assert!(
        (s.command(-5.0, t(1.5)) + 1.0).abs() < 1e-12,
        "clamped to min"
    );
    assert!((s.angle_at(t(2.0)) - 0.0).abs() < 1e-9);
    assert!((s.angle_at(t(1.4)) - 0.4).abs() < 1e-9, "history kept");
    s.update(t(10.0)).expect("update");
    assert_eq!(tree.read("pwm0/duty_cycle"), "500000");

    s.disable().expect("disable");
    assert_eq!(tree.read("pwm0/enable"), "0");
}

#[test]
fn bad_calibration_is_refused() {
    let tree = Tree::new(true);
    let pwm = PwmConfig {
        max_pulse_ns: 30_000_000,
        ..tree.pwm()
    };
    let err = PwmServo::open(&pwm, &servo(), 0.0, t(0.0)).expect_err("pulse > period");
    assert!(matches!(err, Error::Config(_)), "{err}");
    assert_eq!(tree.read("pwm0/enable"), "0", "nothing enabled");
}
