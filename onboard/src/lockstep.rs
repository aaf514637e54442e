//! Lockstep with the simulator (`gta-onboard run --sim-time --lockstep 127.0.0.1:PORT`): the
//! robot, not the wall clock, decides when simulated time moves, as PX4's SITL lockstep does.
//!
//! On hardware the world runs on while the robot thinks; a robot in a simulator on a loaded
//! machine would then see a world that ran further between two of its decisions than it would
//! on another machine, and the same episode would not fly the same twice. In lockstep the
//! simulator stands paused and moves only when the robot asks, over the simulator's control
//! port (`gta-sim serve --control`, [`lockstep N INPUTS`](#protocol)):
//!
//! 1. the robot sends what its tick decided (setpoints, commands) and asks for the next
//!    tick of simulated time, naming the sequence number of the last `MAVLink` message it sent;
//! 2. the simulator waits until that message has arrived, runs the physics steps and answers
//!    with the new time, the sequence number of the last `MAVLink` message it sent and the
//!    stamp of its last camera frame;
//! 3. the robot waits until it has taken those in (the flight controller's messages read, the
//!    frame integrated into its map) and only then runs its next tick at the new time.
//!
//! The robot's [`Clock`] is the time of the last answer. Between ticks nothing moves, so a
//! robot with nothing to do (an action finished, the server thinking) simply stops asking and
//! the world waits with it; so it does while the server holds the robot. A robot whose safety
//! supervisor holds its action (a lost server link, a stale sensor) is not done with it and
//! goes on ticking, so its safety timers on simulated time (the link-loss landing among them)
//! run on as they would on hardware, only as fast as the robot ticks: a link lost for some
//! seconds of wall time can be more seconds of simulated time.
//!
//! # Protocol
//! One line per request on the TCP control port, one JSON line per reply (`gta-sim`'s
//! `control` module): `lockstep 13 42` → `{"ok":true,"sim_time_ns":…,"lockstep":
//! {"messages_received":4200,"last_robot_sequence":42,"last_sequence":17,"last_frame_ns":…},…}`; `resume` lets the
//! simulator run free again (a robot shutting down does, so that its landing is not waited on
//! forever).

