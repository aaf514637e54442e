//! The uplink to `gta-offboard` (DESIGN §2, §8): a tonic client over TLS (rustls with ring) that
//! pins the server's certificate by its SHA-256 fingerprint, authenticates with the robot's
//! token in `Hello`, streams the map, keyframes, state, graph, alerts and acks, and hands the
//! server's commands to the run loop.
//!
//! - The mapping thread never waits on the network: the uplink reads the shared map
//!   ([`SharedMap`]) on its own schedule and asks it for `delta_since(last sent version)`, so
//!   dirty blocks accumulate in the map itself while a delta is in flight or the budget is spent.
//!   One delta is in flight at a time (until its `MapAck`), so a slow link sends fewer, larger
//!   deltas and nothing queues without bound.
//! - A token bucket ([`Budget`]) limits the bytes of every uplink message together: a message is
//!   sent while the bucket is not in debt, and its size is then taken (so the bytes sent in any
//!   time `t` stay below `burst + rate · t + one message`). The rate is the smaller of the
//!   configured one and the server's `MapAck.uplink_budget_bytes_per_s`.
//! - Keyframes and alerts wait in bounded queues that drop the oldest; state and graph keep the
//!   latest only; commands go to a bounded channel ([`Commands`]): when it is full the command is
//!   refused with a `CommandAck` (`UNSAFE`, "command queue full").
//! - A session that ends (transport error, server restart) is dialled again with exponential
//!   backoff; the server's `Resync` (sent at the start of every session, and on a gap) makes the
//!   uplink send a full snapshot. A refusal (bad token, incompatible version, invalid Hello) ends
//!   the uplink with [`UplinkError::Refused`].
//! - Every `State` sent carries the link's health in `State.link` (round-trip time of the last
//!   acknowledged delta, bytes per second both ways over the last second, bytes of keyframes
//!   waiting, reconnects), filled in by the uplink.
//! - Time: stamps, the state period and the token bucket read the [`Clock`]; only the socket and
//!   its retry timers use tokio's clock.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::wire::link_client::LinkClient;
use gta_proto::wire::{
    self, Alert, CommandAck, Downlink, Hello, Keyframe, MapDelta, State, Timestamp, TopoGraph,
    Uplink, downlink, uplink,
};
use prost::Message as _;
use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::WebPkiSupportedAlgorithms;
use rustls::pki_types::{CertificateDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};
use tokio::sync::{Notify, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{ClientTlsConfig, Endpoint};

use crate::hal::{Clock, duration_between};

/// The map the mapping thread writes and the uplink reads.
pub type SharedMap = Arc<RwLock<VoxelMap>>;

/// The server's commands, for the run loop (`GoTo`, `Scan`, `Hold`, `Resume`, `Stop`, `Land`,
/// `EStop`). `try_recv` or `blocking_recv` from a plain thread.
pub type Commands = mpsc::Receiver<downlink::Body>;

/// Errors of the uplink.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UplinkError {
    /// The configuration cannot work.
    #[error("uplink configuration: {0}")]
    Config(String),
    /// The server refused the session; retrying would not help.
    #[error("the server refused the session ({code}): {message}")]
    Refused {
        /// The gRPC status code.
        code: String,
        /// The server's explanation.
        message: String,
    },
    /// Starting the uplink's thread or runtime.
    #[error("starting the uplink: {0}")]
    Start(String),
}

/// Byte-rate budget of the uplink (a token bucket).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    /// Sustained rate, bytes per second (0: no limit).
    pub bytes_per_s: u64,
    /// Bucket size, bytes (what may go at once after a quiet time).
    pub burst_bytes: u64,
}

impl Default for Budget {
    /// 2 Mbit/s, a quarter second of burst.
    fn default() -> Self {
        Self {
            bytes_per_s: 250_000,
            burst_bytes: 62_500,
        }
    }
}

/// How the uplink runs.
#[derive(Clone)]
pub struct UplinkConfig {
    /// `HOST:PORT` of the server.
    pub address: String,
    /// The name the server's certificate is checked for (TLS SNI), e.g. `localhost`.
    pub server_name: String,
    /// SHA-256 of the server certificate's DER: the only certificate accepted.
    pub fingerprint: [u8; 32],
    /// The robot's token. Secret: never logged.
    pub token: String,
    /// The `Hello` (its `auth_token` is replaced by `token`).
    pub hello: Hello,
    /// The byte-rate budget.
    pub budget: Budget,
    /// Least time between two `State`s.
    pub state_period: Duration,
    /// Keyframes waiting (the oldest is dropped).
    pub keyframe_queue: usize,
    /// Alerts and acks waiting (the oldest is dropped).
    pub event_queue: usize,
    /// Commands waiting for the run loop.
    pub command_queue: usize,
    /// First retry delay; doubles up to `backoff_max`.
    pub backoff_min: Duration,
    /// Longest retry delay.
    pub backoff_max: Duration,
    /// TCP + TLS connect timeout.
    pub connect_timeout: Duration,
}

