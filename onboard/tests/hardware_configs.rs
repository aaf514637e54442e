//! The deployment material in `hardware/`: every robot config parses and validates with the real
//! config types, the deploy scripts pass `shellcheck` and their `--dry-run` prints the steps, and
//! the systemd units pass `systemd-analyze verify` (the workstation's config and unit are
//! checked by `offboard/tests/hardware_configs.rs`).
//!
//! `shellcheck` and `systemd-analyze` are installed by `.ci/run`; where they are missing
//! locally, those two tests say so and fail unless `GTA_SKIP_MISSING_TOOLS=1` is set.

use std::path::{Path, PathBuf};
use std::process::Command;

use gta_onboard::config::{AutopilotBackend, Config, MavlinkLink, ScanMode, VehicleKind};

fn hardware() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../hardware")
}

fn robot_dirs() -> [PathBuf; 2] {
    [hardware().join("coolpi-4b"), hardware().join("turtlebot4")]
}

/// Whether `tool` runs; if not, a clear message, and a failure unless skipping is allowed.
fn have(tool: &str) -> bool {
    if Command::new(tool).arg("--version").output().is_ok() {
        return true;
    }
    let msg = format!(
        "{tool} is not installed (apt-get install {}); .ci/run installs it",
        if tool == "shellcheck" {
            "shellcheck"
        } else {
            "systemd"
        }
    );
    assert!(
        std::env::var_os("GTA_SKIP_MISSING_TOOLS").is_some(),
        "{msg} (set GTA_SKIP_MISSING_TOOLS=1 to skip)"
    );
    eprintln!("SKIPPED: {msg}");
    false
}

#[test]
fn every_robot_config_in_hardware_loads_and_validates() {
    let mut n = 0;
    for dir in robot_dirs() {
        for entry in std::fs::read_dir(&dir).expect("hardware dir") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "toml") {
                Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
    }
    assert_eq!(n, 2, "one config per robot");
}

#[test]
fn the_drone_config_is_a_px4_on_the_stable_serial_name_with_a_geofence() {
    let c = Config::load(&hardware().join("coolpi-4b/gta-onboard.toml")).expect("drone config");
    assert_eq!(c.robot.kind, VehicleKind::Drone);
    assert_eq!(c.autopilot.backend, AutopilotBackend::Mavlink);
    assert_eq!(
        MavlinkLink::parse(&c.autopilot.url).expect("url"),
        MavlinkLink::Serial {
            device: "/dev/flight-controller".to_owned(),
            baud: 921_600
        }
    );
    let fence = c.geofence.as_ref().expect("a geofence").geofence();
    assert!(fence.is_ok(), "{fence:?}");
    assert_eq!(c.scan_mode(), ScanMode::Rotate);
    assert!(c.recording.dir.is_absolute());
}

#[test]
fn the_rover_config_drives_nav2_and_scans_with_the_pwm_servo() {
    let c = Config::load(&hardware().join("turtlebot4/gta-onboard.toml")).expect("rover config");
    assert_eq!(c.robot.kind, VehicleKind::Rover);
    assert_eq!(c.autopilot.backend, AutopilotBackend::Nav2);
    assert_eq!(c.scan_mode(), ScanMode::Servo);
    assert_eq!(c.servo.missing_scan_angle(), None);
    let pwm = c.servo.pwm.as_ref().expect("[servo.pwm]");
    assert_eq!(pwm.channel_dir(), Path::new("/sys/class/pwm/pwmchip0/pwm0"));
    assert!(c.geofence.is_some());
}

#[test]
fn a_misspelt_key_in_a_hardware_config_is_refused() {
    // deny_unknown_fields reaches the new [servo.pwm] table too
    let text = std::fs::read_to_string(hardware().join("turtlebot4/gta-onboard.toml"))
        .expect("rover config")
        .replace("min_pulse_ns", "min_pulse");
    let err = Config::from_toml_str(&text).expect_err("unknown key");
    assert!(err.to_string().contains("min_pulse"), "{err}");
}

fn deploy_scripts() -> Vec<PathBuf> {
    robot_dirs().iter().map(|d| d.join("deploy.sh")).collect()
}

