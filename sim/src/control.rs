//! Pausing, stepping and pacing a running simulator from outside its loop.
//!
//! A closed-loop evaluation must keep the world still while the brain thinks, then let it go
//! on: [`ControlHandle`] (in process; `Clone + Send`) and the TCP control port of
//! `gta-sim serve --control 127.0.0.1:PORT` ([`serve_tcp`]) both send requests to the
//! [`Controller`] that the simulator's loop ([`run`]) consults between physics steps, so every
//! request takes effect on a step boundary.
//!
//! Requests:
//! - `pause`: stop advancing. While paused nothing the simulator emits advances: no physics
//!   step, no telemetry, no camera frame; the `MAVLink` link still answers commands (stamped
//!   with the frozen time), and `/clock` is republished at the frozen time every [`KEEPALIVE`]
//!   so that a follower of the simulation clock can tell a paused simulator from a gone one.
//! - `resume`: advance again at the set speed (the wall-clock pacing re-anchors, so there is no
//!   burst to catch up the paused time).
//! - `step N`: while paused, run exactly N physics steps back to back (with everything due at
//!   them: telemetry, `/clock`, camera), then reply with the new time; the simulator stays
//!   paused. Refused while running.
//! - `lockstep N SEQ [REQUESTS]`: while paused, first wait (answering the links, at most
//!   [`LOCKSTEP_INPUT_WAIT`] of wall time) until the robot's `MAVLink` message with sequence
//!   number SEQ has arrived (`-`: the robot has sent nothing yet) and, for a rover, until the
//!   simulator has taken in REQUESTS of the robot's ROS 2 requests (Nav2 goals, cancels, result
//!   requests, servo commands, counted from the start), then `step N`. The reply's `lockstep`
//!   record says what the steps sent: the sequence number of the last `MAVLink` message, the
//!   stamps of the last camera frame, odometry and servo state, and what Nav2 last sent about a
//!   goal (its feedback's stamp, whether its result). A
//!   robot that steps the simulator this way (`gta-onboard run --lockstep`, as PX4's SITL
//!   lockstep) knows every message it sent was applied before the steps, and can wait until it
//!   has taken in everything they produced before its next decision: the same episode runs the
//!   same, however loaded the machine.
//! - `status`: the simulation time, steps, whether paused, the speed and the vehicle's pose.
//! - `set_speed X`: real time × X from now on (X > 0; `inf` for as fast as possible); while
//!   paused it sets the speed `resume` will use.
//!
//! Every request is answered with the status after it took effect.
//!
//! # The TCP protocol
//! Line oriented on 127.0.0.1: one request per line, one JSON object per reply line, in order.
//! A request is the words above (`step 500`, `set_speed 2.5`) or the same as JSON
//! (`{"cmd":"step","n":500}`, `{"cmd":"set_speed","speed":2.5}`). A reply is the [`Status`] with
//! `"ok":true`, or `{"ok":false,"error":"…"}`:
//! ```text
//! > step 500
//! < {"ok":true,"sim_time_s":2.0,"sim_time_ns":2000000000,"steps":1000,"paused":true,"speed":1.0,"position":[0.0,0.0,0.06],"yaw_rad":0.0}
//! ```
//! `speed` is a number, or the string `"inf"` for as fast as possible.

use std::io::{self, BufRead as _, BufReader, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use crate::clock::{Pacer, Pacing};

/// A request to the simulator's loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    /// Stop advancing.
    Pause,
    /// Advance again at the set speed.
    Resume,
    /// While paused: this many physics steps, then reply.
    Step(u64),
    /// While paused: once the robot's `MAVLink` message numbered `after` has arrived and the
    /// simulator has taken in `requests` of the robot's ROS 2 requests (or after
    /// [`LOCKSTEP_INPUT_WAIT`]), `n` physics steps, then reply.
    Lockstep {
        /// Physics steps.
        n: u64,
        /// The sequence number of the robot's last message (`None`: it sent none yet).
        after: Option<u8>,
        /// How many requests the robot has sent over ROS 2 from the start (Nav2 goals, cancels,
        /// result requests, servo commands; `None`: none to wait for).
        requests: Option<u64>,
    },
    /// Only the status.
    Status,
    /// Real time × this (`f64::INFINITY`: as fast as possible).
    SetSpeed(f64),
}

