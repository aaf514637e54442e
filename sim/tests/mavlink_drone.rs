//! The simulated drone over real UDP: `gta-sim serve` as a separate process, driven by a
//! `MAVLink` 2 client written with the `mavlink` crate, the way a companion computer drives
//! PX4 or ArduPilot. Positions are checked against the simulator's truth (its run report).

#![allow(deprecated, reason = "ArduPilot GCSs still send REQUEST_DATA_STREAM")]
#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failed unwrap is a failed test"
)]

use std::collections::HashMap;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    COMMAND_LONG_DATA, MavAutopilot, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag,
    MavResult, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavlink::{MavHeader, Message as _};

/// Simulation speed for the tests: fast, with room for a loaded machine.
const SPEED: &str = "4";
/// Wall-clock patience for any one phase.
const PATIENCE: Duration = Duration::from_secs(40);

/// The wall clock (tests wait on a real process).
#[expect(
    clippy::disallowed_methods,
    reason = "the test waits on a real process in wall time"
)]
fn now() -> Instant {
    Instant::now()
}

struct Sim {
    child: Child,
    report: PathBuf,
}

impl Sim {
    fn start(autopilot: &str, client_port: u16, name: &str) -> Self {
        let report = std::env::temp_dir().join(format!(
            "gta-sim-mavlink-{name}-{}.json",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&report);
        let child = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
            .args([
                "serve",
                "--scene",
                "empty",
                "--vehicle",
                "drone",
                "--autopilot",
                autopilot,
                "--mavlink",
                &format!("udp:127.0.0.1:{client_port}"),
                "--mavlink-listen",
                "udp:127.0.0.1:0",
                "--speed",
                SPEED,
                "--duration-s",
                "600",
                "--report",
            ])
            .arg(&report)
            .stdout(Stdio::null())
            .spawn()
            .expect("starting gta-sim serve");
        Self { child, report }
    }

    /// Stops the simulator with SIGINT (as Ctrl-C) and returns its run report.
    fn stop(mut self) -> serde_json::Value {
        let status = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
        let t0 = now();
        let exit = loop {
            if let Some(s) = self.child.try_wait().expect("waiting for gta-sim") {
                break s;
            }
            assert!(t0.elapsed() < PATIENCE, "gta-sim did not exit on SIGINT");
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(exit.success(), "gta-sim serve exited with {exit}");
        let text = std::fs::read_to_string(&self.report).expect("the run report");
        let _ = std::fs::remove_file(&self.report);
        serde_json::from_str(&text).expect("the run report is JSON")
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A `MAVLink` peer on its own UDP socket.
struct Client {
    socket: UdpSocket,
    fc: Option<SocketAddr>,
    seq: u8,
    latest: HashMap<u32, MavMessage>,
    acks: Vec<(MavCmd, MavResult)>,
    texts: Vec<String>,
}

impl Client {
    fn new() -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket.set_nonblocking(true).unwrap();
        Self {
            socket,
            fc: None,
            seq: 0,
            latest: HashMap::new(),
            acks: Vec::new(),
            texts: Vec::new(),
        }
    }

    fn port(&self) -> u16 {
        self.socket.local_addr().unwrap().port()
    }

    /// Reads whatever has arrived (never blocks).
    fn pump(&mut self) {
        let mut buf = [0u8; 2048];
        while let Ok((n, from)) = self.socket.recv_from(&mut buf) {
            self.fc = Some(from);
            let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((h, msg)) = reader.read_any_message::<MavMessage>() {
                assert_eq!(h.system_id, 1);
                match &msg {
                    MavMessage::COMMAND_ACK(a) => self.acks.push((a.command, a.result)),
                    MavMessage::STATUSTEXT(t) => {
                        self.texts.push(t.text.to_str().unwrap_or("").to_owned());
                    }
                    _ => {}
                }
                self.latest.insert(msg.message_id(), msg);
            }
        }
    }

    fn send(&mut self, msg: &MavMessage) {
        let fc = self.fc.expect("no heartbeat from the FC yet");
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let mut buf = Vec::new();
        mavlink::write_v2_msg(&mut buf, header, msg).unwrap();
        self.socket.send_to(&buf, fc).unwrap();
    }

    /// Pumps (calling `each` every ~20 ms) until `done` holds.
    fn until(
        &mut self,
        what: &str,
        mut each: impl FnMut(&mut Self),
        mut done: impl FnMut(&Self) -> bool,
    ) {
        let t0 = now();
        let mut last: Option<Instant> = None;
        loop {
            self.pump();
            if done(self) {
                return;
            }
            if last.is_none_or(|t| t.elapsed() >= Duration::from_millis(20)) {
                last = Some(now());
                each(self);
            }
            assert!(
                t0.elapsed() < PATIENCE,
                "timed out waiting for {what}; texts {:?}, latest {:?}",
                self.texts,
                self.latest.get(&32)
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn wait(&mut self, what: &str, done: impl FnMut(&Self) -> bool) {
        self.until(what, |_| {}, done);
    }

    /// Sends a command and waits for its ack (while running `each`).
    fn command_with(
        &mut self,
        command: MavCmd,
        p: [f32; 7],
        mut each: impl FnMut(&mut Self),
    ) -> MavResult {
        self.acks.clear();
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }));
        self.until("a COMMAND_ACK", &mut each, |c| {
            c.acks.iter().any(|(cmd, _)| *cmd == command)
        });
        let result = self
            .acks
            .iter()
            .find(|(cmd, _)| *cmd == command)
            .map(|(_, r)| *r)
            .unwrap();
        // The refusal's reason follows its ack.
        self.pump();
        eprintln!("{command:?} -> {result:?}; texts so far {:?}", self.texts);
        result
    }

    fn command(&mut self, command: MavCmd, p: [f32; 7]) -> MavResult {
        self.command_with(command, p, |_| {})
    }

    fn heartbeat(&self) -> Option<&mavlink::dialects::common::HEARTBEAT_DATA> {
        match self.latest.get(&0) {
            Some(MavMessage::HEARTBEAT(h)) => Some(h),
            _ => None,
        }
    }

    fn armed(&self) -> bool {
        self.heartbeat().is_some_and(|h| {
            h.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
        })
    }

    fn local(&self) -> Option<[f32; 7]> {
        match self.latest.get(&32) {
            Some(MavMessage::LOCAL_POSITION_NED(p)) => Some([
                p.x,
                p.y,
                p.z,
                p.vx,
                p.vy,
                p.vz,
                p.time_boot_ms as f32 * 1e-3,
            ]),
            _ => None,
        }
    }

    fn near(&self, x: f32, y: f32, z: f32, tol: f32) -> bool {
        self.local().is_some_and(|p| {
            let d = ((p[0] - x).powi(2) + (p[1] - y).powi(2) + (p[2] - z).powi(2)).sqrt();
            let v = (p[3].powi(2) + p[4].powi(2) + p[5].powi(2)).sqrt();
            d < tol && v < 0.2
        })
    }

    fn landed(&self) -> bool {
        matches!(self.latest.get(&245), Some(MavMessage::EXTENDED_SYS_STATE(s))
            if s.landed_state == MavLandedState::MAV_LANDED_STATE_ON_GROUND)
    }

    fn setpoint(&mut self, x: f32, y: f32, z: f32) {
        self.setpoint_yaw(x, y, z, 0.0);
    }

    /// A position setpoint with a NED heading (radians clockwise from north).
    fn setpoint_yaw(&mut self, x: f32, y: f32, z: f32, yaw: f32) {
        let ignore = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
        self.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
            SET_POSITION_TARGET_LOCAL_NED_DATA {
                x,
                y,
                z,
                yaw,
                type_mask: ignore,
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
            },
        ));
    }

    /// Waits for the first heartbeat and for the estimator (sim time past 1 s).
    fn connect(&mut self, autopilot: MavAutopilot) {
        self.wait("a HEARTBEAT", |c| c.heartbeat().is_some());
        assert_eq!(self.heartbeat().unwrap().autopilot, autopilot);
    }
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().expect("a number")
}

/// The last true NED position, and the highest true altitude above the start, from a report.
fn truth(report: &serde_json::Value) -> ([f64; 3], f64) {
    let traj = report["trajectory"].as_array().expect("a trajectory");
    assert!(traj.len() > 50, "{} samples", traj.len());
    let last = &traj[traj.len() - 1]["ned"];
    let top = traj
        .iter()
        .map(|s| -f(&s["ned"][2]))
        .fold(f64::NEG_INFINITY, f64::max);
    ([f(&last[0]), f(&last[1]), f(&last[2])], top)
}

#[test]
fn px4_offboard_flight_arm_takeoff_fly_3_m_land() {
    let mut c = Client::new();
    let sim = Sim::start("px4", c.port(), "px4");
    c.connect(MavAutopilot::MAV_AUTOPILOT_PX4);
    c.wait("LOCAL_POSITION_NED after 1 s", |c| {
        c.local().is_some_and(|p| p[6] > 1.0)
    });
    assert!(c.latest.contains_key(&331), "PX4-like streams ODOMETRY");
    // OFFBOARD needs a setpoint stream first.
    let offboard = [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, offboard),
        MavResult::MAV_RESULT_DENIED
    );
    let hover = |c: &mut Client| c.setpoint(0.0, 0.0, -1.5);
    for _ in 0..10 {
        hover(&mut c);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        c.command_with(MavCmd::MAV_CMD_DO_SET_MODE, offboard, hover),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        c.command_with(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            hover
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.until("hover at 1.5 m", hover, |c| c.near(0.0, 0.0, -1.5, 0.1));
    assert!(c.armed());
    let go = |c: &mut Client| c.setpoint(3.0, 0.0, -1.5);
    c.until("3 m north", go, |c| c.near(3.0, 0.0, -1.5, 0.1));
    // Face north-east (NED yaw +45°, clockwise from north): ATTITUDE reports that heading,
    // and the true yaw (world, counter-clockwise) is −45°.
    let turn = |c: &mut Client| c.setpoint_yaw(3.0, 0.0, -1.5, std::f32::consts::FRAC_PI_4);
    c.until("the heading", turn, |c| {
        matches!(c.latest.get(&30), Some(MavMessage::ATTITUDE(a))
            if (a.yaw - std::f32::consts::FRAC_PI_4).abs() < 0.05 && a.yawspeed.abs() < 0.05)
    });
    assert!(c.near(3.0, 0.0, -1.5, 0.1), "{:?}", c.local());
    assert_eq!(
        c.command_with(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7], turn),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.wait("touchdown and disarm", |c| c.landed() && !c.armed());
    let seen = c.local().unwrap();
    let report = sim.stop();
    let (last, top) = truth(&report);
    assert!(
        (last[0] - 3.0).abs() < 0.3 && last[1].abs() < 0.3,
        "{last:?}"
    );
    assert!(last[2].abs() < 0.1, "landed: {last:?}");
    assert!((top - 1.5).abs() < 0.3, "highest {top}");
    let traj = report["trajectory"].as_array().unwrap();
    let true_yaw = f(&traj[traj.len() - 1]["yaw_rad"]);
    assert!(
        (true_yaw + std::f64::consts::FRAC_PI_4).abs() < 0.05,
        "true yaw {true_yaw}"
    );
    // What the FC reported agrees with the truth.
    assert!(
        (f64::from(seen[0]) - last[0]).abs() < 0.05,
        "{seen:?} vs {last:?}"
    );
    assert_eq!(f(&report["collisions"]), 0.0);
}

#[test]
fn px4_offboard_loss_triggers_the_failsafe() {
    let mut c = Client::new();
    let sim = Sim::start("px4", c.port(), "failsafe");
    c.connect(MavAutopilot::MAV_AUTOPILOT_PX4);
    c.wait("LOCAL_POSITION_NED after 1 s", |c| {
        c.local().is_some_and(|p| p[6] > 1.0)
    });
    let hover = |c: &mut Client| c.setpoint(0.0, 0.0, -1.2);
    for _ in 0..10 {
        hover(&mut c);
        std::thread::sleep(Duration::from_millis(20));
    }
    let offboard = [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        c.command_with(MavCmd::MAV_CMD_DO_SET_MODE, offboard, hover),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        c.command_with(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            hover
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.until("hover at 1.2 m", hover, |c| c.near(0.0, 0.0, -1.2, 0.1));
    // Stop sending: the FC must notice within 0.5 s of simulation time and land.
    let land_mode = (4u32 << 16) | (6u32 << 24);
    c.wait("the failsafe", |c| {
        c.texts.iter().any(|t| t.contains("Failsafe"))
            && c.heartbeat().is_some_and(|h| h.custom_mode == land_mode)
    });
    c.wait("touchdown and disarm", |c| c.landed() && !c.armed());
    let report = sim.stop();
    let (last, top) = truth(&report);
    assert!(
        last[2].abs() < 0.1 && (top - 1.2).abs() < 0.3,
        "{last:?} {top}"
    );
}

#[test]
fn ardupilot_guided_flight_streams_on_request_takeoff_fly_3_m_land() {
    let mut c = Client::new();
    let sim = Sim::start("ardupilot", c.port(), "ardupilot");
    c.connect(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    // Only heartbeats until rates are requested.
    let t0 = now();
    while t0.elapsed() < Duration::from_millis(300) {
        c.pump();
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(
        c.latest.keys().all(|id| *id == 0),
        "ArduPilot-like streams before a request: {:?}",
        c.latest.keys()
    );
    c.send(&MavMessage::REQUEST_DATA_STREAM(
        mavlink::dialects::common::REQUEST_DATA_STREAM_DATA {
            req_message_rate: 10,
            target_system: 1,
            target_component: 1,
            req_stream_id: mavlink::dialects::common::MavDataStream::MAV_DATA_STREAM_ALL,
            start_stop: 1,
        },
    ));
    c.wait("LOCAL_POSITION_NED after 1 s", |c| {
        c.local().is_some_and(|p| p[6] > 1.0)
    });
    assert_eq!(
        c.command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [331.0, 1e5, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_UNSUPPORTED,
        "no ODOMETRY on ArduPilot-like"
    );
    assert!(!c.latest.contains_key(&331));
    // Arming in STABILIZE is refused; GUIDED (4) is armable.
    let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        c.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm),
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        c.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.wait("GUIDED in the HEARTBEAT", |c| {
        c.heartbeat().is_some_and(|h| h.custom_mode == 4)
    });
    assert_eq!(
        c.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        c.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.wait("1.5 m", |c| c.near(0.0, 0.0, -1.5, 0.1));
    // GUIDED needs no stream: a target every 0.5 s of wall time is plenty.
    let mut k = 0;
    c.until(
        "3 m north",
        |c| {
            if k % 25 == 0 {
                c.setpoint(3.0, 0.0, -1.5);
            }
            k += 1;
        },
        |c| c.near(3.0, 0.0, -1.5, 0.1),
    );
    assert_eq!(
        c.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, 9.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    c.wait("touchdown and disarm", |c| c.landed() && !c.armed());
    let report = sim.stop();
    let (last, top) = truth(&report);
    assert!(
        (last[0] - 3.0).abs() < 0.3 && last[1].abs() < 0.3,
        "{last:?}"
    );
    assert!(
        last[2].abs() < 0.1 && (top - 1.5).abs() < 0.3,
        "{last:?} {top}"
    );
}
