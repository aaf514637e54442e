//! The `tcpout:` link over a real loopback TCP socket (the simulator speaks UDP only): a peer
//! on the other end of the socket writes flight-controller frames with the `mavlink` crate and
//! reads what the backend sends — its heartbeat, the stream requests, a command whose refusal
//! it answers.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::io::Write as _;
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use gta_onboard::config::{Autopilot, MavlinkFlavor};
use gta_onboard::hal::{Clock, SystemClock};
use gta_onboard::mavlink::{Error, FlightMode, LinkParams, MavlinkAutopilot};
use mavlink::MavHeader;
use mavlink::dialects::common::{
    ATTITUDE_QUATERNION_DATA, COMMAND_ACK_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA,
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState, MavType,
    STATUSTEXT_DATA,
};

fn write(stream: &mut TcpStream, seq: &mut u8, msg: &MavMessage) {
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: *seq,
    };
    *seq = seq.wrapping_add(1);
    let mut buf = Vec::new();
    mavlink::write_v2_msg(&mut buf, header, msg).unwrap();
    stream.write_all(&buf).unwrap();
}

/// A PX4 flight controller's heartbeat in AUTO.LOITER, disarmed.
/// The flight controller's pose: a level `ATTITUDE_QUATERNION` at `ms.0` and a
/// `LOCAL_POSITION_NED` at `ms.1` (boot time, ms) at `ned` (m).
fn write_pose(stream: &mut TcpStream, seq: &mut u8, ms: (u32, u32), ned: [f32; 3]) {
    write(
        stream,
        seq,
        &MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: ms.0,
            q1: 1.0,
            ..ATTITUDE_QUATERNION_DATA::DEFAULT
        }),
    );
    write(
        stream,
        seq,
        &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: ms.1,
            x: ned[0],
            y: ned[1],
            z: ned[2],
            ..LOCAL_POSITION_NED_DATA::DEFAULT
        }),
    );
}

fn px4_loiter_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: (4 << 16) | (3 << 24),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

#[test]
fn tcp_link_telemetry_heartbeat_stream_requests_a_refused_arm_and_an_unanswered_command() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let config = Autopilot {
        flavor: MavlinkFlavor::Px4,
        url: format!("tcpout:127.0.0.1:{port}"),
        ..Autopilot::default()
    };
    let params = LinkParams {
        ack_timeout: Duration::from_millis(1500),
        stream_silence: Duration::from_millis(500),
        ..LinkParams::default()
    };
    let ap = Arc::new(MavlinkAutopilot::connect(&config, clock, params).unwrap());
    let (mut stream, _) = listener.accept().unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let mut seq = 0;
    // The flight controller: heartbeat in AUTO.LOITER, one pose.
    write(&mut stream, &mut seq, &px4_loiter_heartbeat());
    write_pose(&mut stream, &mut seq, (1000, 1010), [1.0, 2.0, -3.0]);
    let t = ap.wait_ready(Duration::from_secs(5)).unwrap();
    assert_eq!(t.mode(), Some(FlightMode::Hold));
    assert!(!t.armed());
    let p = t.pose.unwrap();
    assert_eq!(p.time_boot_ms, 1010);
    let v = p.world_from_body.translation.vector;
    assert_eq!([v.x, v.y, v.z], [1.0, -2.0, 3.0], "NED to z-up world");

    // What the backend sends: its own heartbeat and, with no pose for 0.5 s, the stream
    // requests; then the arm command, refused.
    let arm = {
        let ap = ap.clone();
        std::thread::spawn(move || ap.arm())
    };
    let mut reader = mavlink::MavlinkReader::new(stream.try_clone().unwrap());
    let (mut heartbeat, mut intervals, mut arm_seen) = (false, 0, false);
    while !(heartbeat && intervals >= 4 && arm_seen) {
        let (h, msg) = reader
            .read_any_message::<MavMessage>()
            .expect("the backend keeps sending");
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                assert_eq!(hb.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                assert_eq!((h.system_id, h.component_id), (1, 191));
                heartbeat = true;
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                intervals += 1;
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                assert_eq!((c.param1, c.target_system, c.target_component), (1.0, 1, 1));
                if !arm_seen {
                    arm_seen = true;
                    write(
                        &mut stream,
                        &mut seq,
                        &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                            command: c.command,
                            result: MavResult::MAV_RESULT_DENIED,
                        }),
                    );
                    write(
                        &mut stream,
                        &mut seq,
                        &MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                            severity: MavSeverity::MAV_SEVERITY_WARNING,
                            text: "Arming denied: test".into(),
                        }),
                    );
                }
            }
            _ => {}
        }
    }
    match arm.join().unwrap() {
        Err(Error::Refused {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_DENIED,
            reason: Some(r),
        }) => assert_eq!(r, "Arming denied: test"),
        other => panic!("expected the refusal, got {other:?}"),
    }

    // A command nobody answers is sent three times (confirmation 0, 1, 2) within the ack
    // timeout, then reported as a timeout naming it.
    let takeoff = {
        let ap = ap.clone();
        std::thread::spawn(move || ap.takeoff_command(1.5))
    };
    let mut confirmations = Vec::new();
    while confirmations.len() < 3 {
        let (_, msg) = reader
            .read_any_message::<MavMessage>()
            .expect("the backend keeps sending");
        if let MavMessage::COMMAND_LONG(c) = msg
            && c.command == MavCmd::MAV_CMD_NAV_TAKEOFF
        {
            assert!((c.param7 - 1.5).abs() < 1e-6);
            confirmations.push(c.confirmation);
        }
    }
    assert_eq!(confirmations, [0, 1, 2]);
    match takeoff.join().unwrap() {
        Err(Error::Timeout {
            command: MavCmd::MAV_CMD_NAV_TAKEOFF,
            timeout_s,
        }) => assert!((timeout_s - 1.5).abs() < 1e-9),
        other => panic!("expected a timeout, got {other:?}"),
    }
}

