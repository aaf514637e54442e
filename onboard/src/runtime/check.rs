//! `gta-onboard check`'s device checks, run against what the robot will run with: the camera
//! delivers frames, the pose is valid and fresh, the autopilot (flight controller or Nav2) is
//! reachable (and in which mode), the server accepts the robot's session. Each is one
//! [`Check`] line; each waits at most [`CheckOptions::wait`]. Nothing moves: the flight
//! controller is only listened to (and asked for its streams), no Nav2 goal is sent, the servo
//! is not driven (a PWM channel is only opened for writing).
//!
//! The server check opens a real session (TLS with the pinned certificate, `Hello` with the
//! token, `Welcome`) and closes it: run `check` before `run`, not beside it, or the server sees
//! the robot reconnect.

use std::sync::Arc;
use std::sync::RwLock;
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::wire::Timestamp;

use super::vehicle::rover_pose_source;
use super::{Recorder, hello, realsense_capture, ros2, run_clock, wall_now};
use crate::config::{AutopilotBackend, CameraBackend, Config, MavlinkFlavor, VehicleKind};
use crate::hal::Clock;
use crate::mapping::CameraIntrinsics;
use crate::mavlink::{LinkParams, MavlinkAutopilot};
use crate::pose::{BufferParams, PoseBuffer};
use crate::preflight::{Check, check};
use crate::ros2::{PoseSource, Ros2Pose};
use crate::uplink::{self, UplinkConfig};
use ::mavlink::dialects::common::MavAutopilot;

/// How the device checks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckOptions {
    /// Stamps are simulation time (`/clock`), as for `run --sim-time`.
    pub sim_time: bool,
    /// The longest each check waits.
    pub wait: Duration,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            sim_time: false,
            wait: Duration::from_secs(5),
        }
    }
}

/// After the first frame, frames are counted this long for the rate.
const RATE_WINDOW: Duration = Duration::from_secs(1);

fn age_ms(now: Timestamp, then: Timestamp) -> i64 {
    (now.ns - then.ns) / 1_000_000
}