impl std::fmt::Debug for UplinkConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UplinkConfig")
            .field("address", &self.address)
            .field("server_name", &self.server_name)
            .field("fingerprint", &hex(&self.fingerprint))
            .field("token", &"<redacted>")
            .field("budget", &self.budget)
            .finish_non_exhaustive()
    }
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// Parses a SHA-256 fingerprint: 64 hex digits, optionally separated by `:`.
pub fn parse_fingerprint(text: &str) -> Result<[u8; 32], UplinkError> {
    let digits: Vec<u8> = text.bytes().filter(|&c| c != b':').collect();
    let bad = || {
        UplinkError::Config(format!(
            "{text:?} is not a SHA-256 fingerprint (64 hex digits)"
        ))
    };
    if digits.len() != 64 {
        return Err(bad());
    }
    let mut out = [0u8; 32];
    for (i, pair) in digits.chunks(2).enumerate() {
        let s = std::str::from_utf8(pair).map_err(|_| bad())?;
        out[i] = u8::from_str_radix(s, 16).map_err(|_| bad())?;
    }
    Ok(out)
}

/// The SHA-256 fingerprint of the first certificate in a PEM text.
pub fn fingerprint_of_pem(pem: &[u8]) -> Result<[u8; 32], UplinkError> {
    use rustls::pki_types::pem::PemObject as _;
    let der = CertificateDer::from_pem_slice(pem)
        .map_err(|e| UplinkError::Config(format!("no PEM certificate: {e}")))?;
    let d = ring::digest::digest(&ring::digest::SHA256, der.as_ref());
    let mut out = [0u8; 32];
    out.copy_from_slice(d.as_ref());
    Ok(out)
}

impl UplinkConfig {
    /// A config with defaults (2 Mbit/s budget, state at 5 Hz, 16 keyframes, 64 alerts/acks,
    /// 16 commands, backoff 0.1–5 s).
    pub fn new(address: &str, fingerprint: [u8; 32], token: String, hello: Hello) -> Self {
        Self {
            address: address.to_owned(),
            server_name: "localhost".to_owned(),
            fingerprint,
            token,
            hello,
            budget: Budget::default(),
            state_period: Duration::from_millis(200),
            keyframe_queue: 16,
            event_queue: 64,
            command_queue: 16,
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(5),
        }
    }

    /// From the robot's `[server]` config: the fingerprint is `server.fingerprint`, or that of
    /// `server.server_cert` (both given: they must agree); the token from `server.token_env`.
    pub fn from_server_config(
        server: &crate::config::Server,
        hello: Hello,
    ) -> Result<Self, UplinkError> {
        let from_cert = match &server.server_cert {
            Some(path) => {
                let pem = std::fs::read(path).map_err(|e| {
                    UplinkError::Config(format!("server.server_cert {}: {e}", path.display()))
                })?;
                Some(fingerprint_of_pem(&pem)?)
            }
            None => None,
        };
        let given = server
            .fingerprint
            .as_deref()
            .map(parse_fingerprint)
            .transpose()?;
        let fingerprint = match (given, from_cert) {
            (Some(a), Some(b)) if a != b => {
                return Err(UplinkError::Config(
                    "server.fingerprint is not the fingerprint of server.server_cert".into(),
                ));
            }
            (Some(a), _) | (None, Some(a)) => a,
            (None, None) => {
                return Err(UplinkError::Config(
                    "set server.fingerprint or server.server_cert to pin the server".into(),
                ));
            }
        };
        let token = server
            .token()
            .map_err(|e| UplinkError::Config(e.to_string()))?;
        let (host, _) = server.host_port().map_err(UplinkError::Config)?;
        let mut c = Self::new(&server.address, fingerprint, token, hello);
        if host.parse::<std::net::IpAddr>().is_err() {
            host.clone_into(&mut c.server_name);
        }
        c.budget.bytes_per_s = server.uplink_budget_bytes_per_s;
        c.budget.burst_bytes = server.uplink_budget_bytes_per_s / 4;
        Ok(c)
    }
}

