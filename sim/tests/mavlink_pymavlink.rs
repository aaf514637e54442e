//! pymavlink, a real third-party `MAVLink` peer from `PyPI`, flies the simulated drone through
//! `gta-sim serve` (the script is `sim/tests/py/pymavlink_drone.py`): arm, take off to 1.5 m,
//! fly 3 m north with position setpoints, land, auto-disarm, positions checked against the
//! simulator's truth. pymavlink is installed by `.ci/run`; without it these tests fail.

use std::path::Path;
use std::process::Command;

fn pymavlink_flies(autopilot: &str) {
    let probe = Command::new("python3")
        .args(["-c", "import pymavlink"])
        .output()
        .expect("python3 is needed for the pymavlink interop test");
    assert!(
        probe.status.success(),
        "pymavlink is missing: python3 -m pip install --break-system-packages pymavlink==2.4.50 \
         (.ci/run installs it)\n{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/pymavlink_drone.py");
    let out = Command::new("python3")
        .arg(&script)
        .args([env!("CARGO_BIN_EXE_gta-sim"), autopilot])
        .output()
        .expect("running the pymavlink script");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "pymavlink flight ({autopilot}) failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("landed at NED"), "{stdout}");
    eprintln!("{stdout}");
}

#[test]
fn pymavlink_flies_the_px4_like_drone_in_offboard() {
    pymavlink_flies("px4");
}

#[test]
fn pymavlink_flies_the_ardupilot_like_drone_in_guided() {
    pymavlink_flies("ardupilot");
}