/// Polls `done` every 10 ms for up to `wait` of wall time (a device answers in wall time,
/// whatever clock its stamps are on).
fn poll_for(wait: Duration, mut done: impl FnMut() -> bool) -> bool {
    let start = wall_now();
    loop {
        if done() {
            return true;
        }
        if start.elapsed() >= wait {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The device checks, in order: camera, pose, autopilot, server (and the servo's PWM channel
/// when there is one).
pub fn device_checks(config: &Config, options: &CheckOptions) -> Vec<Check> {
    let needs_ros = options.sim_time
        || config.camera.backend == CameraBackend::Ros2
        || config.autopilot.backend == AutopilotBackend::Nav2;
    let ctx = if needs_ros {
        match ros2::context_from_config(&config.ros2) {
            Ok(c) => Some(c),
            Err(e) => {
                let why = format!("the ROS 2 participant: {e}");
                return ["camera", "pose", "autopilot"]
                    .into_iter()
                    .map(|n| check(n, Err(why.clone())))
                    .chain([server(config, None, options)])
                    .collect();
            }
        }
    } else {
        None
    };
    // With sim time, the clock thread lives as long as these checks.
    let mut _sim_clock = None;
    let clock: Arc<dyn Clock> = match (&ctx, options.sim_time) {
        (Some(ctx), true) => match run_clock(ctx, true, None) {
            Ok(rc) => {
                let clock = rc.clock.clone();
                _sim_clock = Some(rc);
                clock
            }
            Err(e) => {
                let why = e.to_string();
                return ["camera", "pose", "autopilot"]
                    .into_iter()
                    .map(|n| check(n, Err(why.clone())))
                    .chain([server(config, None, options)])
                    .collect();
            }
        },
        _ => Arc::new(crate::hal::SystemClock::new()),
    };
    let (camera_check, intrinsics) = camera(config, ctx.as_ref(), &clock, options);
    let mut checks = vec![camera_check];
    match config.robot.kind {
        VehicleKind::Drone => checks.extend(drone(config, &clock, options)),
        VehicleKind::Rover => checks.extend(rover(config, ctx.as_ref(), &clock, options)),
    }
    if let Some(c) = servo_pwm(config) {
        checks.push(c);
    }
    checks.push(server(config, intrinsics.as_ref(), options));
    checks
}

/// Frames arriving: size, rate, age of the newest.
fn camera(
    config: &Config,
    ctx: Option<&ros2_client::Context>,
    clock: &Arc<dyn Clock>,
    options: &CheckOptions,
) -> (Check, Option<CameraIntrinsics>) {
    let period = Duration::from_millis(5);
    let started = match config.camera.backend {
        CameraBackend::Replay => Err("camera.backend = \"replay\" is not a live camera".to_owned()),
        CameraBackend::Realsense => realsense_capture(config, clock, &Recorder::default(), period)
            .map(|(f, t)| (f, t, None))
            .map_err(|e| e.to_string()),
        CameraBackend::Ros2 => ctx
            .ok_or_else(|| "no ROS 2 participant".to_owned())
            .and_then(|ctx| {
                let mut node =
                    ros2::node(ctx, "gta_onboard_check_camera").map_err(|e| e.to_string())?;
                let camera = ros2::Ros2Camera::from_config(&mut node, &config.camera)
                    .map_err(|e| e.to_string())?;
                let (f, t) = ros2::capture::spawn(move || camera, clock.clone(), 64, period)
                    .map_err(|e| e.to_string())?;
                Ok((f, t, Some(node)))
            }),
    };
    let (frames, capture, _node) = match started {
        Ok(s) => s,
        Err(e) => return (check("camera", Err(e)), None),
    };
    let source = match config.camera.backend {
        CameraBackend::Ros2 => format!("on {}", config.camera.depth_topic),
        _ => "from the RealSense camera".to_owned(),
    };
    let Some(first) = frames.recv_timeout(options.wait) else {
        let s = frames.stats();
        capture.stop();
        return (
            check(
                "camera",
                Err(format!(
                    "no frame {source} within {:.0} s ({} dropped: {s:?})",
                    options.wait.as_secs_f64(),
                    s.dropped()
                )),
            ),
            None,
        );
    };
    let start = wall_now();
    let mut newest = first.stamp;
    let mut count = 0u32;
    while start.elapsed() < RATE_WINDOW {
        if let Some(f) = frames.recv_timeout(RATE_WINDOW.saturating_sub(start.elapsed())) {
            newest = f.stamp;
            count += 1;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let stats = frames.stats();
    capture.stop();
    let i = first.intrinsics;
    let age = age_ms(clock.now(), newest);
    let limit_ms = (config.camera.max_frame_age_s * 1000.0).round();
    #[allow(clippy::cast_precision_loss)]
    let detail = format!(
        "{}x{} {source}, {:.1} Hz over {elapsed:.1} s, newest {age} ms old, {} dropped",
        i.width,
        i.height,
        f64::from(count) / elapsed,
        stats.dropped()
    );
    #[allow(clippy::cast_precision_loss)]
    let fresh = (age as f64) <= limit_ms.max(1000.0);
    let result = if count == 0 {
        Err(format!("{detail}: only one frame"))
    } else if fresh {
        Ok(detail)
    } else {
        Err(format!(
            "{detail}: stale (stamps on another clock? --sim-time for the simulator)"
        ))
    };
    (check("camera", result), Some(i))
}

/// The flight controller: pose and heartbeat.
fn drone(config: &Config, clock: &Arc<dyn Clock>, options: &CheckOptions) -> Vec<Check> {
    let ap =
        match MavlinkAutopilot::connect(&config.autopilot, clock.clone(), LinkParams::default()) {
            Ok(ap) => ap,
            Err(e) => {
                let why = format!("the flight controller link {}: {e}", config.autopilot.url);
                return vec![
                    check("pose", Err(why.clone())),
                    check("autopilot", Err(why)),
                ];
            }
        };
    let t = ap
        .wait_ready(options.wait)
        .unwrap_or_else(|_| ap.telemetry());
    let now = clock.now();
    let pose = match &t.pose {
        Some(p) => {
            let age = age_ms(now, p.received);
            let v = p.world_from_body.translation.vector;
            let detail = format!(
                "local position ({:.2}, {:.2}, {:.2}) m, {age} ms old",
                v.x, v.y, v.z
            );
            #[allow(clippy::cast_precision_loss)]
            if age as f64 <= config.safety.pose_timeout_s * 1000.0 {
                Ok(detail)
            } else {
                Err(format!(
                    "{detail}, older than safety.pose_timeout_s = {} s",
                    config.safety.pose_timeout_s
                ))
            }
        }
        None => Err(format!(
            "no LOCAL_POSITION_NED + ATTITUDE_QUATERNION (or ODOMETRY) from {} within {:.0} s",
            config.autopilot.url,
            options.wait.as_secs_f64()
        )),
    };
    let autopilot = match &t.heartbeat {
        Some(h) => {
            let (firmware, matches) = match h.autopilot {
                MavAutopilot::MAV_AUTOPILOT_PX4 => (
                    "PX4".to_owned(),
                    config.autopilot.flavor == MavlinkFlavor::Px4,
                ),
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => (
                    "ArduPilot".to_owned(),
                    config.autopilot.flavor == MavlinkFlavor::Ardupilot,
                ),
                other => (format!("{other:?}"), false),
            };
            let status = format!("{:?}", h.system_status);
            let detail = format!(
                "{firmware} on {}: mode {:?}, {}, {}, heartbeat {} ms ago{}",
                config.autopilot.url,
                h.mode,
                if h.armed { "ARMED" } else { "disarmed" },
                status.trim_start_matches("MAV_STATE_").to_lowercase(),
                age_ms(now, h.received),
                t.battery_percent
                    .map(|b| format!(", battery {b:.0} %"))
                    .unwrap_or_default()
            );
            if matches {
                Ok(detail)
            } else {
                Err(format!(
                    "{detail}: the config says autopilot.flavor = {:?}",
                    crate::config::serde_name(&config.autopilot.flavor)
                ))
            }
        }
        None => Err(format!(
            "no HEARTBEAT on {} within {:.0} s",
            config.autopilot.url,
            options.wait.as_secs_f64()
        )),
    };
    drop(ap);
    vec![check("pose", pose), check("autopilot", autopilot)]
}

/// The rover: its pose (odometry or `/tf`), and Nav2's action server discovered.
fn rover(
    config: &Config,
    ctx: Option<&ros2_client::Context>,
    clock: &Arc<dyn Clock>,
    options: &CheckOptions,
) -> Vec<Check> {
    let Some(ctx) = ctx else {
        let why = "no ROS 2 participant".to_owned();
        return vec![
            check("pose", Err(why.clone())),
            check("autopilot", Err(why)),
        ];
    };
    let mut node = match ros2::node(ctx, "gta_onboard_check_rover") {
        Ok(n) => n,
        Err(e) => {
            let why = format!("the ROS 2 node: {e}");
            return vec![
                check("pose", Err(why.clone())),
                check("autopilot", Err(why)),
            ];
        }
    };
    let ap = &config.autopilot;
    let source = rover_pose_source(ap);
    let what = match &source {
        PoseSource::Odometry(topic) => format!("on {topic}"),
        PoseSource::Tf { .. } => format!(
            "on /tf ({} → {} → {})",
            ap.map_frame, ap.odom_frame, ap.base_frame
        ),
    };
    let pose = Ros2Pose::new(&mut node, &source, None)
        .map_err(|e| format!("the pose subscription: {e}"))
        .and_then(|mut sub| {
            let mut poses = PoseBuffer::poses(BufferParams::default());
            poll_for(options.wait, || {
                sub.poll(&mut poses, None);
                poses.latest().is_some()
            });
            let now = clock.now();
            let Some(p) = poses.latest() else {
                let s = sub.stats();
                return Err(format!(
                    "no pose {what} within {:.0} s ({} rejected, {} not localized)",
                    options.wait.as_secs_f64(),
                    s.rejected,
                    s.not_localized
                ));
            };
            let age = age_ms(now, p.stamp);
            let v = p.value.translation.vector;
            let detail = format!(
                "({:.2}, {:.2}) m in {} {what}, {age} ms old",
                v.x,
                v.y,
                ap.world_frame()
            );
            #[allow(clippy::cast_precision_loss)]
            if (age as f64) <= config.safety.pose_timeout_s * 1000.0 {
                Ok(detail)
            } else {
                Err(format!(
                    "{detail}, older than safety.pose_timeout_s = {} s (stamps on another \
                     clock? --sim-time for the simulator)",
                    config.safety.pose_timeout_s
                ))
            }
        });
    let status = format!("{}/_action/status", ap.action_name.trim_end_matches('/'));
    let found = poll_for(options.wait, || node.publisher_count(&status) > 0);
    let autopilot = if found {
        Ok(format!(
            "Nav2 {} ({:?} layout, {:?} services): the action server is discovered ({status})",
            ap.action_name, ap.distro, ap.service_mapping
        ))
    } else {
        Err(format!(
            "no NavigateToPose server for {} within {:.0} s (nobody publishes {status}; is Nav2 \
             up, on ROS_DOMAIN_ID {}?)",
            ap.action_name,
            options.wait.as_secs_f64(),
            config
                .ros2
                .domain_id
                .map_or_else(|| "from the environment".to_owned(), |d| d.to_string())
        ))
    };
    vec![check("pose", pose), check("autopilot", autopilot)]
}

/// The servo's PWM channel can be written (nothing is written).
fn servo_pwm(config: &Config) -> Option<Check> {
    let pwm = config.servo.pwm.as_ref().filter(|_| config.servo.enabled)?;
    let dir = pwm.channel_dir();
    let result = if dir.is_dir() {
        std::fs::OpenOptions::new()
            .write(true)
            .open(dir.join("duty_cycle"))
            .map(|_| format!("{} writable", dir.display()))
            .map_err(|e| format!("{}/duty_cycle: {e}", dir.display()))
    } else {
        let export = pwm.chip_dir().join("export");
        std::fs::OpenOptions::new()
            .write(true)
            .open(&export)
            .map(|_| {
                format!(
                    "{} not exported yet; {} writable",
                    dir.display(),
                    export.display()
                )
            })
            .map_err(|e| {
                format!(
                    "{} does not exist and {} cannot be written: {e} (is the PWM overlay on?)",
                    dir.display(),
                    export.display()
                )
            })
    };
    Some(check("servo", result))
}

/// A session with the server: reachable, the pinned certificate, the token accepted.
fn server(config: &Config, intrinsics: Option<&CameraIntrinsics>, options: &CheckOptions) -> Check {
    let intrinsics = intrinsics.copied().unwrap_or(CameraIntrinsics {
        width: 640,
        height: 480,
        fx: 385.0,
        fy: 385.0,
        cx: 320.0,
        cy: 240.0,
    });
    let result = UplinkConfig::from_server_config(&config.server, hello(config, &intrinsics))
        .map_err(|e| e.to_string())
        .and_then(|up| {
            let params = config.mapping.map_params().map_err(|e| e.to_string())?;
            let map = Arc::new(RwLock::new(VoxelMap::new(params)));
            let (handle, _commands) =
                uplink::start(up, map, Arc::new(crate::hal::SystemClock::new()))
                    .map_err(|e| e.to_string())?;
            let wait = options.wait.max(Duration::from_secs(5));
            poll_for(wait, || handle.stats().connected || handle.is_finished());
            let stats = handle.stats();
            let connected = stats.connected;
            let stopped = handle.stop();
            if connected {
                Ok(format!(
                    "{}: TLS with the pinned certificate, session accepted for {:?}",
                    config.server.address, config.robot.id
                ))
            } else {
                Err(match stopped {
                    Err(e) => format!("{}: {e}", config.server.address),
                    Ok(()) => format!(
                        "{}: no session within {:.0} s ({})",
                        config.server.address,
                        wait.as_secs_f64(),
                        stats.last_error.unwrap_or_else(|| "no answer".to_owned())
                    ),
                })
            }
        });
    check("server", result)
}