/// What the uplink has done, for `State.link`, preflight and tests.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UplinkStats {
    /// A session is open (Welcome received).
    pub connected: bool,
    /// Sessions opened.
    pub sessions: u32,
    /// Bytes of every message sent (encoded), all sessions.
    pub bytes_sent: u64,
    /// Map deltas sent (snapshots included).
    pub deltas_sent: u64,
    /// Full snapshots sent.
    pub snapshots_sent: u64,
    /// Largest map delta sent, bytes.
    pub largest_delta_bytes: u64,
    /// The map version of the last acknowledged delta.
    pub acked_version: u64,
    /// Resyncs received.
    pub resyncs: u64,
    /// Commands received.
    pub commands_received: u64,
    /// Keyframes dropped because the queue was full.
    pub keyframes_dropped: u64,
    /// Why the last session ended or the last dial failed.
    pub last_error: Option<String>,
}

#[derive(Default)]
struct Queues {
    keyframes: VecDeque<Keyframe>,
    alerts: VecDeque<Alert>,
    acks: VecDeque<CommandAck>,
    state: Option<State>,
    topo: Option<TopoGraph>,
}

struct Shared {
    queues: Mutex<Queues>,
    stats: Mutex<UplinkStats>,
    wake: Notify,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn push_bounded<T>(q: &mut VecDeque<T>, cap: usize, item: T) -> bool {
    let mut dropped = false;
    while q.len() >= cap.max(1) {
        q.pop_front();
        dropped = true;
    }
    q.push_back(item);
    dropped
}

/// Queues a keyframe in a queue of at most `cap`, dropping the oldest that is not a scan view
/// (a scan's marked views are what the server's ego views are built from) or, when every queued
/// one is, the oldest; returns whether one was dropped.
fn push_keyframe_bounded(q: &mut VecDeque<Keyframe>, cap: usize, kf: Keyframe) -> bool {
    let mut dropped = false;
    while q.len() >= cap.max(1) {
        match q.iter().position(|k| k.scan_angle_index.is_none()) {
            Some(i) => q.remove(i),
            None => q.pop_front(),
        };
        dropped = true;
    }
    q.push_back(kf);
    dropped
}

/// The robot's side of the uplink: give it what to send; never blocks.
#[derive(Debug)]
pub struct UplinkHandle {
    shared: Arc<Shared>,
    caps: (usize, usize),
    stop: watch::Sender<bool>,
    thread: Option<std::thread::JoinHandle<Result<(), UplinkError>>>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl UplinkHandle {
    /// Queues a keyframe (the oldest waiting one goes when the queue is full).
    pub fn push_keyframe(&self, kf: Keyframe) {
        let dropped =
            push_keyframe_bounded(&mut lock(&self.shared.queues).keyframes, self.caps.0, kf);
        if dropped {
            lock(&self.shared.stats).keyframes_dropped += 1;
        }
        self.shared.wake.notify_one();
    }

    /// Queues an alert.
    pub fn push_alert(&self, a: Alert) {
        push_bounded(&mut lock(&self.shared.queues).alerts, self.caps.1, a);
        self.shared.wake.notify_one();
    }

    /// Queues a command acknowledgement.
    pub fn push_ack(&self, a: CommandAck) {
        push_bounded(&mut lock(&self.shared.queues).acks, self.caps.1, a);
        self.shared.wake.notify_one();
    }

    /// The latest state (sent at most every `state_period`).
    pub fn set_state(&self, s: State) {
        lock(&self.shared.queues).state = Some(s);
        self.shared.wake.notify_one();
    }

    /// The latest topological graph.
    pub fn set_topo(&self, g: TopoGraph) {
        lock(&self.shared.queues).topo = Some(g);
        self.shared.wake.notify_one();
    }

    /// Wakes the uplink after a map change (it also looks on its own every few milliseconds).
    pub fn map_changed(&self) {
        self.shared.wake.notify_one();
    }

    /// What the uplink has done so far.
    pub fn stats(&self) -> UplinkStats {
        lock(&self.shared.stats).clone()
    }

    /// The uplink has ended (refused, or stopped).
    pub fn is_finished(&self) -> bool {
        self.thread
            .as_ref()
            .is_none_or(std::thread::JoinHandle::is_finished)
    }

    /// Stops the uplink and waits for its thread; the error that ended it, if any.
    pub fn stop(mut self) -> Result<(), UplinkError> {
        self.stop.send_replace(true);
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| UplinkError::Start("the uplink thread panicked".into()))?,
            None => Ok(()),
        }
    }
}