#[test]
fn deploy_scripts_pass_shellcheck() {
    if !have("shellcheck") {
        return;
    }
    let mut cmd = Command::new("shellcheck");
    cmd.arg("-x").arg(hardware().join("deploy-lib.sh"));
    cmd.args(deploy_scripts());
    let out = cmd.output().expect("shellcheck");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn deploy_dry_run_prints_build_copy_install_and_enable_and_does_nothing() {
    for script in deploy_scripts() {
        let out = Command::new("bash")
            .arg(&script)
            .args(["robot@example.invalid", "--dry-run"])
            .env("CARGO", "cargo")
            .output()
            .expect("run deploy.sh");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{}: {stdout}{}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<&str> = stdout.lines().collect();
        let pos = |needle: &str| {
            lines
                .iter()
                .position(|l| l.contains(needle))
                .unwrap_or_else(|| panic!("{}: no {needle:?} in\n{stdout}", script.display()))
        };
        let build =
            pos("cargo build --release --locked -p gta-onboard --target aarch64-unknown-linux-gnu");
        let copy_bin = pos("scp ");
        let copy_cfg = pos("gta-onboard.toml robot@example.invalid:");
        let copy_unit = pos("gta-onboard.service robot@example.invalid:");
        let install =
            pos("/usr/local/bin/gta-onboard check --offline --config /etc/gta/gta-onboard.toml");
        let enable = pos("sudo systemctl enable gta-onboard.service");
        assert!(build < copy_bin && copy_bin < copy_cfg && copy_cfg < copy_unit);
        assert!(copy_unit < install && install < enable);
        assert!(
            lines
                .iter()
                .filter(|l| !l.starts_with("+ ") && !l.starts_with("deployed"))
                .all(|l| !l.contains("scp") && !l.starts_with("ssh")),
            "every action is a printed `+` step"
        );
        assert!(stdout.contains("99-gta.rules") && stdout.contains("90-gta.conf"));
    }
    // the rover also installs its DDS profile
    let out = Command::new("bash")
        .arg(hardware().join("turtlebot4/deploy.sh"))
        .args([
            "robot@example.invalid",
            "--dry-run",
            "--binary",
            "/x/gta-onboard",
        ])
        .output()
        .expect("run deploy.sh");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("/etc/gta/cyclonedds.xml"), "{stdout}");
    assert!(
        !stdout.contains("cargo build"),
        "--binary skips the build: {stdout}"
    );
    assert!(stdout.contains("scp /x/gta-onboard "), "{stdout}");
}

#[test]
fn deploy_without_a_host_is_a_usage_error() {
    let out = Command::new("bash")
        .arg(hardware().join("coolpi-4b/deploy.sh"))
        .arg("--dry-run")
        .output()
        .expect("run deploy.sh");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("usage:"));
}

/// Copies the units of `dir` into a temp folder with the install paths of binaries replaced
/// by the ones built here (verify checks that every `Exec*` command exists).
fn verify_units(units: &[PathBuf]) {
    let tmp = std::env::temp_dir().join(format!("gta-units-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let mut copies = Vec::new();
    for unit in units {
        let text = std::fs::read_to_string(unit).expect("unit");
        let text = text.replace(
            "/usr/local/bin/gta-onboard",
            env!("CARGO_BIN_EXE_gta-onboard"),
        );
        let copy = tmp.join(unit.file_name().expect("file name"));
        std::fs::write(&copy, text).expect("write unit");
        copies.push(copy);
    }
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .args(&copies)
        .output()
        .expect("systemd-analyze");
    let _ = std::fs::remove_dir_all(&tmp);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // unknown keys and bad values are warnings with exit status 0: refuse those too
    let problems: Vec<&str> = stderr
        .lines()
        .filter(|l| {
            l.contains("Unknown")
                || l.contains("Failed")
                || l.contains("not executable")
                || l.contains("nvalid")
                || l.contains("ignoring")
        })
        .collect();
    assert!(
        out.status.success() && problems.is_empty(),
        "systemd-analyze verify {units:?}:\n{stderr}"
    );
}

#[test]
fn systemd_units_pass_systemd_analyze_verify() {
    if !have("systemd-analyze") {
        return;
    }
    for dir in robot_dirs() {
        let units: Vec<PathBuf> = ["gta-onboard.service", "realsense-camera.service"]
            .iter()
            .map(|u| dir.join(u))
            .collect();
        verify_units(&units);
    }
}
