//! The `Link` server (DESIGN §2, §8): robots dial in over TLS, authenticate with a token in their
//! `Hello`, and stream their map, keyframes, state, graph, alerts and acks into one [`Mirror`]
//! per robot; the rest of the server reads mirrors and sends commands through a [`Hub`].
//!
//! Session rules:
//! - The first uplink message must be a `Hello` (within [`ServerConfig::hello_timeout`]) with a
//!   token the [`TokenStore`] accepts for its robot id (else the stream ends with
//!   `Unauthenticated`), the same protocol version (else `FailedPrecondition`, naming both),
//!   valid map parameters and vehicle kind (else `InvalidArgument`), and no other open session
//!   of that robot (else `AlreadyExists`). Nothing is read before that check.
//! - Accepted: the server answers `Welcome`, then `Resync { RECONNECT }` so that the robot
//!   sends a full snapshot; every `MapDelta` is answered by a `MapAck` (flow control, with the
//!   uplink budget), preceded by a `Resync` when the mirror cannot apply it.
//! - Channels are bounded: commands to a robot ([`ServerConfig::command_queue`], a full queue
//!   is an error for the caller), the downlink of a session, and the event broadcast (a slow
//!   subscriber lags and misses events).

pub mod credentials;
pub mod mirror;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use gta_proto::wire::link_server::{Link, LinkServer};
use gta_proto::wire::{
    self, Downlink, MapAck, Resync, ResyncReason, Uplink, VehicleKind, downlink, uplink,
};
use tokio::sync::{broadcast, mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic::{Request, Response, Status, Streaming};

pub use credentials::{ServerCredentials, TokenStore};
pub use mirror::{DeltaOutcome, Mirror, MirrorLimits, StoredKeyframe};

/// The server's clock for `Downlink.stamp` (the system clock in production).
pub use gta_proto::clock::{Clock, SystemClock};

/// How the server runs.
#[derive(Clone)]
pub struct ServerConfig {
    /// Accepted robots.
    pub tokens: TokenStore,
    /// Uplink budget announced in every `MapAck`, bytes per second (0: no limit).
    pub uplink_budget_bytes_per_s: u64,
    /// Commands waiting for one robot's downlink.
    pub command_queue: usize,
    /// Events waiting for each subscriber.
    pub event_queue: usize,
    /// How long a new stream may take to send its `Hello`.
    pub hello_timeout: Duration,
    /// What each mirror keeps.
    pub mirror_limits: MirrorLimits,
    /// `Downlink.stamp`.
    pub clock: Arc<dyn Clock>,
}

impl std::fmt::Debug for ServerConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerConfig")
            .field("tokens", &self.tokens)
            .field("uplink_budget_bytes_per_s", &self.uplink_budget_bytes_per_s)
            .field("command_queue", &self.command_queue)
            .finish_non_exhaustive()
    }
}

impl ServerConfig {
    /// Defaults around `tokens`: 2 Mbit/s budget, queues of 64 commands and 1024 events, 10 s for
    /// the `Hello`.
    pub fn new(tokens: TokenStore) -> Self {
        Self {
            tokens,
            uplink_budget_bytes_per_s: 250_000,
            command_queue: 64,
            event_queue: 1024,
            hello_timeout: Duration::from_secs(10),
            mirror_limits: MirrorLimits::default(),
            clock: Arc::new(SystemClock::new()),
        }
    }
}

/// What happened on the link, for subscribers.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A robot's session opened.
    Connected {
        /// The robot.
        robot_id: String,
    },
    /// A robot's session ended.
    Disconnected {
        /// The robot.
        robot_id: String,
        /// Why.
        reason: String,
    },
    /// The mirror applied a delta.
    MapUpdated {
        /// The robot.
        robot_id: String,
        /// The mirror's version.
        version: u64,
        /// The mirror's hash equals the robot's.
        hash_matches: bool,
    },
    /// The server asked for a snapshot.
    ResyncRequested {
        /// The robot.
        robot_id: String,
        /// Why.
        reason: ResyncReason,
    },
    /// A keyframe arrived.
    Keyframe {
        /// The robot.
        robot_id: String,
        /// Its id.
        keyframe_id: u64,
    },
    /// A state arrived.
    State {
        /// The robot.
        robot_id: String,
    },
    /// A topological graph arrived.
    TopoGraph {
        /// The robot.
        robot_id: String,
    },
    /// An alert arrived.
    Alert {
        /// The robot.
        robot_id: String,
        /// The alert.
        alert: wire::Alert,
    },
    /// A command acknowledgement arrived.
    CommandAck {
        /// The robot.
        robot_id: String,
        /// The acknowledgement.
        ack: wire::CommandAck,
    },
}