impl Drop for UplinkHandle {
    fn drop(&mut self) {
        self.stop.send_replace(true);
    }
}

/// Starts the uplink on its own thread (with its own single-threaded tokio runtime).
pub fn start(
    config: UplinkConfig,
    map: SharedMap,
    clock: Arc<dyn Clock>,
) -> Result<(UplinkHandle, Commands), UplinkError> {
    if config.token.is_empty() {
        return Err(UplinkError::Config("the robot token is empty".into()));
    }
    let shared = Arc::new(Shared {
        queues: Mutex::new(Queues::default()),
        stats: Mutex::new(UplinkStats::default()),
        wake: Notify::new(),
    });
    let (cmd_tx, cmd_rx) = mpsc::channel(config.command_queue.max(1));
    let (stop_tx, stop_rx) = watch::channel(false);
    let caps = (config.keyframe_queue, config.event_queue);
    let runner = Runner {
        config,
        map,
        clock,
        shared: shared.clone(),
        commands: cmd_tx,
        stop: stop_rx,
    };
    let thread = std::thread::Builder::new()
        .name("gta-uplink".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| UplinkError::Start(e.to_string()))?;
            rt.block_on(runner.run())
        })
        .map_err(|e| UplinkError::Start(e.to_string()))?;
    Ok((
        UplinkHandle {
            shared,
            caps,
            stop: stop_tx,
            thread: Some(thread),
        },
        cmd_rx,
    ))
}

/// The pinning verifier: the server's end-entity certificate must have the configured SHA-256
/// fingerprint; handshake signatures are checked with ring's algorithms.
#[derive(Debug)]
struct PinnedCert {
    fingerprint: [u8; 32],
    algs: WebPkiSupportedAlgorithms,
}

impl ServerCertVerifier for PinnedCert {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        let got = ring::digest::digest(&ring::digest::SHA256, end_entity.as_ref());
        if got.as_ref() == self.fingerprint {
            Ok(ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::General(format!(
                "the server certificate's SHA-256 fingerprint {} is not the pinned {}",
                hex(got.as_ref()),
                hex(&self.fingerprint)
            )))
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.algs)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.algs)
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.algs.supported_schemes()
    }
}

/// The token bucket.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    rate: u64,
    burst: f64,
    tokens: f64,
    last: Timestamp,
}

impl Bucket {
    fn new(b: Budget, now: Timestamp) -> Self {
        let burst = b.burst_bytes as f64;
        Self {
            rate: b.bytes_per_s,
            burst,
            tokens: burst,
            last: now,
        }
    }

    fn refill(&mut self, now: Timestamp) {
        let dt = duration_between(self.last, now).as_secs_f64();
        self.last = now;
        self.tokens = (self.tokens + dt * self.rate as f64).min(self.burst);
    }

    fn open(&self) -> bool {
        self.rate == 0 || self.tokens >= 0.0
    }

    fn spend(&mut self, bytes: usize) {
        if self.rate != 0 {
            self.tokens -= bytes as f64;
        }
    }
}

/// When the last state went out, and the action progress it carried.
#[derive(Debug, Default)]
struct StateSent {
    at: Option<Timestamp>,
    action: Option<(Option<u64>, i32)>,
}

/// Per-session map state.
#[derive(Debug, Default)]
struct MapLink {
    /// The version the server's mirror has (or will have once the delta in flight is applied);
    /// `None` before the first snapshot of the session.
    base: Option<u64>,
    need_snapshot: bool,
    in_flight: Option<u64>,
    next_seq: u64,
    /// When the delta in flight was sent, for the round-trip time.
    sent_at: Option<Timestamp>,
    rtt_ns: i64,
    /// Bytes sent and received over the last second: (stamp ns, bytes).
    up: VecDeque<(i64, u64)>,
    down: VecDeque<(i64, u64)>,
    /// A delta went since the last keyframe: a queued keyframe goes before the next delta.
    keyframe_owed: bool,
}

/// Bytes per second over the last second of `q` (older entries are dropped).
fn rate_1s(q: &mut VecDeque<(i64, u64)>, now: Timestamp) -> u64 {
    while q.front().is_some_and(|&(t, _)| now.ns - t > 1_000_000_000) {
        q.pop_front();
    }
    q.iter().map(|&(_, b)| b).sum()
}

