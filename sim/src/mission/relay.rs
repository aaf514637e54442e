//! A TCP relay on 127.0.0.1 between the robot and the server that can cut the link: the
//! fault behind `gta-sim run --link-cut`. The robot dials the relay instead of the server; the
//! bytes (TLS, so the relay sees nothing of them) go through unchanged. A cut closes every
//! relayed connection at once, both ways, as a dropped network does to a session, and for its
//! duration closes each new connection as soon as it is accepted; then connections go through
//! again. Time comes from the [`Clock`] it is given: in a run, wall-clock time (an outage is
//! real time on both sides).

use std::collections::HashMap;
use std::io;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use gta_proto::clock::{Clock, add_duration};
use gta_proto::wire::Timestamp;

/// How long dialling the server may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// What a relay has done, for the run's record.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RelayStats {
    /// Connections relayed to the server.
    pub relayed: u64,
    /// Connections closed by a cut while they were open.
    pub cut: u64,
    /// Connections refused during a cut (accepted, then closed at once).
    pub refused: u64,
}

struct Shared {
    clock: Arc<dyn Clock>,
    stop: AtomicBool,
    /// The end of the cut in force, if any.
    cut_until: Mutex<Option<Timestamp>>,
    /// The open connections' two sockets, by connection number.
    open: Mutex<HashMap<u64, [TcpStream; 2]>>,
    next_id: AtomicU64,
    stats: Mutex<RelayStats>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn cut_active(&self) -> bool {
        lock(&self.cut_until).is_some_and(|t| self.clock.now().ns < t.ns)
    }
}

/// The relay; it stops (closing everything) when dropped.
pub struct Relay {
    addr: SocketAddr,
    shared: Arc<Shared>,
    acceptor: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Relay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Relay")
            .field("addr", &self.addr)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl Relay {
    /// Listens on an ephemeral port of 127.0.0.1 and relays each connection to `server`.
    pub fn start(server: SocketAddr, clock: Arc<dyn Clock>) -> io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            clock,
            stop: AtomicBool::new(false),
            cut_until: Mutex::new(None),
            open: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
            stats: Mutex::new(RelayStats::default()),
        });
        let acceptor = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("link-relay".into())
                .spawn(move || accept_loop(&listener, server, &shared))?
        };
        Ok(Self {
            addr,
            shared,
            acceptor: Some(acceptor),
        })
    }

    /// Where the robot dials.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Cuts the link for `duration` from now: closes every open connection and refuses new
    /// ones until then.
    pub fn cut(&self, duration: Duration) {
        *lock(&self.shared.cut_until) = Some(add_duration(self.shared.clock.now(), duration));
        let open: Vec<[TcpStream; 2]> = lock(&self.shared.open).drain().map(|(_, s)| s).collect();
        lock(&self.shared.stats).cut += open.len() as u64;
        for [a, b] in open {
            let _ = a.shutdown(Shutdown::Both);
            let _ = b.shutdown(Shutdown::Both);
        }
    }

    /// Whether a cut is in force.
    pub fn is_cut(&self) -> bool {
        self.shared.cut_active()
    }

    /// What it has done so far.
    pub fn stats(&self) -> RelayStats {
        *lock(&self.shared.stats)
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // wake the acceptor
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_secs(1));
        if let Some(h) = self.acceptor.take() {
            let _ = h.join();
        }
        for [a, b] in lock(&self.shared.open).drain().map(|(_, s)| s) {
            let _ = a.shutdown(Shutdown::Both);
            let _ = b.shutdown(Shutdown::Both);
        }
    }
}

fn accept_loop(listener: &TcpListener, server: SocketAddr, shared: &Arc<Shared>) {
    for incoming in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        let Ok(robot) = incoming else { continue };
        if shared.cut_active() {
            lock(&shared.stats).refused += 1;
            let _ = robot.shutdown(Shutdown::Both);
            continue;
        }
        let Ok(upstream) = TcpStream::connect_timeout(&server, CONNECT_TIMEOUT) else {
            let _ = robot.shutdown(Shutdown::Both);
            continue;
        };
        let _ = robot.set_nodelay(true);
        let _ = upstream.set_nodelay(true);
        if let Err(e) = relay(robot, upstream, shared) {
            eprintln!("link relay: {e}");
        }
    }
}

/// Starts the two pumps of one connection and registers it for cuts.
fn relay(robot: TcpStream, upstream: TcpStream, shared: &Arc<Shared>) -> io::Result<()> {
    let id = shared.next_id.fetch_add(1, Ordering::SeqCst);
    lock(&shared.open).insert(id, [robot.try_clone()?, upstream.try_clone()?]);
    lock(&shared.stats).relayed += 1;
    let pumps = [
        (robot.try_clone()?, upstream.try_clone()?),
        (upstream, robot),
    ];
    for (from, to) in pumps {
        let shared = shared.clone();
        thread::Builder::new()
            .name(format!("link-relay-{id}"))
            .spawn(move || {
                let mut reader = &from;
                let mut writer = &to;
                let _ = io::copy(&mut reader, &mut writer);
                // one way ended: the connection is over, both ways
                let _ = from.shutdown(Shutdown::Both);
                let _ = to.shutdown(Shutdown::Both);
                lock(&shared.open).remove(&id);
            })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};

    use gta_proto::clock::ManualClock;

    use super::*;

    /// An echo server on loopback.
    fn echo() -> SocketAddr {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = l.local_addr().expect("addr");
        thread::spawn(move || {
            for s in l.incoming() {
                let Ok(mut s) = s else { continue };
                thread::spawn(move || {
                    let mut buf = [0u8; 1024];
                    while let Ok(n) = s.read(&mut buf) {
                        if n == 0 || s.write_all(&buf[..n]).is_err() {
                            return;
                        }
                    }
                });
            }
        });
        addr
    }

    fn round_trip(s: &mut TcpStream, text: &[u8]) -> io::Result<Vec<u8>> {
        s.write_all(text)?;
        let mut got = vec![0u8; text.len()];
        s.read_exact(&mut got)?;
        Ok(got)
    }

    fn dial(addr: SocketAddr) -> TcpStream {
        let s = TcpStream::connect(addr).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(5)))
            .expect("timeout");
        s
    }

    #[test]
    fn bytes_pass_a_cut_closes_open_and_new_connections_and_then_they_pass_again() {
        let clock = ManualClock::new(Timestamp::from_ns(0));
        let relay = Relay::start(echo(), Arc::new(clock.clone())).expect("relay");
        let mut a = dial(relay.addr());
        assert_eq!(round_trip(&mut a, b"hello").expect("through"), b"hello");

        relay.cut(Duration::from_millis(400));
        assert!(relay.is_cut());
        // the open connection is gone: a read ends (EOF or reset), it never hangs
        let mut buf = [0u8; 8];
        let _ = a.write_all(b"x");
        assert!(matches!(a.read(&mut buf), Ok(0) | Err(_)));
        // a new one is closed at once
        let mut b = dial(relay.addr());
        assert!(round_trip(&mut b, b"during").is_err());

        clock.advance(Duration::from_millis(399));
        assert!(relay.is_cut());
        clock.advance(Duration::from_millis(1));
        assert!(!relay.is_cut());
        let mut c = dial(relay.addr());
        assert_eq!(round_trip(&mut c, b"after").expect("through"), b"after");
        let stats = relay.stats();
        assert_eq!(
            (stats.relayed, stats.cut, stats.refused),
            (2, 1, 1),
            "{stats:?}"
        );
    }
}