/// A robot as the hub lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotInfo {
    /// Its id.
    pub robot_id: String,
    /// Its kind.
    pub vehicle_kind: VehicleKind,
    /// A session is open.
    pub connected: bool,
    /// The mirror's map version.
    pub map_version: u64,
    /// The mirror's hash equals the robot's.
    pub hash_matches: bool,
    /// Uplink bytes received in all sessions (encoded messages).
    pub uplink_bytes: u64,
}

/// Why a command could not be queued.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SendError {
    /// No such robot, or it is not connected.
    #[error("robot {0:?} is not connected")]
    NotConnected(String),
    /// The robot's command queue is full.
    #[error("robot {0:?}'s command queue is full")]
    QueueFull(String),
    /// Only commands go down this way.
    #[error("{0} is not a command")]
    NotACommand(&'static str),
}

struct Slot {
    mirror: Arc<Mutex<Mirror>>,
    session: Option<(u64, mpsc::Sender<downlink::Body>)>,
    uplink_bytes: u64,
}

struct HubInner {
    config: ServerConfig,
    robots: Mutex<HashMap<String, Slot>>,
    events: broadcast::Sender<Event>,
    shutdown: watch::Sender<bool>,
    next_session: std::sync::atomic::AtomicU64,
}

/// The server's shared state: every robot's mirror and session. Cheap to clone.
#[derive(Clone)]
pub struct Hub {
    inner: Arc<HubInner>,
}