enum End {
    Stopped,
    Lost(String),
    Refused(UplinkError),
}

struct Runner {
    config: UplinkConfig,
    map: SharedMap,
    clock: Arc<dyn Clock>,
    shared: Arc<Shared>,
    commands: mpsc::Sender<downlink::Body>,
    stop: watch::Receiver<bool>,
}

fn refused(status: &tonic::Status) -> Option<UplinkError> {
    use tonic::Code;
    matches!(
        status.code(),
        Code::Unauthenticated
            | Code::FailedPrecondition
            | Code::InvalidArgument
            | Code::PermissionDenied
    )
    .then(|| UplinkError::Refused {
        code: format!("{:?}", status.code()),
        message: status.message().to_owned(),
    })
}

fn command_id(b: &downlink::Body) -> Option<u64> {
    use downlink::Body as B;
    Some(match b {
        B::GoTo(c) => c.command_id,
        B::Scan(c) => c.command_id,
        B::Hold(c) => c.command_id,
        B::Resume(c) => c.command_id,
        B::Stop(c) => c.command_id,
        B::Land(c) => c.command_id,
        B::Estop(c) => c.command_id,
        B::Welcome(_) | B::MapAck(_) | B::Resync(_) => return None,
    })
}

impl Runner {
    async fn run(mut self) -> Result<(), UplinkError> {
        let mut backoff = self.config.backoff_min;
        let mut bucket = Bucket::new(self.config.budget, self.clock.now());
        loop {
            if *self.stop.borrow() {
                return Ok(());
            }
            let (end, welcomed) = self.session(&mut bucket).await;
            {
                let mut s = lock(&self.shared.stats);
                s.connected = false;
                if let End::Lost(e) = &end {
                    s.last_error = Some(e.clone());
                }
            }
            match end {
                End::Stopped => return Ok(()),
                End::Refused(e) => {
                    lock(&self.shared.stats).last_error = Some(e.to_string());
                    return Err(e);
                }
                End::Lost(_) => {}
            }
            if welcomed {
                backoff = self.config.backoff_min;
            }
            let mut stop = self.stop.clone();
            tokio::select! {
                () = tokio::time::sleep(backoff) => {}
                _ = stop.changed() => return Ok(()),
            }
            backoff = (backoff * 2).min(self.config.backoff_max);
        }
    }

    fn uplink(&self, seq: &mut u64, body: uplink::Body) -> Uplink {
        *seq += 1;
        Uplink {
            msg_seq: *seq,
            stamp: Some(self.clock.now()),
            body: Some(body),
        }
    }

