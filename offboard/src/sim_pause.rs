//! Holding a simulated world still while the brain thinks (evaluation only).
//!
//! On hardware the robot holds in real time while the server renders, prompts and waits for the
//! model. In a closed-loop evaluation that would let a slow model (or a loaded machine) change
//! the outcome, so an episode may name the simulator's control port (`gta-sim serve --control
//! tcp:127.0.0.1:PORT`, its line protocol is in `gta_sim::control`): the episode sends `pause`
//! before it starts thinking and `resume` once it has decided, and the world's clock (physics,
//! `/clock`, camera, telemetry) stands still in between.
//!
//! Only loopback addresses are accepted: the operator API must not become a way to make the
//! server connect anywhere. The protocol is one request line, one JSON reply line
//! (`{"ok":true,…}` or `{"ok":false,"error":"…"}`). A broken connection is opened again once per
//! request.

use std::io::{self, BufRead as _, BufReader, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use thiserror::Error;

/// How long a connect or a reply may take; the simulator answers on its next step boundary.
const TIMEOUT: Duration = Duration::from_secs(2);

/// Why the simulator could not be paused or resumed.
#[derive(Debug, Error)]
pub enum PauseError {
    /// Not a loopback address.
    #[error("the simulator control address {0} is not a loopback address (only 127.0.0.1/::1)")]
    NotLoopback(SocketAddr),
    /// Connecting, writing or reading failed.
    #[error("the simulator control port {addr}: {source}")]
    Io {
        /// The control port.
        addr: SocketAddr,
        /// What failed.
        source: io::Error,
    },
    /// The simulator answered with an error or with something that is not its protocol.
    #[error("the simulator control port {addr} answered {reply:?} to {request:?}")]
    Refused {
        /// The control port.
        addr: SocketAddr,
        /// The request line.
        request: String,
        /// Its reply line.
        reply: String,
    },
}

/// A connection to one simulator's control port.
#[derive(Debug)]
pub struct SimPause {
    addr: SocketAddr,
    conn: Mutex<Option<BufReader<TcpStream>>>,
}

impl SimPause {
    /// Connects to `addr` (loopback only) and checks that it answers `status`.
    pub fn connect(addr: SocketAddr) -> Result<Self, PauseError> {
        if !addr.ip().is_loopback() {
            return Err(PauseError::NotLoopback(addr));
        }
        let p = Self {
            addr,
            conn: Mutex::new(None),
        };
        p.request("status")?;
        Ok(p)
    }

    /// The control port.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops the world's clock; returns the simulation time it stopped at, seconds.
    pub fn pause(&self) -> Result<f64, PauseError> {
        self.request("pause").map(|s| s.sim_time_s)
    }

    /// Lets the world's clock go on; returns the simulation time, seconds.
    pub fn resume(&self) -> Result<f64, PauseError> {
        self.request("resume").map(|s| s.sim_time_s)
    }

    /// Holds the world still until the guard is dropped (which resumes it).
    pub fn hold(self: &Arc<Self>) -> Result<Paused, PauseError> {
        self.pause()?;
        Ok(Paused {
            pause: Some(Arc::clone(self)),
        })
    }

    fn request(&self, line: &str) -> Result<Reply, PauseError> {
        let mut conn = self.conn.lock().unwrap_or_else(PoisonError::into_inner);
        // A connection the simulator closed since the last request gets one fresh try.
        let mut tried_fresh = conn.is_none();
        loop {
            if conn.is_none() {
                *conn = Some(self.open()?);
            }
            let stream = conn.as_mut().expect("connected above");
            match exchange(stream, line) {
                Ok(reply) => return self.parse(line, &reply),
                Err(_) if !tried_fresh => {
                    *conn = None;
                    tried_fresh = true;
                }
                Err(source) => {
                    *conn = None;
                    return Err(PauseError::Io {
                        addr: self.addr,
                        source,
                    });
                }
            }
        }
    }

    fn open(&self) -> Result<BufReader<TcpStream>, PauseError> {
        let io = |source| PauseError::Io {
            addr: self.addr,
            source,
        };
        let s = TcpStream::connect_timeout(&self.addr, TIMEOUT).map_err(io)?;
        s.set_read_timeout(Some(TIMEOUT)).map_err(io)?;
        s.set_write_timeout(Some(TIMEOUT)).map_err(io)?;
        s.set_nodelay(true).map_err(io)?;
        Ok(BufReader::new(s))
    }

    fn parse(&self, request: &str, reply: &str) -> Result<Reply, PauseError> {
        let refused = || PauseError::Refused {
            addr: self.addr,
            request: request.to_owned(),
            reply: reply.trim().to_owned(),
        };
        let v: serde_json::Value = serde_json::from_str(reply).map_err(|_| refused())?;
        if v.get("ok").and_then(serde_json::Value::as_bool) != Some(true) {
            return Err(refused());
        }
        let sim_time_s = v
            .get("sim_time_s")
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(refused)?;
        Ok(Reply { sim_time_s })
    }
}

/// The world held still by [`SimPause::hold`]; dropping it resumes the world.
#[derive(Debug)]
pub struct Paused {
    pause: Option<Arc<SimPause>>,
}

impl Paused {
    /// Resumes now, with the error if the simulator did not.
    pub fn resume(mut self) -> Result<f64, PauseError> {
        match self.pause.take() {
            Some(p) => p.resume(),
            None => Ok(0.0),
        }
    }
}

impl Drop for Paused {
    fn drop(&mut self) {
        // An early return (an error, a stop) must not leave the world frozen; if even this
        // fails the simulator is gone and the episode ends on that.
        if let Some(p) = self.pause.take() {
            let _ = p.resume();
        }
    }
}

struct Reply {
    sim_time_s: f64,
}

fn exchange(stream: &mut BufReader<TcpStream>, line: &str) -> io::Result<String> {
    let w = stream.get_mut();
    w.write_all(line.as_bytes())?;
    w.write_all(b"\n")?;
    w.flush()?;
    let mut reply = String::new();
    if stream.read_line(&mut reply)? == 0 {
        return Err(io::Error::new(
            io::ErrorKind::UnexpectedEof,
            "the connection closed before a reply",
        ));
    }
    Ok(reply)
}

#[cfg(test)]
mod tests {
    use std::net::TcpListener;
    use std::sync::atomic::{AtomicBool, Ordering};

    use super::*;

    /// A control port that speaks the protocol: paused or not, time 1.5 s, and a log of the
    /// requests; `close_after` requests per connection, then it hangs up.
    fn fake_sim(close_after: usize) -> (SocketAddr, Arc<Mutex<Vec<String>>>, Arc<AtomicBool>) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let paused = Arc::new(AtomicBool::new(false));
        let (log2, paused2) = (log.clone(), paused.clone());
        std::thread::spawn(move || {
            for s in l.incoming() {
                let Ok(s) = s else { return };
                let mut r = BufReader::new(s.try_clone().unwrap());
                let mut w = s;
                for _ in 0..close_after {
                    let mut line = String::new();
                    if r.read_line(&mut line).unwrap_or(0) == 0 {
                        break;
                    }
                    let line = line.trim().to_owned();
                    log2.lock().unwrap().push(line.clone());
                    let reply = match line.as_str() {
                        "pause" => {
                            paused2.store(true, Ordering::SeqCst);
                            r#"{"ok":true,"sim_time_s":1.5,"paused":true}"#
                        }
                        "resume" => {
                            paused2.store(false, Ordering::SeqCst);
                            r#"{"ok":true,"sim_time_s":1.5,"paused":false}"#
                        }
                        "status" => r#"{"ok":true,"sim_time_s":1.5,"paused":false}"#,
                        _ => r#"{"ok":false,"error":"unknown request"}"#,
                    };
                    writeln!(w, "{reply}").unwrap();
                }
            }
        });
        (addr, log, paused)
    }

    #[test]
    fn hold_pauses_and_dropping_the_guard_resumes() {
        let (addr, log, paused) = fake_sim(100);
        let p = Arc::new(SimPause::connect(addr).unwrap());
        {
            let _g = p.hold().unwrap();
            assert!(paused.load(Ordering::SeqCst));
        }
        assert!(!paused.load(Ordering::SeqCst));
        let g = p.hold().unwrap();
        assert_eq!(g.resume().unwrap(), 1.5);
        assert_eq!(
            *log.lock().unwrap(),
            ["status", "pause", "resume", "pause", "resume"]
        );
    }

    #[test]
    fn a_closed_connection_is_opened_again() {
        // one request per connection: every request needs a fresh connection
        let (addr, log, paused) = fake_sim(1);
        let p = SimPause::connect(addr).unwrap();
        p.pause().unwrap();
        assert!(paused.load(Ordering::SeqCst));
        p.resume().unwrap();
        assert!(!paused.load(Ordering::SeqCst));
        assert_eq!(*log.lock().unwrap(), ["status", "pause", "resume"]);
    }

    #[test]
    fn non_loopback_and_silent_ports_and_refusals_are_errors() {
        let e = SimPause::connect("10.1.2.3:9".parse().unwrap()).unwrap_err();
        assert!(e.to_string().contains("not a loopback"), "{e}");
        // nothing listens there any more
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        drop(l);
        let e = SimPause::connect(addr).unwrap_err();
        assert!(matches!(e, PauseError::Io { .. }), "{e}");
        assert!(e.to_string().contains(&addr.to_string()), "{e}");
        // a port that answers something else
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        std::thread::spawn(move || {
            let (s, _) = l.accept().unwrap();
            let mut r = BufReader::new(s.try_clone().unwrap());
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            let mut w = s;
            writeln!(w, "HTTP/1.1 400 Bad Request").unwrap();
        });
        let e = SimPause::connect(addr).unwrap_err();
        assert!(
            matches!(&e, PauseError::Refused { reply, .. } if reply.starts_with("HTTP/1.1")),
            "{e}"
        );
    }
}