use std::io::{BufRead as _, BufReader, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use gta_proto::clock::Clock;
use gta_proto::wire::Timestamp;
use thiserror::Error;

/// How long a reply may take (wall time): a few hundred physics steps with rendering.
const REPLY_TIMEOUT: Duration = Duration::from_secs(30);

/// Errors of the lockstep link.
#[derive(Debug, Error)]
pub enum LockstepError {
    /// Only a simulator on this machine can be stepped.
    #[error("lockstep with {0}: the simulator's control port must be on loopback (127.0.0.1)")]
    NotLoopback(SocketAddr),
    /// The connection failed or broke.
    #[error("lockstep with the simulator at {addr}: {source}")]
    Io {
        /// The control port.
        addr: SocketAddr,
        /// What failed.
        source: std::io::Error,
    },
    /// The simulator refused the request or answered nonsense.
    #[error("lockstep with the simulator at {addr}: {message}")]
    Refused {
        /// The control port.
        addr: SocketAddr,
        /// Its answer.
        message: String,
    },
}

/// What the simulator's links had carried at the end of a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
pub struct Carried {
    /// `MAVLink` messages (drone) or ROS 2 requests (rover) it had received from us.
    pub messages_received: u64,
    /// The sequence number of the last `MAVLink` message it sent us.
    #[serde(default)]
    pub last_sequence: Option<u8>,
    /// The stamp of its last camera frame (ns).
    #[serde(default)]
    pub last_frame_ns: Option<i64>,
    /// The stamp of its last odometry (rover; ns).
    #[serde(default)]
    pub last_odom_ns: Option<i64>,
    /// The stamp of its last servo state (rover; ns).
    #[serde(default)]
    pub last_servo_ns: Option<i64>,
    /// What its Nav2 last sent about a goal (rover).
    #[serde(default)]
    pub nav: Option<NavSent>,
}

/// What the simulator's Nav2 last sent about one goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
pub struct NavSent {
    /// The goal: the first 64 bits of its UUID (big-endian).
    pub goal: u64,
    /// The stamp of its last feedback (ns).
    #[serde(default)]
    pub feedback_ns: Option<i64>,
    /// Whether its result was sent.
    #[serde(default)]
    pub result: bool,
}

#[derive(Debug, serde::Deserialize)]
struct Reply {
    ok: bool,
    #[serde(default)]
    error: Option<String>,
    #[serde(default)]
    sim_time_ns: i64,
    #[serde(default)]
    paused: bool,
    #[serde(default)]
    lockstep: Option<Carried>,
}

#[derive(Debug)]
struct Link {
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

/// The lockstep link to the simulator, and the robot's clock.
#[derive(Debug)]
pub struct Lockstep {
    addr: SocketAddr,
    link: Mutex<Link>,
    now_ns: AtomicI64,
    physics_steps: u64,
    /// What the links had carried after the step [`Self::connect`] took (before the robot
    /// listened: what it carried is lost).
    first: Carried,
}

impl Lockstep {
    /// Connects to the control port at `addr`, pauses the simulator (it should already be:
    /// `gta-sim serve --speed 0`), takes one physics step to learn its length, and makes each
    /// tick the fewest physics steps that last at least `period`.
    pub fn connect(addr: SocketAddr, period: Duration) -> Result<Self, LockstepError> {
        if !addr.ip().is_loopback() {
            return Err(LockstepError::NotLoopback(addr));
        }
        let io = |source| LockstepError::Io { addr, source };
        let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(io)?;
        let _ = stream.set_nodelay(true);
        stream.set_read_timeout(Some(REPLY_TIMEOUT)).map_err(io)?;
        let reader = BufReader::new(stream.try_clone().map_err(io)?);
        let mut me = Self {
            addr,
            link: Mutex::new(Link {
                writer: stream,
                reader,
            }),
            now_ns: AtomicI64::new(0),
            physics_steps: 1,
            first: Carried::default(),
        };
        let before = me.request("pause")?.sim_time_ns;
        let first = me.request("lockstep 1 -")?;
        let after = first.sim_time_ns;
        me.first = first.lockstep.unwrap_or_default();
        let step_ns = after - before;
        if step_ns <= 0 {
            return Err(LockstepError::Refused {
                addr,
                message: format!("a physics step did not advance its time ({before} → {after} ns)"),
            });
        }
        let period_ns = i64::try_from(period.as_nanos()).unwrap_or(i64::MAX);
        me.physics_steps = u64::try_from((period_ns + step_ns - 1) / step_ns)
            .unwrap_or(1)
            .max(1);
        me.now_ns.store(after, Ordering::SeqCst);
        Ok(me)
    }

    /// What the links had carried after the step of [`Self::connect`], before the robot was
    /// listening (a tick waits only for what is newer).
    pub fn first_carried(&self) -> Carried {
        self.first
    }

    /// The simulation time of the last tick.
    pub fn now(&self) -> Timestamp {
        Timestamp {
            ns: self.now_ns.load(Ordering::SeqCst),
        }
    }

    /// Physics steps per tick.
    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }

    fn request(&self, line: &str) -> Result<Reply, LockstepError> {
        let addr = self.addr;
        let io = |source| LockstepError::Io { addr, source };
        let mut link = self.link.lock().unwrap_or_else(PoisonError::into_inner);
        link.writer.write_all(line.as_bytes()).map_err(io)?;
        link.writer.write_all(b"\n").map_err(io)?;
        link.writer.flush().map_err(io)?;
        let mut answer = String::new();
        let n = link.reader.read_line(&mut answer).map_err(io)?;
        if n == 0 {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "the simulator closed its control port",
            )));
        }
        let reply: Reply =
            serde_json::from_str(answer.trim()).map_err(|e| LockstepError::Refused {
                addr,
                message: format!("an answer that is not a status ({e}): {answer:?}"),
            })?;
        if !reply.ok {
            return Err(LockstepError::Refused {
                addr,
                message: reply.error.unwrap_or_else(|| "refused".into()),
            });
        }
        Ok(reply)
    }

    /// One tick: once the simulator has received our `MAVLink` message numbered `last_sent`
    /// (`None`: we sent none yet) and taken in `requests` of our ROS 2 requests (counted from
    /// the start; `None`: we send none), [`Self::physics_steps`] physics steps. Returns what its
    /// links had carried by then; the clock reads the new time.
    pub fn tick(
        &self,
        last_sent: Option<u8>,
        requests: Option<u64>,
    ) -> Result<Carried, LockstepError> {
        let after = last_sent.map_or_else(|| "-".to_owned(), |s| s.to_string());
        let line = match requests {
            Some(r) => format!("lockstep {} {after} {r}", self.physics_steps),
            None => format!("lockstep {} {after}", self.physics_steps),
        };
        let reply = self.request(&line)?;
        if !reply.paused {
            return Err(LockstepError::Refused {
                addr: self.addr,
                message: "the simulator runs free (someone resumed it): lockstep is off".into(),
            });
        }
        let carried = reply.lockstep.ok_or_else(|| LockstepError::Refused {
            addr: self.addr,
            message: "its status has no lockstep record (a simulator without links?)".into(),
        })?;
        self.now_ns.fetch_max(reply.sim_time_ns, Ordering::SeqCst);
        Ok(carried)
    }

    /// Lets the simulator run free again at its set speed (at shutdown: a landing then goes on
    /// without ticks).
    pub fn release(&self) -> Result<(), LockstepError> {
        self.request("resume").map(|_| ())
    }
}