/// A request's command and its arguments as text.
type Words = (String, Option<String>, Option<String>, Option<String>);

impl std::str::FromStr for Request {
    type Err = ControlError;

    /// `pause`, `resume`, `step N`, `status`, `set_speed X`, or the JSON form
    /// `{"cmd":"step","n":N}` / `{"cmd":"set_speed","speed":X}`.
    fn from_str(line: &str) -> Result<Self, Self::Err> {
        let line = line.trim();
        let bad = |why: &str| ControlError::BadRequest(format!("{line:?}: {why}"));
        let (cmd, arg, arg2, arg3): Words = if line.starts_with('{') {
            let v: serde_json::Value =
                serde_json::from_str(line).map_err(|e| bad(&e.to_string()))?;
            let cmd = v
                .get("cmd")
                .and_then(serde_json::Value::as_str)
                .ok_or_else(|| bad("no \"cmd\""))?
                .to_owned();
            let text =
                |a: &serde_json::Value| a.as_str().map_or_else(|| a.to_string(), str::to_owned);
            let arg = v.get("n").or_else(|| v.get("speed")).map(text);
            let arg2 = v.get("after").map(text);
            let arg3 = v.get("requests").map(text);
            (cmd, arg, arg2, arg3)
        } else {
            let mut words = line.split_whitespace();
            let cmd = words.next().ok_or_else(|| bad("empty"))?.to_owned();
            let arg = words.next().map(str::to_owned);
            let (arg2, arg3) = if cmd == "lockstep" {
                (
                    words.next().map(str::to_owned),
                    words.next().map(str::to_owned),
                )
            } else {
                (None, None)
            };
            if words.next().is_some() {
                return Err(bad("too many words"));
            }
            (cmd, arg, arg2, arg3)
        };
        if cmd == "lockstep" {
            let n = arg
                .as_deref()
                .ok_or_else(|| bad("lockstep takes a number of physics steps"))?
                .parse::<u64>()
                .map_err(|_| bad("lockstep takes a whole number of physics steps"))?;
            let after = match arg2.as_deref() {
                Some("-" | "null") => None,
                Some(seq) => Some(seq.parse::<u8>().map_err(|_| {
                    bad("the robot's last MAVLink sequence number is 0 to 255, or -")
                })?),
                None => {
                    return Err(bad(
                        "lockstep takes the robot's last MAVLink sequence number",
                    ));
                }
            };
            let requests = match arg3.as_deref() {
                None | Some("-" | "null") => None,
                Some(count) => Some(count.parse::<u64>().map_err(|_| {
                    bad("the robot's count of ROS 2 requests is a whole number, or -")
                })?),
            };
            return Ok(Self::Lockstep { n, after, requests });
        }
        let no_arg = |r: Self| match arg {
            None => Ok(r),
            Some(_) => Err(bad("takes no argument")),
        };
        match cmd.as_str() {
            "pause" => no_arg(Self::Pause),
            "resume" => no_arg(Self::Resume),
            "status" => no_arg(Self::Status),
            "step" => arg
                .as_deref()
                .map_or(Ok(1), str::parse)
                .map(Self::Step)
                .map_err(|_| bad("step takes a whole number of physics steps")),
            "set_speed" => {
                let speed: f64 = arg
                    .as_deref()
                    .ok_or_else(|| bad("set_speed takes a speed"))?
                    .parse()
                    .map_err(|_| bad("the speed is a number or inf"))?;
                if speed > 0.0 {
                    Ok(Self::SetSpeed(speed))
                } else {
                    Err(bad("the speed must be > 0 (use pause to stop)"))
                }
            }
            _ => Err(bad(
                "unknown request (pause, resume, step N, lockstep N SEQ [REQUESTS], status, \
                 set_speed X)",
            )),
        }
    }
}

/// Errors of a control request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ControlError {
    /// The request could not be parsed or is out of range.
    #[error("bad request {0}")]
    BadRequest(String),
    /// `step` while the simulator is running.
    #[error("step needs the simulator paused: send pause first")]
    NotPaused,
    /// The simulator's loop has ended.
    #[error("the simulator has stopped")]
    Stopped,
}