    /// One session: dial, Hello, Welcome, then stream until it ends. Also whether it got as far
    /// as the Welcome.
    async fn session(&mut self, bucket: &mut Bucket) -> (End, bool) {
        let endpoint = match Endpoint::from_shared(format!("https://{}", self.config.address)) {
            Ok(e) => e,
            Err(e) => {
                return (
                    End::Refused(UplinkError::Config(format!("server address: {e}"))),
                    false,
                );
            }
        };
        #[allow(
            deprecated,
            reason = "ring is our provider (never aws-lc-rs); only its signature algorithms"
        )]
        let algs = rustls::crypto::ring::default_provider().signature_verification_algorithms;
        let verifier = Arc::new(PinnedCert {
            fingerprint: self.config.fingerprint,
            algs,
        });
        let tls = ClientTlsConfig::new().domain_name(self.config.server_name.clone());
        let endpoint = match endpoint
            .connect_timeout(self.config.connect_timeout)
            // A server gone without closing (link lost) ends the session within ~15 s.
            .http2_keep_alive_interval(Duration::from_secs(5))
            .keep_alive_timeout(Duration::from_secs(10))
            .keep_alive_while_idle(true)
            .tls_config_with_verifier(tls, verifier)
        {
            Ok(e) => e,
            Err(e) => {
                return (
                    End::Refused(UplinkError::Config(format!("TLS: {e}"))),
                    false,
                );
            }
        };
        let channel = tokio::select! {
            c = endpoint.connect() => match c {
                Ok(c) => c,
                Err(e) => {
                    let why = format!("connecting to {}: {}", self.config.address, error_chain(&e));
                    return (End::Lost(why), false);
                }
            },
            _ = self.stop.changed() => return (End::Stopped, false),
        };
        let mut client = LinkClient::new(channel)
            .max_decoding_message_size(wire::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(wire::MAX_MESSAGE_BYTES);
        let (tx, rx) = mpsc::channel::<Uplink>(4);
        let mut msg_seq = 0;
        let mut hello = self.config.hello.clone();
        hello.auth_token.clone_from(&self.config.token);
        let hello = self.uplink(&mut msg_seq, uplink::Body::Hello(hello));
        bucket.refill(self.clock.now());
        bucket.spend(hello.encoded_len());
        lock(&self.shared.stats).bytes_sent += hello.encoded_len() as u64;
        if tx.send(hello).await.is_err() {
            return (End::Lost("the uplink stream closed".into()), false);
        }
        let response = tokio::select! {
            r = client.session(ReceiverStream::new(rx)) => r,
            _ = self.stop.changed() => return (End::Stopped, false),
        };
        let mut inbound = match response {
            Ok(r) => r.into_inner(),
            Err(status) => {
                return match refused(&status) {
                    Some(e) => (End::Refused(e), false),
                    None => (
                        End::Lost(format!(
                            "session refused: {:?}: {}",
                            status.code(),
                            status.message()
                        )),
                        false,
                    ),
                };
            }
        };
        match inbound.message().await {
            Ok(Some(Downlink {
                body: Some(downlink::Body::Welcome(w)),
                ..
            })) => {
                if let Err(e) = wire::check_welcome(&w) {
                    return (
                        End::Refused(UplinkError::Refused {
                            code: "Welcome".into(),
                            message: e.to_string(),
                        }),
                        false,
                    );
                }
            }
            Ok(_) => {
                return (
                    End::Lost("the server's first message is not a Welcome".into()),
                    false,
                );
            }
            Err(status) => {
                return match refused(&status) {
                    Some(e) => (End::Refused(e), false),
                    None => (
                        End::Lost(format!("{:?}: {}", status.code(), status.message())),
                        false,
                    ),
                };
            }
        }
        {
            let mut s = lock(&self.shared.stats);
            s.connected = true;
            s.sessions += 1;
            s.last_error = None;
        }
        let mut link = MapLink {
            next_seq: 1,
            ..MapLink::default()
        };
        let mut last_state = StateSent::default();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let shared = self.shared.clone();
        loop {
            tokio::select! {
                m = inbound.message() => match m {
                    Ok(Some(d)) => self.on_downlink(d, &mut link, bucket, &mut msg_seq, &tx).await,
                    Ok(None) => return (End::Lost("the server closed the session".into()), true),
                    Err(status) => {
                        let why = format!("{:?}: {}", status.code(), status.message());
                        return (End::Lost(why), true);
                    }
                },
                _ = tick.tick() => {}
                () = shared.wake.notified() => {}
                _ = self.stop.changed() => return (End::Stopped, true),
            }
            if let Err(e) = self
                .pump(&mut link, bucket, &mut msg_seq, &mut last_state, &tx)
                .await
            {
                return (End::Lost(e), true);
            }
        }
    }

    async fn on_downlink(
        &self,
        d: Downlink,
        link: &mut MapLink,
        bucket: &mut Bucket,
        msg_seq: &mut u64,
        tx: &mpsc::Sender<Uplink>,
    ) {
        let now = self.clock.now();
        link.down.push_back((now.ns, d.encoded_len() as u64));
        rate_1s(&mut link.down, now);
        let Some(body) = d.body else { return };
        match body {
            downlink::Body::Welcome(_) => {}
            downlink::Body::MapAck(a) => {
                if link.in_flight.is_some_and(|s| a.acked_delta_seq >= s) {
                    link.in_flight = None;
                    if let Some(t) = link.sent_at.take() {
                        link.rtt_ns = now.ns.saturating_sub(t.ns);
                    }
                    lock(&self.shared.stats).acked_version = a.version;
                }
                let configured = self.config.budget.bytes_per_s;
                let server = a.uplink_budget_bytes_per_s;
                bucket.rate = match (configured, server) {
                    (0, s) => s,
                    (c, 0) => c,
                    (c, s) => c.min(s),
                };
            }
            downlink::Body::Resync(_) => {
                link.need_snapshot = true;
                lock(&self.shared.stats).resyncs += 1;
            }
            command => {
                lock(&self.shared.stats).commands_received += 1;
                let id = command_id(&command);
                if self.commands.try_send(command).is_err() {
                    let ack = CommandAck {
                        command_id: id.unwrap_or(0),
                        accepted: false,
                        reason: wire::AckReason::Unsafe.into(),
                        reason_text: "the robot's command queue is full".into(),
                    };
                    let msg = self.uplink(msg_seq, uplink::Body::CommandAck(ack));
                    bucket.spend(msg.encoded_len());
                    let _ = tx.send(msg).await;
                }
            }
        }
    }

    /// The next map delta to send, if one is due.
    fn next_delta(&self, link: &MapLink) -> Result<Option<MapDelta>, String> {
        if link.in_flight.is_some() {
            return Ok(None);
        }
        let map = self
            .map
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let delta = if link.need_snapshot {
            map.snapshot()
        } else {
            match link.base {
                Some(base) if map.version() > base => map.delta_since(base),
                _ => return Ok(None),
            }
        }
        .map_err(|e| format!("encoding the map delta: {e}"))?;
        drop(map);
        Ok(Some(delta.into_wire(link.next_seq)))
    }

    /// Sends what is due while the budget allows: acks, alerts, state, graph, then map deltas and
    /// keyframes taking turns (a scan view first), so neither starves the other when the map
    /// changes faster than the budget carries it (its changes wait in the map, nothing is lost).
    async fn pump(
        &self,
        link: &mut MapLink,
        bucket: &mut Bucket,
        msg_seq: &mut u64,
        last_state: &mut StateSent,
        tx: &mpsc::Sender<Uplink>,
    ) -> Result<(), String> {
        loop {
            let now = self.clock.now();
            bucket.refill(now);
            if !bucket.open() {
                return Ok(());
            }
            let body = {
                let mut q = lock(&self.shared.queues);
                // Every state_period, and at once when the action's progress changed (the server
                // takes a finished move from the state: it must not wait a period for it, nor
                // for ever when the clock stands still, as in lockstep).
                let state_due = last_state
                    .at
                    .is_none_or(|t| duration_between(t, now) >= self.config.state_period)
                    || q.state.as_ref().is_some_and(|st| {
                        last_state.action != Some((st.action_command_id, st.action_status))
                    });
                if let Some(a) = q.acks.pop_front() {
                    Some(uplink::Body::CommandAck(a))
                } else if let Some(a) = q.alerts.pop_front() {
                    Some(uplink::Body::Alert(a))
                } else if state_due && q.state.is_some() {
                    last_state.at = Some(now);
                    last_state.action = q
                        .state
                        .as_ref()
                        .map(|st| (st.action_command_id, st.action_status));
                    let queued: usize = q.keyframes.iter().map(prost::Message::encoded_len).sum();
                    let sessions = lock(&self.shared.stats).sessions;
                    let stats = wire::LinkStats {
                        rtt_ns: link.rtt_ns,
                        uplink_bytes_per_s: rate_1s(&mut link.up, now),
                        downlink_bytes_per_s: rate_1s(&mut link.down, now),
                        queued_bytes: queued as u64,
                        reconnect_count: sessions.saturating_sub(1),
                    };
                    q.state.take().map(|mut st| {
                        st.link = Some(stats);
                        uplink::Body::State(st)
                    })
                } else if let Some(g) = q.topo.take() {
                    Some(uplink::Body::TopoGraph(g))
                } else if link.keyframe_owed
                    || q.keyframes.iter().any(|k| k.scan_angle_index.is_some())
                {
                    let first = q
                        .keyframes
                        .iter()
                        .position(|k| k.scan_angle_index.is_some())
                        .unwrap_or(0);
                    q.keyframes.remove(first).map(|k| {
                        link.keyframe_owed = false;
                        uplink::Body::Keyframe(k)
                    })
                } else {
                    None
                }
            };
            let body = match body {
                Some(b) => b,
                None => match self.next_delta(link)? {
                    Some(d) => {
                        link.in_flight = Some(d.delta_seq);
                        link.sent_at = Some(now);
                        link.next_seq += 1;
                        link.base = Some(d.version);
                        link.keyframe_owed = true;
                        let mut s = lock(&self.shared.stats);
                        s.deltas_sent += 1;
                        if d.full {
                            link.need_snapshot = false;
                            s.snapshots_sent += 1;
                        }
                        s.largest_delta_bytes = s.largest_delta_bytes.max(d.encoded_len() as u64);
                        uplink::Body::MapDelta(d)
                    }
                    None => match lock(&self.shared.queues).keyframes.pop_front() {
                        Some(k) => {
                            link.keyframe_owed = false;
                            uplink::Body::Keyframe(k)
                        }
                        None => return Ok(()),
                    },
                },
            };
            let msg = self.uplink(msg_seq, body);
            let len = msg.encoded_len();
            link.up.push_back((now.ns, len as u64));
            rate_1s(&mut link.up, now);
            bucket.spend(len);
            lock(&self.shared.stats).bytes_sent += len as u64;
            tx.send(msg)
                .await
                .map_err(|_| "the uplink stream closed".to_owned())?;
        }
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        src = inner.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprints_parse_with_or_without_colons() {
        let hex64 = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
        let a = parse_fingerprint(hex64).expect("plain");
        assert_eq!(a[1], 0x11);
        assert_eq!(a[31], 0xff);
        let colons: Vec<String> = a.iter().map(|b| format!("{b:02X}")).collect();
        assert_eq!(parse_fingerprint(&colons.join(":")).expect("colons"), a);
        assert!(parse_fingerprint(&hex64[..62]).is_err());
        assert!(parse_fingerprint(&hex64.replace('0', "g")).is_err());
    }

    #[test]
    fn the_bucket_lets_one_message_into_debt_then_waits_for_the_rate() {
        let t0 = Timestamp::from_ns(0);
        let mut b = Bucket::new(
            Budget {
                bytes_per_s: 1000,
                burst_bytes: 100,
            },
            t0,
        );
        assert!(b.open());
        b.spend(600); // one large message: tokens 100 → −500
        assert!(!b.open());
        b.refill(Timestamp::from_ns(400_000_000)); // +400
        assert!(!b.open());
        b.refill(Timestamp::from_ns(500_000_000)); // +100 → 0
        assert!(b.open());
        // A long quiet time refills to the burst only.
        b.refill(Timestamp::from_ns(60_000_000_000));
        b.spend(100);
        assert!(b.open());
        b.spend(1);
        assert!(!b.open());
        // No limit.
        let mut free = Bucket::new(Budget::default(), t0);
        free.rate = 0;
        free.spend(1 << 30);
        assert!(free.open());
    }

    #[test]
    fn queues_drop_the_oldest() {
        let mut q = VecDeque::new();
        assert!(!push_bounded(&mut q, 2, 1));
        assert!(!push_bounded(&mut q, 2, 2));
        assert!(push_bounded(&mut q, 2, 3));
        assert_eq!(q, [2, 3]);
    }

    #[test]
    fn a_full_keyframe_queue_drops_the_oldest_that_is_not_a_scan_view() {
        let kf = |id: u64, scan: Option<u32>| Keyframe {
            keyframe_id: id,
            scan_angle_index: scan,
            ..Keyframe::default()
        };
        let ids = |q: &VecDeque<Keyframe>| q.iter().map(|k| k.keyframe_id).collect::<Vec<_>>();
        let mut q = VecDeque::new();
        assert!(!push_keyframe_bounded(&mut q, 3, kf(1, Some(0))));
        assert!(!push_keyframe_bounded(&mut q, 3, kf(2, None)));
        assert!(!push_keyframe_bounded(&mut q, 3, kf(3, Some(1))));
        assert!(push_keyframe_bounded(&mut q, 3, kf(4, None)));
        assert_eq!(ids(&q), [1, 3, 4]);
        assert!(push_keyframe_bounded(&mut q, 3, kf(5, Some(2))));
        assert_eq!(ids(&q), [1, 3, 5]);
        // All scan views: the oldest goes.
        assert!(push_keyframe_bounded(&mut q, 3, kf(6, Some(3))));
        assert_eq!(ids(&q), [3, 5, 6]);
    }

    #[test]
    fn server_config_needs_a_pin_and_a_token() {
        let server = crate::config::Server {
            token_env: "GTA_UPLINK_TEST_TOKEN_UNSET".into(),
            ..crate::config::Server::default()
        };
        let err = UplinkConfig::from_server_config(&server, Hello::default()).unwrap_err();
        assert!(err.to_string().contains("pin the server"), "{err}");
        let server = crate::config::Server {
            fingerprint: Some("ab".repeat(32)),
            ..server
        };
        let err = UplinkConfig::from_server_config(&server, Hello::default()).unwrap_err();
        assert!(
            err.to_string().contains("GTA_UPLINK_TEST_TOKEN_UNSET"),
            "{err}"
        );
    }
}
