//! `gta-onboard check` as a process: one line per check, exit status by the result.

use std::fs;
use std::path::PathBuf;
use std::process::Command;

fn example(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("config")
        .join(name)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gta-check-cli-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).expect("scratch directory under the temp dir");
    dir
}

#[test]
fn check_passes_on_both_example_configs() {
    for name in ["sim-drone.toml", "sim-rover.toml"] {
        // The example's recording dir is relative: run in a scratch directory.
        let cwd = scratch(name);
        let out = Command::new(env!("CARGO_BIN_EXE_gta-onboard"))
            .args(["check", "--offline", "--config"])
            .arg(example(name))
            .current_dir(&cwd)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{name}:\n{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<&str> = stdout.lines().collect();
        assert_eq!(lines.len(), 3, "{stdout}");
        for (line, name) in lines.iter().zip(["config", "recording dir", "clock"]) {
            assert!(line.starts_with(&format!("ok   {name}")), "{line}");
        }
        assert!(cwd.join("recordings").is_dir());
        fs::remove_dir_all(cwd).unwrap();
    }
}

#[test]
fn check_fails_with_status_1_and_names_the_bad_field() {
    let dir = scratch("bad");
    let path = dir.join("bad.toml");
    fs::write(
        &path,
        "[robot]\nid = \"r\"\nkind = \"rover\"\n[safety]\nlink_timeout_s = 3.0\n",
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gta-onboard"))
        .args(["check", "--offline", "--config"])
        .arg(&path)
        .current_dir(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(stdout.starts_with("FAIL config"), "{stdout}");
    assert!(stdout.contains("safety.link_timeout_s"), "{stdout}");
    fs::remove_dir_all(dir).unwrap();
}