/// Where the simulator is, as every reply reports it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Status {
    /// Simulation time (s).
    pub sim_time_s: f64,
    /// Simulation time (ns), exact.
    pub sim_time_ns: i64,
    /// Physics steps taken since the start.
    pub steps: u64,
    /// Whether the simulator is paused.
    pub paused: bool,
    /// Real time × this when running (`f64::INFINITY`: as fast as possible; `"inf"` in JSON).
    #[serde(serialize_with = "speed_json")]
    pub speed: f64,
    /// The vehicle's world position (m, z up).
    pub position: [f64; 3],
    /// The vehicle's heading (rad, counter-clockwise from +x).
    pub yaw_rad: f64,
    /// The camera servo's angle (rad, counter-clockwise seen from above, 0 facing forward;
    /// absent without a servo).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub servo_rad: Option<f64>,
    /// What the links have carried, for a robot in lockstep (absent for a simulator without
    /// them).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lockstep: Option<LockstepInfo>,
}

/// What a simulator's links have carried so far: what a robot stepping it in lockstep waits to
/// have taken in before it decides again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct LockstepInfo {
    /// `MAVLink` messages (drone) or ROS 2 requests (rover) received from the robot, from the
    /// start.
    pub messages_received: u64,
    /// The sequence number of the robot's last `MAVLink` message received (none yet: absent).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_robot_sequence: Option<u8>,
    /// The sequence number of the last `MAVLink` message sent to the robot (none yet: absent).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_sequence: Option<u8>,
    /// The stamp of the last camera frame published (ns of simulation time; none yet: absent).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_frame_ns: Option<i64>,
    /// The stamp of the last odometry published (rover; ns).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_odom_ns: Option<i64>,
    /// The stamp of the last servo state published (rover; ns).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_servo_ns: Option<i64>,
    /// What the Nav2 action server last sent about a goal (rover).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nav: Option<NavSent>,
}

/// What the emulated Nav2 last sent the robot about one goal: its feedback and whether its
/// result, so that a robot in lockstep waits for them if it still follows that goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct NavSent {
    /// The goal: the first 64 bits of its UUID (big-endian), as a decimal number.
    pub goal: u64,
    /// The stamp of its last feedback (ns; none sent: absent).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feedback_ns: Option<i64>,
    /// Whether its result was sent.
    pub result: bool,
}

/// At most this long (wall time) a `lockstep` request waits for the robot's messages before it
/// steps anyway (a lost datagram must not stop the world for good).
pub const LOCKSTEP_INPUT_WAIT: Duration = Duration::from_millis(200);

#[expect(
    clippy::trivially_copy_pass_by_ref,
    reason = "serde's serialize_with passes the field by reference"
)]
fn speed_json<S: serde::Serializer>(speed: &f64, s: S) -> Result<S::Ok, S::Error> {
    if speed.is_finite() {
        s.serialize_f64(*speed)
    } else {
        s.serialize_str("inf")
    }
}

impl Status {
    /// The reply line of the TCP protocol (without the newline).
    pub fn to_json_line(&self) -> String {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(map) = v.as_object_mut() {
            map.insert("ok".into(), true.into());
        }
        v.to_string()
    }
}

type Reply = mpsc::Sender<Result<Status, ControlError>>;

/// Sends requests to a running simulator's [`Controller`]; cheap to clone, `Send`.
#[derive(Debug, Clone)]
pub struct ControlHandle {
    tx: mpsc::Sender<(Request, Reply)>,
}

impl ControlHandle {
    /// Sends a request and waits for its reply (for `step N`, until the N steps are done).
    pub fn request(&self, request: Request) -> Result<Status, ControlError> {
        let (reply_tx, reply_rx) = mpsc::channel();
        self.tx
            .send((request, reply_tx))
            .map_err(|_| ControlError::Stopped)?;
        reply_rx.recv().map_err(|_| ControlError::Stopped)?
    }

    /// Stops advancing; returns the frozen status.
    pub fn pause(&self) -> Result<Status, ControlError> {
        self.request(Request::Pause)
    }