/// Lockstep mode (`LinkParams::lockstep`): nothing goes out until the caller pumps, the count of
/// what went out names the last message's number on the wire, the flight controller's last
/// number is what was read, and poses are filed at the flight controller's time, not at their
/// arrival (the robot's clock here stands still at 0).
#[test]
fn lockstep_sends_only_when_pumped_names_sequence_numbers_and_files_poses_at_fc_time() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let clock = Arc::new(gta_onboard::hal::ManualClock::new(
        gta_proto::wire::Timestamp::from_ns(0),
    ));
    let config = Autopilot {
        flavor: MavlinkFlavor::Px4,
        url: format!("tcpout:127.0.0.1:{port}"),
        ..Autopilot::default()
    };
    let params = LinkParams {
        lockstep: true,
        ..LinkParams::default()
    };
    let ap = MavlinkAutopilot::connect(&config, clock.clone(), params).unwrap();
    let (mut stream, _) = listener.accept().unwrap();
    assert_eq!(ap.last_sent_sequence(), None);
    assert_eq!(ap.last_fc_sequence(), None);

    // Unpumped, the backend is silent.
    stream
        .set_read_timeout(Some(Duration::from_millis(300)))
        .unwrap();
    let mut reader = mavlink::MavlinkReader::new(stream.try_clone().unwrap());
    assert!(
        reader.read_any_message::<MavMessage>().is_err(),
        "nothing before the first pump"
    );
    ap.pump();
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let (h, msg) = reader.read_any_message::<MavMessage>().unwrap();
    assert!(matches!(msg, MavMessage::HEARTBEAT(_)), "{msg:?}");
    assert_eq!(ap.last_sent_sequence(), Some(h.sequence));
    // A second pump at the same instant owes nothing: the heartbeat is due once a second.
    ap.pump();
    assert_eq!(ap.last_sent_sequence(), Some(h.sequence));

    // The flight controller: a heartbeat and two poses 100 ms apart (its boot time).
    let mut seq = 40;
    write(&mut stream, &mut seq, &px4_loiter_heartbeat());
    for (ms, x) in [(1000, 0.0), (1100, 1.0)] {
        write_pose(&mut stream, &mut seq, (ms, ms), [x, 0.0, 0.0]);
    }
    let last = seq.wrapping_sub(1);
    for _ in 0..500 {
        if ap.last_fc_sequence() == Some(last) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(ap.last_fc_sequence(), Some(last), "every message read");
    let mid = ap
        .pose_at(gta_proto::wire::Timestamp::from_ns(1_050_000_000))
        .expect("poses filed at 1.0 s and 1.1 s of the flight controller's time");
    assert!((mid.translation.vector.x - 0.5).abs() < 1e-9, "{mid:?}");
    assert!(
        ap.pose_at(gta_proto::wire::Timestamp::from_ns(0)).is_err(),
        "not at their arrival time (the clock stands at 0)"
    );
    // The pump now streams the stream requests too (the flight controller has appeared, the
    // pose is new), and counts them.
    clock.advance(Duration::from_secs(2));
    ap.pump();
    let mut numbers = Vec::new();
    while numbers.len() < 5 {
        let (h, _) = reader.read_any_message::<MavMessage>().unwrap();
        numbers.push(h.sequence);
    }
    assert_eq!(ap.last_sent_sequence(), numbers.last().copied());
}
