//! Preflight checks for `gta-onboard check`. Each gives one line; any failure makes the command
//! exit non-zero. The ones here need no hardware (config, recording directory, clock); the
//! device checks (camera frames, pose, autopilot, servo, server) are
//! [`crate::runtime::check`], run after these unless `--offline`.

use std::fmt;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use gta_proto::wire::Timestamp;

use crate::config::{Config, serde_name};
use crate::hal::Clock;

/// 2025-01-01T00:00:00Z in Unix nanoseconds: a clock before this has not been set (a board
/// without a real-time clock boots in 1970).
pub const EARLIEST_SANE_UNIX_NS: i64 = 1_735_689_600_000_000_000;
/// 2100-01-01T00:00:00Z in Unix nanoseconds: a clock after this is wrong too.
pub const LATEST_SANE_UNIX_NS: i64 = 4_102_444_800_000_000_000;

/// The outcome of one check.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Check {
    /// Short name.
    pub name: &'static str,
    /// Whether it passed.
    pub ok: bool,
    /// What was found.
    pub detail: String,
}

impl fmt::Display for Check {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let status = if self.ok { "ok  " } else { "FAIL" };
        write!(f, "{status} {:<14} {}", self.name, self.detail)
    }
}

/// A check line from a result.
pub(crate) fn check(name: &'static str, result: Result<String, String>) -> Check {
    match result {
        Ok(detail) => Check {
            name,
            ok: true,
            detail,
        },
        Err(detail) => Check {
            name,
            ok: false,
            detail,
        },
    }
}

/// Runs the checks that need no hardware for the config at `path`, then (with `devices`) the
/// device checks. If the config does not load, that is the only check (the others need it).
pub fn run(
    path: &Path,
    clock: &dyn Clock,
    devices: Option<&crate::runtime::check::CheckOptions>,
) -> Vec<Check> {
    let mut checks = offline(path, clock);
    if let (Some(options), Ok(config)) = (devices, Config::load(path))
        && checks.iter().all(|c| c.name != "config" || c.ok)
    {
        checks.extend(crate::runtime::check::device_checks(&config, options));
    }
    checks
}

/// The checks that need no hardware.
fn offline(path: &Path, clock: &dyn Clock) -> Vec<Check> {
    let config = match Config::load(path) {
        Ok(c) => c,
        Err(e) => return vec![check("config", Err(e.to_string()))],
    };
    vec![
        check(
            "config",
            Ok(format!(
                "{} (robot {:?}, {}, camera {}, autopilot {})",
                path.display(),
                config.robot.id,
                serde_name(&config.robot.kind),
                serde_name(&config.camera.backend),
                serde_name(&config.autopilot.backend)
            )),
        ),
        check("recording dir", recording_dir(&config)),
        check("clock", clock_sane(clock.now())),
    ]
}

/// The recording directory exists (or can be made), takes a file, and its disk has at least
/// `recording.min_free_mib` free.
pub fn recording_dir(config: &Config) -> Result<String, String> {
    let dir = &config.recording.dir;
    fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let probe: PathBuf = dir.join(format!(".gta-onboard-check-{}", std::process::id()));
    let written = fs::File::create(&probe).and_then(|mut f| {
        f.write_all(b"gta-onboard check\n")
            .and_then(|()| f.sync_all())
    });
    let removed = fs::remove_file(&probe);
    written.map_err(|e| format!("cannot write in {}: {e}", dir.display()))?;
    removed.map_err(|e| format!("cannot remove {}: {e}", probe.display()))?;
    let free_mib = free_bytes(dir)? / (1 << 20);
    let need = config.recording.min_free_mib;
    if free_mib < need {
        return Err(format!(
            "{}: {free_mib} MiB free, below recording.min_free_mib = {need} MiB",
            dir.display()
        ));
    }
    Ok(format!(
        "{} writable, {free_mib} MiB free (need {need} MiB; quota {} MiB)",
        dir.display(),
        config.recording.quota_mib
    ))
}