    /// Advances again at the set speed.
    pub fn resume(&self) -> Result<Status, ControlError> {
        self.request(Request::Resume)
    }

    /// While paused: exactly `n` physics steps, then the status after them.
    pub fn step(&self, n: u64) -> Result<Status, ControlError> {
        self.request(Request::Step(n))
    }

    /// The status.
    pub fn status(&self) -> Result<Status, ControlError> {
        self.request(Request::Status)
    }

    /// Real time × `speed` (> 0; `f64::INFINITY`: as fast as possible).
    pub fn set_speed(&self, speed: f64) -> Result<Status, ControlError> {
        if speed > 0.0 {
            self.request(Request::SetSpeed(speed))
        } else {
            Err(ControlError::BadRequest(format!(
                "speed {speed}: must be > 0"
            )))
        }
    }
}

/// What a simulator's loop steps: one physics step with everything due at it, and what it does
/// while paused.
pub trait Steppable {
    /// The error of a step.
    type Error;
    /// One physics step with everything due at it.
    fn step(&mut self) -> Result<(), Self::Error>;
    /// While paused: answer the links without advancing time.
    fn idle(&mut self) -> Result<(), Self::Error>;
    /// While paused, every [`KEEPALIVE`] of wall time: tell followers of the simulation clock
    /// that the simulator is alive (republish `/clock` at the frozen time), so that a robot
    /// runtime on simulation time can tell "paused" from "gone".
    fn keepalive(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
    /// The simulation time (ns).
    fn now_ns(&self) -> i64;
    /// Physics steps taken.
    fn steps(&self) -> u64;
    /// The vehicle's world position and heading.
    fn pose(&self) -> ([f64; 3], f64);
    /// The camera servo's angle (`None`: no servo).
    fn servo_rad(&self) -> Option<f64> {
        None
    }
    /// What the links have carried (`None`: nothing a robot could step in lockstep with).
    fn lockstep_info(&self) -> Option<LockstepInfo> {
        None
    }
}

/// A `lockstep` request waiting for the robot's messages.
#[derive(Debug)]
struct Awaiting {
    n: u64,
    after: Option<u8>,
    requests: Option<u64>,
    until: std::time::Instant,
    reply: Reply,
}

/// The loop's side of the control: pause state, speed, the wall-clock pacer and the requests
/// waiting.
#[derive(Debug)]
pub struct Controller {
    rx: mpsc::Receiver<(Request, Reply)>,
    paused: bool,
    speed: f64,
    pacer: Pacer,
    /// Steps left of a `step N` and whom to answer.
    stepping: Option<(u64, Reply)>,
    /// A `lockstep N SEQ REQUESTS` waiting for the robot's messages: N, SEQ, REQUESTS, until
    /// when, whom to answer.
    awaiting: Option<Awaiting>,
}

impl Controller {
    /// A controller starting with `pacing` ([`Pacing::Paused`]: paused, resuming at 1×), and
    /// the handle that sends it requests.
    pub fn new(pacing: Pacing) -> (Self, ControlHandle) {
        let (tx, rx) = mpsc::channel();
        let (paused, speed) = match pacing {
            Pacing::RealTime { speed } => (false, speed),
            Pacing::AsFastAsPossible => (false, f64::INFINITY),
            Pacing::Paused => (true, 1.0),
        };
        (
            Self {
                rx,
                paused,
                speed,
                pacer: Pacer::new(Pacing::from_speed(speed)),
                stepping: None,
                awaiting: None,
            },
            ControlHandle { tx },
        )
    }

    /// Whether paused.
    pub fn paused(&self) -> bool {
        self.paused
    }

    /// The status of `sim` now.
    pub fn status<S: Steppable>(&self, sim: &S) -> Status {
        let now_ns = sim.now_ns();
        let (position, yaw_rad) = sim.pose();
        Status {
            sim_time_s: now_ns as f64 * 1e-9,
            sim_time_ns: now_ns,
            steps: sim.steps(),
            paused: self.paused,
            speed: self.speed,
            position,
            yaw_rad,
            servo_rad: sim.servo_rad(),
            lockstep: sim.lockstep_info(),
        }
    }