/// The robot's clock in lockstep: the simulation time of the last tick.
#[derive(Debug, Clone)]
pub struct LockstepClock(pub Arc<Lockstep>);

impl Clock for LockstepClock {
    fn now(&self) -> Timestamp {
        self.0.now()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// A stand-in control port answering scripted lines, recording what it was asked.
    fn scripted(answers: Vec<&'static str>) -> (SocketAddr, std::thread::JoinHandle<Vec<String>>) {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let t = std::thread::spawn(move || {
            let (stream, _) = listener.accept().unwrap();
            let mut writer = stream.try_clone().unwrap();
            let mut reader = BufReader::new(stream);
            let mut asked = Vec::new();
            for a in answers {
                let mut line = String::new();
                if reader.read_line(&mut line).unwrap() == 0 {
                    break;
                }
                asked.push(line.trim().to_owned());
                writer.write_all(a.as_bytes()).unwrap();
                writer.write_all(b"\n").unwrap();
            }
            asked
        });
        (addr, t)
    }

    #[test]
    fn a_tick_asks_for_the_steps_after_our_messages_and_moves_the_clock() {
        let (addr, asked) = scripted(vec![
            r#"{"ok":true,"sim_time_ns":0,"paused":true,"lockstep":{"messages_received":0}}"#,
            r#"{"ok":true,"sim_time_ns":2000000,"paused":true,"lockstep":{"messages_received":0}}"#,
            r#"{"ok":true,"sim_time_ns":28000000,"paused":true,"lockstep":{"messages_received":5,"last_sequence":9,"last_frame_ns":26000000}}"#,
            r#"{"ok":true,"sim_time_ns":54000000,"paused":true,"lockstep":{"messages_received":3,"last_odom_ns":40000000,"nav":{"goal":77,"feedback_ns":50000000,"result":false}}}"#,
            r#"{"ok":true,"sim_time_ns":54000000,"paused":false}"#,
        ]);
        let ls = Arc::new(Lockstep::connect(addr, Duration::from_millis(25)).unwrap());
        let clock = LockstepClock(ls.clone());
        assert_eq!(clock.now().ns, 2_000_000);
        assert_eq!(ls.physics_steps(), 13, "25 ms in steps of 2 ms");
        let carried = ls.tick(Some(5), None).unwrap();
        assert_eq!(
            carried,
            Carried {
                messages_received: 5,
                last_sequence: Some(9),
                last_frame_ns: Some(26_000_000),
                ..Carried::default()
            }
        );
        assert_eq!(clock.now().ns, 28_000_000);
        // A rover's tick names its ROS 2 requests; the answer, what Nav2 sent.
        let carried = ls.tick(None, Some(3)).unwrap();
        assert_eq!(carried.last_odom_ns, Some(40_000_000));
        assert_eq!(
            carried.nav,
            Some(NavSent {
                goal: 77,
                feedback_ns: Some(50_000_000),
                result: false
            })
        );
        ls.release().unwrap();
        assert_eq!(
            asked.join().unwrap(),
            [
                "pause",
                "lockstep 1 -",
                "lockstep 13 5",
                "lockstep 13 - 3",
                "resume"
            ]
        );
    }

    #[test]
    fn a_refusal_or_a_free_running_simulator_is_an_error_that_names_it() {
        let (addr, _asked) = scripted(vec![
            r#"{"ok":true,"sim_time_ns":0,"paused":true}"#,
            r#"{"ok":true,"sim_time_ns":1000000,"paused":true,"lockstep":{"messages_received":0}}"#,
            r#"{"ok":false,"error":"step needs the simulator paused: send pause first"}"#,
            r#"{"ok":true,"sim_time_ns":0,"paused":false,"lockstep":{"messages_received":0}}"#,
        ]);
        let ls = Lockstep::connect(addr, Duration::from_millis(1)).unwrap();
        assert_eq!(ls.physics_steps(), 1);
        let e = ls.tick(None, None).unwrap_err().to_string();
        assert!(e.contains("send pause first"), "{e}");
        let e = ls.tick(None, None).unwrap_err().to_string();
        assert!(e.contains("runs free"), "{e}");
        let e = Lockstep::connect("10.0.0.1:9".parse().unwrap(), Duration::from_millis(1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("loopback"), "{e}");
    }
}