/// Bytes available to this user on the file system holding `dir`.
#[cfg(target_os = "linux")]
pub fn free_bytes(dir: &Path) -> Result<u64, String> {
    let st = rustix::fs::statvfs(dir)
        .map_err(|e| format!("cannot read free space of {}: {e}", dir.display()))?;
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

/// Bytes available to this user on the file system holding `dir`.
#[cfg(not(target_os = "linux"))]
pub fn free_bytes(dir: &Path) -> Result<u64, String> {
    Err(format!(
        "cannot read free space of {} on this operating system",
        dir.display()
    ))
}

/// The wall clock is between 2025 and 2100.
pub fn clock_sane(now: Timestamp) -> Result<String, String> {
    let secs = now.ns.div_euclid(1_000_000_000);
    if now.ns < EARLIEST_SANE_UNIX_NS {
        Err(format!(
            "system clock reads {secs} s after 1970, before 2025: not set (no RTC, no NTP yet?)"
        ))
    } else if now.ns > LATEST_SANE_UNIX_NS {
        Err(format!(
            "system clock reads {secs} s after 1970, after 2100"
        ))
    } else {
        Ok(format!("system clock at Unix time {secs} s"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::ManualClock;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gta-preflight-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn write_config(dir: &Path, recording: &Path, extra: &str) -> PathBuf {
        let path = dir.join("robot.toml");
        fs::write(
            &path,
            format!(
                "[robot]\nid = \"r1\"\nkind = \"rover\"\n[autopilot]\nbackend = \"nav2\"\n[recording]\ndir = {:?}\nmin_free_mib = 1\n{extra}",
                recording.display().to_string()
            ),
        )
        .unwrap();
        path
    }

    fn sane() -> ManualClock {
        // 2026-06-01.
        ManualClock::new(Timestamp::from_ns(1_780_272_000_000_000_000))
    }

    #[test]
    fn a_good_config_passes_every_check_and_leaves_no_probe_file() {
        let dir = scratch("good");
        let rec = dir.join("rec");
        let checks = run(&write_config(&dir, &rec, ""), &sane(), None);
        assert_eq!(checks.len(), 3, "{checks:?}");
        assert!(checks.iter().all(|c| c.ok), "{checks:?}");
        assert!(rec.is_dir(), "recording dir created");
        assert_eq!(fs::read_dir(&rec).unwrap().count(), 0, "probe removed");
        assert!(checks[1].detail.contains("MiB free"), "{}", checks[1]);
        assert!(
            checks[0].to_string().starts_with("ok   config"),
            "{}",
            checks[0]
        );
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_invalid_config_is_the_only_failing_line_and_names_the_field() {
        let dir = scratch("invalid");
        let path = write_config(&dir, &dir, "[mapping]\nvoxel_size_m = -1.0\n");
        let checks = run(&path, &sane(), None);
        assert_eq!(checks.len(), 1);
        assert!(!checks[0].ok);
        assert!(
            checks[0].detail.contains("mapping.voxel_size_m"),
            "{}",
            checks[0]
        );
        let checks = run(&dir.join("missing.toml"), &sane(), None);
        assert!(
            !checks[0].ok && checks[0].detail.contains("cannot read"),
            "{}",
            checks[0]
        );
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_unusable_recording_dir_fails() {
        let dir = scratch("unwritable");
        // A directory cannot be made below a plain file.
        let file = dir.join("plain-file");
        fs::write(&file, b"x").unwrap();
        let checks = run(&write_config(&dir, &file.join("rec"), ""), &sane(), None);
        let rec = checks.iter().find(|c| c.name == "recording dir").unwrap();
        assert!(!rec.ok && rec.detail.contains("cannot create"), "{rec}");
        // More free space asked for than any disk has.
        let path = dir.join("robot.toml");
        let text = fs::read_to_string(&path)
            .unwrap()
            .replace("min_free_mib = 1", "min_free_mib = 1000000000000");
        fs::write(
            &path,
            text.replace(
                &file.join("rec").display().to_string(),
                &dir.join("rec").display().to_string(),
            ),
        )
        .unwrap();
        let checks = run(&path, &sane(), None);
        let rec = checks.iter().find(|c| c.name == "recording dir").unwrap();
        assert!(
            !rec.ok && rec.detail.contains("below recording.min_free_mib"),
            "{rec}"
        );
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_unset_clock_fails() {
        assert!(clock_sane(Timestamp::from_ns(12 * 1_000_000_000)).is_err());
        assert!(clock_sane(Timestamp::from_ns(LATEST_SANE_UNIX_NS + 1)).is_err());
        assert!(clock_sane(Timestamp::from_ns(EARLIEST_SANE_UNIX_NS)).is_ok());
    }
}