    fn handle<S: Steppable>(&mut self, sim: &S, request: Request, reply: Reply) {
        let answer = match request {
            Request::Pause => {
                self.paused = true;
                Ok(())
            }
            Request::Resume => {
                if self.paused {
                    self.paused = false;
                    self.pacer = Pacer::new(Pacing::from_speed(self.speed));
                }
                Ok(())
            }
            Request::Status => Ok(()),
            Request::SetSpeed(speed) if speed > 0.0 => {
                self.speed = speed;
                self.pacer = Pacer::new(Pacing::from_speed(speed));
                Ok(())
            }
            Request::SetSpeed(speed) => Err(ControlError::BadRequest(format!(
                "speed {speed}: must be > 0"
            ))),
            Request::Step(_) | Request::Lockstep { .. } if !self.paused => {
                Err(ControlError::NotPaused)
            }
            Request::Step(_) | Request::Lockstep { .. }
                if self.stepping.is_some() || self.awaiting.is_some() =>
            {
                Err(ControlError::BadRequest(
                    "a step request is still running".into(),
                ))
            }
            Request::Lockstep { n, after, requests } => {
                self.awaiting = Some(Awaiting {
                    n,
                    after,
                    requests,
                    until: crate::clock::wall_now() + LOCKSTEP_INPUT_WAIT,
                    reply,
                });
                return;
            }
            Request::Step(n) => {
                if n > 0 {
                    self.stepping = Some((n, reply));
                    return;
                }
                Ok(())
            }
        };
        let _ = reply.send(answer.map(|()| self.status(sim)));
    }

    /// Handles every request waiting.
    fn poll<S: Steppable>(&mut self, sim: &S) {
        while let Ok((request, reply)) = self.rx.try_recv() {
            self.handle(sim, request, reply);
        }
    }
}

/// Runs `sim` until `stop` is set or simulation time reaches `until_ns`, as `controller` says:
/// paced at its speed, paused (links answered every millisecond, time still), or stepped.
pub fn run<S: Steppable>(
    sim: &mut S,
    controller: &mut Controller,
    stop: &AtomicBool,
    until_ns: Option<i64>,
) -> Result<(), S::Error> {
    let mut last_keepalive = crate::clock::wall_now();
    while !stop.load(Ordering::Relaxed) {
        controller.poll(sim);
        if until_ns.is_some_and(|u| sim.now_ns() >= u) {
            break;
        }
        if let Some(a) = controller.awaiting.take() {
            sim.idle()?;
            let info = sim.lockstep_info().unwrap_or_default();
            let last = info.last_robot_sequence;
            let waiting_seq = a.after.is_some() && last != a.after;
            let waiting_requests = a.requests.is_some_and(|r| info.messages_received < r);
            if (waiting_seq || waiting_requests) && crate::clock::wall_now() < a.until {
                controller.awaiting = Some(a);
                std::thread::sleep(Duration::from_micros(100));
                continue;
            }
            if let (true, Some(seq)) = (waiting_seq, a.after) {
                eprintln!(
                    "gta-sim: lockstep: the robot's MAVLink message {seq} did not arrive \
                     within {} ms (the last was {last:?}); stepping anyway",
                    LOCKSTEP_INPUT_WAIT.as_millis()
                );
            }
            if let (true, Some(r)) = (waiting_requests, a.requests) {
                eprintln!(
                    "gta-sim: lockstep: {} of the robot's {r} ROS 2 requests arrived within {} \
                     ms; stepping anyway",
                    info.messages_received,
                    LOCKSTEP_INPUT_WAIT.as_millis()
                );
            }
            if a.n == 0 {
                let _ = a.reply.send(Ok(controller.status(sim)));
            } else {
                controller.stepping = Some((a.n, a.reply));
            }
            continue;
        }
        if let Some((left, reply)) = controller.stepping.take() {
            sim.step()?;
            if left <= 1 {
                let _ = reply.send(Ok(controller.status(sim)));
            } else {
                controller.stepping = Some((left - 1, reply));
            }
            continue;
        }
        if controller.paused {
            sim.idle()?;
            if last_keepalive.elapsed() >= KEEPALIVE {
                sim.keepalive()?;
                last_keepalive = crate::clock::wall_now();
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        sim.step()?;
        controller.pacer.pace(sim.now_ns());
    }
    Ok(())
}

/// How often a paused simulator republishes its frozen clock ([`Steppable::keepalive`]).
pub const KEEPALIVE: Duration = Duration::from_millis(500);

/// How often the TCP threads look at their stop flag.
const POLL: Duration = Duration::from_millis(50);

/// A client of the TCP control port (`gta-sim serve --control tcp:127.0.0.1:PORT`): one request
/// line out, one reply line back (the module docs' protocol), for scripts and tests that pause,
/// step or read the truth of a running simulator.
#[derive(Debug)]
pub struct TcpClient {
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

impl TcpClient {
    /// Connects to the control port at `addr`; a reply may take `timeout` (a long `step N`).
    pub fn connect(addr: SocketAddr, timeout: Duration) -> io::Result<Self> {
        let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
        let _ = stream.set_nodelay(true);
        stream.set_read_timeout(Some(timeout))?;
        Ok(Self {
            writer: stream.try_clone()?,
            reader: BufReader::new(stream),
        })
    }

    /// Sends `request` (`step 500`, `status`, …) and returns the reply as it came, a refusal
    /// (`"ok":false`) included.
    pub fn ask(&mut self, request: &str) -> io::Result<serde_json::Value> {
        self.writer.write_all(request.trim().as_bytes())?;
        self.writer.write_all(b"\n")?;
        self.writer.flush()?;
        let mut line = String::new();
        if self.reader.read_line(&mut line)? == 0 {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the simulator closed its control port",
            ));
        }
        serde_json::from_str(&line).map_err(|e| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                format!("a reply that is not JSON ({e}): {line:?}"),
            )
        })
    }

