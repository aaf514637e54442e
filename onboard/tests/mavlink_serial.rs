//! The `serial:DEVICE:BAUD` link on a real terminal device: a pseudo-terminal pair opened by
//! `tests/py/pty_peer.py` (Python's standard library), whose other end carries
//! flight-controller frames written with the `mavlink` crate and hands back what the backend
//! sends.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::fmt::Write as _;
use std::io::{BufRead as _, BufReader, Write as _};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use gta_onboard::config::{Autopilot, MavlinkFlavor};
use gta_onboard::hal::{Clock, SystemClock};
use gta_onboard::mavlink::{FlightMode, LinkParams, MavlinkAutopilot};
use mavlink::MavHeader;
use mavlink::dialects::common::{
    ATTITUDE_QUATERNION_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavMessage,
    MavModeFlag, MavState, MavType,
};

fn hex(msg: &MavMessage, seq: u8) -> String {
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    };
    let mut buf = Vec::new();
    mavlink::write_v2_msg(&mut buf, header, msg).unwrap();
    let mut s = String::with_capacity(2 * buf.len() + 1);
    for b in &buf {
        let _ = write!(s, "{b:02x}");
    }
    s.push('\n');
    s
}

fn unhex(line: &str) -> Vec<u8> {
    (0..line.len() / 2)
        .map(|i| u8::from_str_radix(&line[2 * i..2 * i + 2], 16).unwrap())
        .collect()
}

#[test]
fn serial_link_on_a_pseudo_terminal() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/pty_peer.py");
    let mut peer = Command::new("python3")
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 is needed for the serial test (it opens the pseudo-terminal)");
    let mut out = BufReader::new(peer.stdout.take().unwrap());
    let mut input = peer.stdin.take().unwrap();
    let mut device = String::new();
    out.read_line(&mut device).unwrap();
    let device = device.trim().to_owned();
    assert!(device.starts_with("/dev/"), "{device:?}");

    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let config = Autopilot {
        flavor: MavlinkFlavor::Ardupilot,
        url: format!("serial:{device}:57600"),
        ..Autopilot::default()
    };
    let ap = MavlinkAutopilot::connect(&config, clock, LinkParams::default()).unwrap();
    let frames = [
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: 500,
            q1: 1.0,
            ..ATTITUDE_QUATERNION_DATA::DEFAULT
        }),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 510,
            z: -1.5,
            ..LOCAL_POSITION_NED_DATA::DEFAULT
        }),
    ];
    for (i, f) in frames.iter().enumerate() {
        input.write_all(hex(f, i as u8).as_bytes()).unwrap();
    }
    input.flush().unwrap();
    let t = ap.wait_ready(Duration::from_secs(5)).unwrap_or_else(|e| {
        let t = ap.telemetry();
        panic!(
            "{e}: {} messages, {} link errors",
            t.messages, t.link_errors
        )
    });
    assert_eq!(t.mode(), Some(FlightMode::Guided));
    assert!(t.armed());
    // An idle serial line (reads time out) is not a link error.
    assert_eq!(t.link_errors, 0);
    let z = t.pose.unwrap().world_from_body.translation.z;
    assert!((z - 1.5).abs() < 1e-6, "{z}");

    // The backend's own heartbeat comes back over the line.
    let mut bytes = Vec::new();
    let mut ours = false;
    for _ in 0..200 {
        let mut line = String::new();
        if out.read_line(&mut line).unwrap() == 0 {
            break;
        }
        bytes.extend(unhex(line.trim()));
        let mut reader = mavlink::MavlinkReader::new(bytes.as_slice());
        while let Ok((h, msg)) = reader.read_any_message::<MavMessage>() {
            if let MavMessage::HEARTBEAT(hb) = msg {
                assert_eq!(h.component_id, 191);
                ours |= hb.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER;
            }
        }
        if ours {
            break;
        }
    }
    assert!(ours, "no onboard heartbeat on the serial line");
    drop(ap);
    drop(input);
    let _ = peer.wait();
}
