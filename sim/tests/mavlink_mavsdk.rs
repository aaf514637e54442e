//! MAVSDK (`mavsdk==4.1.0`, the native binding from `PyPI`), a real third-party `MAVLink`
//! client, flies the simulated drone through `gta-sim serve` (the script is
//! `sim/tests/py/mavsdk_drone.py`): arm, offboard to 1.5 m, 3 m north, land, auto-disarm,
//! MAVSDK's telemetry checked against the simulator's truth. MAVSDK is installed by `.ci/run`;
//! without it these tests fail.

use std::path::Path;
use std::process::Command;

fn mavsdk_flies(autopilot: &str) {
    let probe = Command::new("python3")
        .args(["-c", "import mavsdk"])
        .output()
        .expect("python3 is needed for the MAVSDK interop test");
    assert!(
        probe.status.success(),
        "MAVSDK is missing: python3 -m pip install --break-system-packages mavsdk==4.1.0 \
         (.ci/run installs it)\n{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/mavsdk_drone.py");
    let out = Command::new("python3")
        .arg(&script)
        .args([env!("CARGO_BIN_EXE_gta-sim"), autopilot])
        .output()
        .expect("running the MAVSDK script");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "MAVSDK flight ({autopilot}) failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("landed at NED"), "{stdout}");
    eprintln!("{stdout}");
}

#[test]
fn mavsdk_flies_the_px4_like_drone_offboard() {
    mavsdk_flies("px4");
}

#[test]
fn mavsdk_flies_the_ardupilot_like_drone_guided() {
    mavsdk_flies("ardupilot");
}