    /// [`TcpClient::ask`], with a refusal as an error naming the request and the reason.
    pub fn ok(&mut self, request: &str) -> io::Result<serde_json::Value> {
        let v = self.ask(request)?;
        if v["ok"] == true {
            Ok(v)
        } else {
            Err(io::Error::other(format!(
                "{request}: refused: {}",
                v["error"].as_str().unwrap_or("no reason given")
            )))
        }
    }
}

/// Serves the line protocol (module docs) on `listener` (loopback), one thread per connection,
/// until `stop` is set; each request goes to `handle`.
pub fn serve_tcp(
    listener: TcpListener,
    handle: ControlHandle,
    stop: Arc<AtomicBool>,
) -> io::Result<std::thread::JoinHandle<()>> {
    listener.set_nonblocking(true)?;
    std::thread::Builder::new()
        .name("gta-sim-control".into())
        .spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, peer)) => {
                        let handle = handle.clone();
                        let stop = Arc::clone(&stop);
                        let spawned = std::thread::Builder::new()
                            .name("gta-sim-control-conn".into())
                            .spawn(move || {
                                if let Err(e) = connection(stream, &handle, &stop) {
                                    eprintln!("gta-sim control: {peer}: {e}");
                                }
                            });
                        if let Err(e) = spawned {
                            eprintln!("gta-sim control: {peer}: no thread: {e}");
                        }
                    }
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(POLL),
                    Err(e) => {
                        eprintln!("gta-sim control: accept: {e}");
                        std::thread::sleep(POLL);
                    }
                }
            }
        })
}

/// Binds the control port; only loopback addresses are accepted.
pub fn bind(addr: SocketAddr) -> io::Result<TcpListener> {
    if !addr.ip().is_loopback() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("control port {addr}: the simulator only listens on loopback (127.0.0.1)"),
        ));
    }
    TcpListener::bind(addr)
}