impl std::fmt::Debug for Hub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Hub").finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Hub {
    /// A hub with no robots.
    pub fn new(config: ServerConfig) -> Self {
        let (events, _) = broadcast::channel(config.event_queue.max(1));
        let (shutdown, _) = watch::channel(false);
        Self {
            inner: Arc::new(HubInner {
                config,
                robots: Mutex::new(HashMap::new()),
                events,
                shutdown,
                next_session: std::sync::atomic::AtomicU64::new(1),
            }),
        }
    }

    /// Every robot seen, sorted by id.
    pub fn robots(&self) -> Vec<RobotInfo> {
        let robots = lock(&self.inner.robots);
        let mut out: Vec<RobotInfo> = robots
            .iter()
            .map(|(id, s)| {
                let m = lock(&s.mirror);
                RobotInfo {
                    robot_id: id.clone(),
                    vehicle_kind: m.hello().vehicle_kind(),
                    connected: s.session.is_some(),
                    map_version: m.version(),
                    hash_matches: m.hash_matches(),
                    uplink_bytes: s.uplink_bytes,
                }
            })
            .collect();
        out.sort_by(|a, b| a.robot_id.cmp(&b.robot_id));
        out
    }

    /// Reads `robot_id`'s mirror (holding its lock while `f` runs: keep it short, or clone).
    pub fn with_mirror<R>(&self, robot_id: &str, f: impl FnOnce(&Mirror) -> R) -> Option<R> {
        let mirror = lock(&self.inner.robots).get(robot_id)?.mirror.clone();
        let m = lock(&mirror);
        Some(f(&m))
    }

    /// A copy of `robot_id`'s mirror.
    pub fn mirror_snapshot(&self, robot_id: &str) -> Option<Mirror> {
        self.with_mirror(robot_id, Clone::clone)
    }

    /// Queues a command (`GoTo`, `Scan`, `Hold`, `Resume`, `Stop`, `Land`, `EStop`) for a
    /// connected robot; never waits.
    pub fn send(&self, robot_id: &str, command: downlink::Body) -> Result<(), SendError> {
        match &command {
            downlink::Body::Welcome(_) => return Err(SendError::NotACommand("Welcome")),
            downlink::Body::MapAck(_) => return Err(SendError::NotACommand("MapAck")),
            downlink::Body::Resync(_) => return Err(SendError::NotACommand("Resync")),
            _ => {}
        }
        let tx = lock(&self.inner.robots)
            .get(robot_id)
            .and_then(|s| s.session.as_ref().map(|(_, tx)| tx.clone()))
            .ok_or_else(|| SendError::NotConnected(robot_id.to_owned()))?;
        tx.try_send(command).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => SendError::QueueFull(robot_id.to_owned()),
            mpsc::error::TrySendError::Closed(_) => SendError::NotConnected(robot_id.to_owned()),
        })
    }

    /// Events from now on (bounded: a subscriber that falls behind misses the oldest).
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.inner.events.subscribe()
    }

    /// Ends every session (their streams close) and refuses new ones.
    pub fn shutdown(&self) {
        self.inner.shutdown.send_replace(true);
    }

    fn emit(&self, e: Event) {
        // No subscriber is fine.
        let _ = self.inner.events.send(e);
    }

    /// The `tonic` service of this hub.
    pub fn service(&self) -> LinkServer<LinkService> {
        LinkServer::new(LinkService { hub: self.clone() })
            .max_decoding_message_size(wire::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(wire::MAX_MESSAGE_BYTES)
    }

    fn authenticate(&self, first: Option<Uplink>) -> Result<wire::Hello, Status> {
        let Some(Uplink {
            body: Some(uplink::Body::Hello(hello)),
            ..
        }) = first
        else {
            return Err(Status::unauthenticated(
                "the first message of a session must be a Hello",
            ));
        };
        if !self
            .inner
            .config
            .tokens
            .verify(&hello.robot_id, &hello.auth_token)
        {
            return Err(Status::unauthenticated(format!(
                "robot {:?}: the token is not valid for this robot",
                hello.robot_id
            )));
        }
        wire::check_hello(&hello)
            .map_err(|e| Status::failed_precondition(format!("robot {:?}: {e}", hello.robot_id)))?;
        if hello.vehicle_kind() == VehicleKind::Unspecified {
            return Err(Status::invalid_argument(format!(
                "robot {:?}: vehicle_kind is not set",
                hello.robot_id
            )));
        }
        if hello.intrinsics.is_none() {
            return Err(Status::invalid_argument(format!(
                "robot {:?}: Hello.intrinsics is missing",
                hello.robot_id
            )));
        }
        Ok(hello)
    }

    /// Registers a session; its id and the robot's mirror.
    fn open(
        &self,
        hello: &wire::Hello,
        tx: mpsc::Sender<downlink::Body>,
    ) -> Result<(u64, Arc<Mutex<Mirror>>), Status> {
        let id = self
            .inner
            .next_session
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut robots = lock(&self.inner.robots);
        if let Some(slot) = robots.get_mut(&hello.robot_id) {
            if slot.session.as_ref().is_some_and(|(_, tx)| !tx.is_closed()) {
                return Err(Status::already_exists(format!(
                    "robot {:?} already has an open session",
                    hello.robot_id
                )));
            }
            {
                let mut m = lock(&slot.mirror);
                if m.hello().map_params == hello.map_params {
                    m.reconnected(hello);
                } else {
                    *m = Mirror::new(hello, self.inner.config.mirror_limits)
                        .map_err(|e| Status::invalid_argument(e.to_string()))?;
                }
            }
            slot.session = Some((id, tx));
            return Ok((id, slot.mirror.clone()));
        }
        let mirror = Mirror::new(hello, self.inner.config.mirror_limits)
            .map_err(|e| Status::invalid_argument(format!("robot {:?}: {e}", hello.robot_id)))?;
        let mirror = Arc::new(Mutex::new(mirror));
        robots.insert(
            hello.robot_id.clone(),
            Slot {
                mirror: mirror.clone(),
                session: Some((id, tx)),
                uplink_bytes: 0,
            },
        );
        Ok((id, mirror))
    }

    fn close(&self, robot_id: &str, session: u64, reason: String) {
        if let Some(slot) = lock(&self.inner.robots).get_mut(robot_id)
            && slot.session.as_ref().is_some_and(|(id, _)| *id == session)
        {
            slot.session = None;
        }
        self.emit(Event::Disconnected {
            robot_id: robot_id.to_owned(),
            reason,
        });
    }

    fn count_bytes(&self, robot_id: &str, n: usize) {
        if let Some(slot) = lock(&self.inner.robots).get_mut(robot_id) {
            slot.uplink_bytes += n as u64;
        }
    }

    /// Handles one uplink message; `Err` ends the session.
    async fn on_uplink(
        &self,
        robot_id: &str,
        mirror: &Mutex<Mirror>,
        out: &mpsc::Sender<downlink::Body>,
        msg: Uplink,
    ) -> Result<(), String> {
        use prost::Message as _;
        self.count_bytes(robot_id, msg.encoded_len());
        let rid = || robot_id.to_owned();
        match msg.body {
            None => {}
            Some(uplink::Body::Hello(_)) => return Err("a second Hello in one session".into()),
            Some(uplink::Body::MapDelta(d)) => {
                let outcome = lock(mirror).on_delta(&d);
                let version = lock(mirror).version();
                match outcome {
                    DeltaOutcome::Applied {
                        version,
                        hash_matches,
                    } => self.emit(Event::MapUpdated {
                        robot_id: rid(),
                        version,
                        hash_matches,
                    }),
                    DeltaOutcome::AwaitingSnapshot => {}
                    DeltaOutcome::Resync { reason, text } => {
                        self.emit(Event::ResyncRequested {
                            robot_id: rid(),
                            reason,
                        });
                        let r = downlink::Body::Resync(Resync {
                            reason: reason.into(),
                            text,
                        });
                        out.send(r).await.map_err(|_| "downlink closed")?;
                    }
                }
                let ack = downlink::Body::MapAck(MapAck {
                    acked_delta_seq: d.delta_seq,
                    version,
                    uplink_budget_bytes_per_s: self.inner.config.uplink_budget_bytes_per_s,
                });
                out.send(ack).await.map_err(|_| "downlink closed")?;
            }
            Some(uplink::Body::Keyframe(k)) => {
                let keyframe_id = k.keyframe_id;
                lock(mirror).on_keyframe(k);
                self.emit(Event::Keyframe {
                    robot_id: rid(),
                    keyframe_id,
                });
            }
            Some(uplink::Body::State(s)) => {
                lock(mirror).on_state(s);
                self.emit(Event::State { robot_id: rid() });
            }
            Some(uplink::Body::TopoGraph(g)) => {
                lock(mirror).on_topo(g);
                self.emit(Event::TopoGraph { robot_id: rid() });
            }
            Some(uplink::Body::Alert(a)) => {
                lock(mirror).on_alert(a.clone());
                self.emit(Event::Alert {
                    robot_id: rid(),
                    alert: a,
                });
            }
            Some(uplink::Body::CommandAck(a)) => {
                lock(mirror).on_ack(a.clone());
                self.emit(Event::CommandAck {
                    robot_id: rid(),
                    ack: a,
                });
            }
        }
        Ok(())
    }
}