fn connection(stream: TcpStream, handle: &ControlHandle, stop: &AtomicBool) -> io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(POLL))?;
    let _ = stream.set_nodelay(true);
    let mut writer = stream.try_clone()?;
    let mut reader = BufReader::new(stream);
    let mut line = String::new();
    while !stop.load(Ordering::Relaxed) {
        match reader.read_line(&mut line) {
            Ok(0) => return Ok(()),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => return Err(e),
        }
        if line.trim().is_empty() {
            line.clear();
            continue;
        }
        let reply = line
            .parse::<Request>()
            .and_then(|r| handle.request(r))
            .map_or_else(
                |e| serde_json::json!({"ok": false, "error": e.to_string()}).to_string(),
                |s| s.to_json_line(),
            );
        line.clear();
        writer.write_all(reply.as_bytes())?;
        writer.write_all(b"\n")?;
        writer.flush()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_as_words_and_as_json() {
        assert_eq!("pause".parse::<Request>(), Ok(Request::Pause));
        assert_eq!(" resume \n".parse::<Request>(), Ok(Request::Resume));
        assert_eq!("step 500".parse::<Request>(), Ok(Request::Step(500)));
        assert_eq!("step".parse::<Request>(), Ok(Request::Step(1)));
        assert_eq!("status".parse::<Request>(), Ok(Request::Status));
        assert_eq!(
            "set_speed 2.5".parse::<Request>(),
            Ok(Request::SetSpeed(2.5))
        );
        assert_eq!(
            "set_speed inf".parse::<Request>(),
            Ok(Request::SetSpeed(f64::INFINITY))
        );
        assert_eq!(
            r#"{"cmd":"step","n":7}"#.parse::<Request>(),
            Ok(Request::Step(7))
        );
        assert_eq!(
            "lockstep 13 200".parse::<Request>(),
            Ok(Request::Lockstep {
                n: 13,
                after: Some(200),
                requests: None,
            })
        );
        assert_eq!(
            "lockstep 13 -".parse::<Request>(),
            Ok(Request::Lockstep {
                n: 13,
                after: None,
                requests: None,
            })
        );
        assert_eq!(
            "lockstep 13 - 42".parse::<Request>(),
            Ok(Request::Lockstep {
                n: 13,
                after: None,
                requests: Some(42),
            })
        );
        assert_eq!(
            r#"{"cmd":"lockstep","n":13,"after":7}"#.parse::<Request>(),
            Ok(Request::Lockstep {
                n: 13,
                after: Some(7),
                requests: None,
            })
        );
        assert_eq!(
            r#"{"cmd":"lockstep","n":13,"after":null,"requests":5}"#.parse::<Request>(),
            Ok(Request::Lockstep {
                n: 13,
                after: None,
                requests: Some(5),
            })
        );
        assert_eq!(
            r#"{"cmd":"set_speed","speed":"inf"}"#.parse::<Request>(),
            Ok(Request::SetSpeed(f64::INFINITY))
        );
        for bad in [
            "",
            "jump",
            "step -3",
            "step 1.5",
            "set_speed 0",
            "set_speed",
            "pause now",
            "{\"n\":1}",
            "lockstep 13",
            "lockstep 13 -1",
            "lockstep 13 256",
            "lockstep 1 2 3 4",
            "lockstep 1 - -3",
        ] {
            assert!(
                matches!(bad.parse::<Request>(), Err(ControlError::BadRequest(_))),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn the_status_line_is_json_with_ok_and_inf_speed() {
        let s = Status {
            sim_time_s: 1.0,
            sim_time_ns: 1_000_000_000,
            steps: 500,
            paused: true,
            speed: f64::INFINITY,
            position: [1.0, 2.0, 3.0],
            yaw_rad: 0.5,
            servo_rad: None,
            lockstep: Some(LockstepInfo {
                messages_received: 9,
                last_robot_sequence: Some(3),
                last_sequence: Some(255),
                last_frame_ns: None,
                ..LockstepInfo::default()
            }),
        };
        let v: serde_json::Value = serde_json::from_str(&s.to_json_line()).unwrap();
        assert_eq!(v["ok"], true);
        assert_eq!(v["speed"], "inf");
        assert_eq!(v["steps"], 500);
        assert_eq!(v["paused"], true);
        assert_eq!(v["lockstep"]["messages_received"], 9);
        assert_eq!(v["lockstep"]["last_sequence"], 255);
        assert!(v["lockstep"].get("last_frame_ns").is_none());
        assert!(v.get("servo_rad").is_none(), "no servo: no key");
    }
}