/// The `Link` service over a [`Hub`].
#[derive(Debug, Clone)]
pub struct LinkService {
    hub: Hub,
}

type DownStream = Pin<Box<dyn Stream<Item = Result<Downlink, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Link for LinkService {
    type SessionStream = DownStream;

    async fn session(
        &self,
        request: Request<Streaming<Uplink>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let hub = self.hub.clone();
        if *hub.inner.shutdown.borrow() {
            return Err(Status::unavailable("the server is shutting down"));
        }
        let mut inbound = request.into_inner();
        let first = tokio::time::timeout(hub.inner.config.hello_timeout, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no Hello within the timeout"))??;
        let hello = hub.authenticate(first)?;
        let robot_id = hello.robot_id.clone();
        let queue = hub.inner.config.command_queue.max(1);
        let (body_tx, mut body_rx) = mpsc::channel::<downlink::Body>(queue);
        let (session, mirror) = hub.open(&hello, body_tx.clone())?;
        let (down_tx, down_rx) = mpsc::channel::<Result<Downlink, Status>>(queue);

        // The writer: numbers and stamps every downlink message, Welcome and Resync first.
        let clock = hub.inner.config.clock.clone();
        let mut shutdown = hub.inner.shutdown.subscribe();
        tokio::spawn(async move {
            let mut seq = 0u64;
            let mut first = vec![
                downlink::Body::Welcome(wire::welcome_for(&hello)),
                downlink::Body::Resync(Resync {
                    reason: ResyncReason::Reconnect.into(),
                    text: "new session: send a full snapshot".into(),
                }),
            ]
            .into_iter();
            loop {
                let body = if let Some(b) = first.next() {
                    b
                } else {
                    tokio::select! {
                        b = body_rx.recv() => match b { Some(b) => b, None => break },
                        () = stopped(&mut shutdown) => {
                            let _ = down_tx
                                .send(Err(Status::unavailable("the server is shutting down")))
                                .await;
                            break;
                        }
                    }
                };
                seq += 1;
                let msg = Downlink {
                    msg_seq: seq,
                    stamp: Some(clock.now()),
                    body: Some(body),
                };
                if down_tx.send(Ok(msg)).await.is_err() {
                    break;
                }
            }
        });

        hub.emit(Event::Connected {
            robot_id: robot_id.clone(),
        });
        // The reader: feeds the mirror until the stream ends.
        let mut shutdown = hub.inner.shutdown.subscribe();
        tokio::spawn(async move {
            let reason = loop {
                let next = tokio::select! {
                    m = inbound.message() => m,
                    () = stopped(&mut shutdown) => break "server shutdown".to_owned(),
                };
                match next {
                    Ok(Some(msg)) => {
                        if let Err(e) = hub.on_uplink(&robot_id, &mirror, &body_tx, msg).await {
                            break e;
                        }
                    }
                    Ok(None) => break "the robot closed the stream".to_owned(),
                    Err(status) => break format!("uplink error: {}", status.message()),
                }
            };
            hub.close(&robot_id, session, reason);
        });

        Ok(Response::new(Box::pin(ReceiverStream::new(down_rx))))
    }
}

/// Resolves once the shutdown flag is set (never, if its sender is gone unset).
async fn stopped(rx: &mut watch::Receiver<bool>) {
    while !*rx.borrow_and_update() {
        if rx.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

/// A running server.
#[derive(Debug)]
pub struct RunningServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Its hub.
    pub hub: Hub,
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

/// Errors starting the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Binding or reading the listener's address.
    #[error("listening on {addr}: {source}")]
    Bind {
        /// The address.
        addr: String,
        /// What went wrong.
        source: std::io::Error,
    },
    /// The TLS configuration.
    #[error("TLS configuration: {0}")]
    Tls(#[from] tonic::transport::Error),
}

impl RunningServer {
    /// Ends every session, stops listening and waits for the server to finish.
    pub async fn shutdown(self) -> Result<(), tonic::transport::Error> {
        self.hub.shutdown();
        match self.task.await {
            Ok(r) => r,
            Err(_) => Ok(()),
        }
    }
}

/// Starts the server on `addr` (port 0: any free port) with TLS always on. Must run inside a
/// tokio runtime.
pub async fn serve(
    addr: SocketAddr,
    credentials: &ServerCredentials,
    config: ServerConfig,
) -> Result<RunningServer, ServeError> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind {
            addr: addr.to_string(),
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| ServeError::Bind {
        addr: addr.to_string(),
        source,
    })?;
    let hub = Hub::new(config);
    let identity = Identity::from_pem(&credentials.cert_pem, &credentials.key_pem);
    // HTTP/2 keepalive: a robot gone without closing (Wi-Fi lost) is noticed within ~15 s, so
    // its reconnect is not refused as a duplicate for long.
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(5)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        .tls_config(ServerTlsConfig::new().identity(identity))?;
    let service = hub.service();
    let mut stop = hub.inner.shutdown.subscribe();
    let incoming = tonic::transport::server::TcpIncoming::from(listener);
    let task = tokio::spawn(async move {
        builder
            .serve_with_incoming_shutdown(service, incoming, stopped(&mut stop))
            .await
    });
    Ok(RunningServer { addr, hub, task })
}
