//! A loopback OpenAI-compatible Chat Completions server for tests (not part of the product).
//!
//! It listens on `127.0.0.1:0`, speaks plain HTTP/1.1 (keep-alive) and serves
//! `POST …/chat/completions` from a script of [`Reply`]s, or from a handler once the script is
//! empty (issue 6 plugs the oracle in there). Every request it gets is kept ([`Received`]) so a
//! test can assert on the wire: the model, the data URLs, the `response_format`, the bearer
//! token. The HTTP side is written by hand so faults can be exact: a status with
//! `Retry-After`, a reply slower than the client's timeout, a body cut short, a hang-up.

use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use gta_proto::clock::{Clock, SystemClock};
use gta_proto::wire::Timestamp;
use serde_json::{Value, json};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// The largest request accepted (a step's PNGs are a few hundred kB).
const MAX_REQUEST_BYTES: usize = 64 << 20;

/// What the server answers to one request.
#[derive(Debug, Clone)]
pub enum Reply {
    /// 200 with a chat completion whose message content is this text.
    Text(String),
    /// This status and raw body (`application/json`), for bodies that are not completions.
    Raw(u16, String),
    /// An error status with an OpenAI-style error body, and a `Retry-After` header (seconds)
    /// where given.
    Status(u16, Option<u64>),
    /// Waits this long, then answers like [`Reply::Text`].
    Slow(Duration, String),
    /// A 200 whose headers promise a longer body than is sent before the connection closes.
    Truncated,
    /// Closes the connection without answering.
    Hangup,
}

/// One request the server got.
#[derive(Debug, Clone)]
pub struct Received {
    /// When it had been read in full (the server's [`SystemClock`]).
    pub at: Timestamp,
    /// The request target (`/v1/chat/completions`).
    pub path: String,
    /// The `Authorization` header.
    pub authorization: Option<String>,
    /// The body as JSON (`Null` if it is not JSON).
    pub body: Value,
}

impl Received {
    /// The `image_url` URLs of the last message, in order.
    pub fn image_urls(&self) -> Vec<String> {
        let Some(messages) = self.body["messages"].as_array() else {
            return Vec::new();
        };
        messages
            .iter()
            .flat_map(|m| m["content"].as_array().cloned().unwrap_or_default())
            .filter(|p| p["type"] == "image_url")
            .filter_map(|p| p["image_url"]["url"].as_str().map(str::to_owned))
            .collect()
    }

    /// The concatenated text parts of every message.
    pub fn text(&self) -> String {
        let mut out = String::new();
        for m in self.body["messages"].as_array().into_iter().flatten() {
            match &m["content"] {
                Value::String(s) => out.push_str(s),
                Value::Array(parts) => {
                    for p in parts {
                        if let Some(t) = p["text"].as_str() {
                            out.push_str(t);
                        }
                    }
                }
                _ => {}
            }
            out.push('\n');
        }
        out
    }
}

/// Answers requests once the script is empty.
pub type Handler = Arc<dyn Fn(&Received) -> Reply + Send + Sync>;

struct State {
    token: Option<String>,
    clock: SystemClock,
    script: Mutex<VecDeque<Reply>>,
    handler: Mutex<Option<Handler>>,
    received: Mutex<Vec<Received>>,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
    served: AtomicUsize,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The running server; dropping it stops it.
pub struct OpenAiServer {
    addr: SocketAddr,
    tls: bool,
    state: Arc<State>,
    task: JoinHandle<()>,
}

impl std::fmt::Debug for OpenAiServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiServer")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl OpenAiServer {
    /// Starts a plain-HTTP server on `127.0.0.1:0`; with `token`, a request without
    /// `Authorization: Bearer {token}` gets 401.
    pub async fn start(token: Option<&str>) -> io::Result<Self> {
        Self::start_inner(token, None).await
    }

    /// Like [`Self::start`] but over TLS (rustls with ring) with a fresh self-signed
    /// certificate for `127.0.0.1` and `localhost`; returns the certificate's PEM, for the
    /// client's `ca_file`.
    pub async fn start_tls(token: Option<&str>) -> io::Result<(Self, String)> {
        use rustls::pki_types::pem::PemObject as _;
        use rustls::pki_types::{CertificateDer, PrivateKeyDer};
        let creds = gta_offboard::link::ServerCredentials::generate_localhost()
            .map_err(io::Error::other)?;
        let cert =
            CertificateDer::from_pem_slice(creds.cert_pem.as_bytes()).map_err(io::Error::other)?;
        let key =
            PrivateKeyDer::from_pem_slice(creds.key_pem.as_bytes()).map_err(io::Error::other)?;
        #[allow(
            deprecated,
            reason = "ring is the provider of gta (never aws-lc-rs); a loopback test server"
        )]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let mut config = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .map_err(io::Error::other)?
            .with_no_client_auth()
            .with_single_cert(vec![cert], key)
            .map_err(io::Error::other)?;
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
        let server = Self::start_inner(token, Some(acceptor)).await?;
        Ok((server, creds.cert_pem))
    }

    async fn start_inner(
        token: Option<&str>,
        tls: Option<tokio_rustls::TlsAcceptor>,
    ) -> io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let state = Arc::new(State {
            token: token.map(str::to_owned),
            clock: SystemClock::new(),
            script: Mutex::new(VecDeque::new()),
            handler: Mutex::new(None),
            received: Mutex::new(Vec::new()),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            served: AtomicUsize::new(0),
        });
        let st = Arc::clone(&state);
        let is_tls = tls.is_some();
        let task = tokio::spawn(async move {
            while let Ok((stream, _)) = listener.accept().await {
                let st = Arc::clone(&st);
                let tls = tls.clone();
                tokio::spawn(async move {
                    // A client hanging up mid-request, or refusing the certificate, is normal
                    // here.
                    match tls {
                        None => {
                            let _ = serve_connection(stream, &st).await;
                        }
                        Some(acceptor) => {
                            if let Ok(s) = acceptor.accept(stream).await {
                                let _ = serve_connection(s, &st).await;
                            }
                        }
                    }
                });
            }
        });
        Ok(Self {
            addr,
            tls: is_tls,
            state,
            task,
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The base URL for a client config (`http://127.0.0.1:PORT/v1`, or `https://…`).
    pub fn base_url(&self) -> String {
        let scheme = if self.tls { "https" } else { "http" };
        format!("{scheme}://{}/v1", self.addr)
    }

    /// Appends replies to the script.
    pub fn push(&self, replies: impl IntoIterator<Item = Reply>) {
        lock(&self.state.script).extend(replies);
    }

    /// Answers with `f` whenever the script is empty.
    pub fn set_handler(&self, f: impl Fn(&Received) -> Reply + Send + Sync + 'static) {
        *lock(&self.state.handler) = Some(Arc::new(f));
    }

    /// Every request so far, in arrival order.
    pub fn received(&self) -> Vec<Received> {
        lock(&self.state.received).clone()
    }

    /// The most requests that were being answered at once.
    pub fn max_in_flight(&self) -> usize {
        self.state.max_in_flight.load(Ordering::SeqCst)
    }

    /// Scripted replies not used yet.
    pub fn script_left(&self) -> usize {
        lock(&self.state.script).len()
    }
}

impl Drop for OpenAiServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// A chat completion body answering `model` with `text`; usage is counted from the sizes so it
/// is deterministic.
pub fn completion_body(id: usize, model: &str, text: &str, prompt_bytes: usize) -> Value {
    json!({
        "id": format!("chatcmpl-test-{id}"),
        "object": "chat.completion",
        "created": 0,
        "model": model,
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": text},
            "finish_reason": "stop",
        }],
        "usage": {
            "prompt_tokens": prompt_bytes / 4,
            "completion_tokens": text.len() / 4 + 1,
            "total_tokens": prompt_bytes / 4 + text.len() / 4 + 1,
        },
    })
}

struct Request {
    method: String,
    path: String,
    authorization: Option<String>,
    body: Vec<u8>,
}

/// Reads one request; `None` at a clean end of the connection.
async fn read_request<S: AsyncRead + Unpin>(
    stream: &mut S,
    buf: &mut Vec<u8>,
) -> io::Result<Option<Request>> {
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i;
        }
        if buf.len() > 64 * 1024 {
            return Err(io::Error::other("request head too long"));
        }
        let mut chunk = [0u8; 8192];
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Ok(None);
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let mut lines = head.split("\r\n");
    let mut first = lines.next().unwrap_or_default().split_whitespace();
    let method = first.next().unwrap_or_default().to_owned();
    let path = first.next().unwrap_or_default().to_owned();
    let mut length = 0usize;
    let mut authorization = None;
    for line in lines {
        let Some((name, value)) = line.split_once(':') else {
            continue;
        };
        let value = value.trim();
        match name.trim().to_ascii_lowercase().as_str() {
            "content-length" => {
                length = value
                    .parse()
                    .map_err(|_| io::Error::other("bad Content-Length"))?;
            }
            "authorization" => authorization = Some(value.to_owned()),
            "transfer-encoding" => {
                return Err(io::Error::other("chunked request bodies are not supported"));
            }
            _ => {}
        }
    }
    if length > MAX_REQUEST_BYTES {
        return Err(io::Error::other("request too large"));
    }
    let body_start = head_end + 4;
    while buf.len() < body_start + length {
        let mut chunk = vec![0u8; (body_start + length - buf.len()).min(1 << 16)];
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(io::Error::other("connection closed inside the body"));
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    let body = buf[body_start..body_start + length].to_vec();
    buf.drain(..body_start + length);
    Ok(Some(Request {
        method,
        path,
        authorization,
        body,
    }))
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        408 => "Request Timeout",
        429 => "Too Many Requests",
        500 => "Internal Server Error",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        504 => "Gateway Timeout",
        _ => "Status",
    }
}

async fn write_response<S: AsyncWrite + Unpin>(
    stream: &mut S,
    status: u16,
    extra_headers: &str,
    body: &[u8],
) -> io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status} {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\
         Connection: keep-alive\r\n{extra_headers}\r\n",
        reason(status),
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body).await?;
    stream.flush().await
}

fn error_body(message: &str, kind: &str) -> Vec<u8> {
    json!({"error": {"message": message, "type": kind, "param": null, "code": null}})
        .to_string()
        .into_bytes()
}

struct InFlight<'a>(&'a State);

impl<'a> InFlight<'a> {
    fn enter(s: &'a State) -> Self {
        let now = s.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
        s.max_in_flight.fetch_max(now, Ordering::SeqCst);
        Self(s)
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn serve_connection<S: AsyncRead + AsyncWrite + Unpin>(
    mut stream: S,
    st: &State,
) -> io::Result<()> {
    let mut buf = Vec::new();
    while let Some(req) = read_request(&mut stream, &mut buf).await? {
        let _guard = InFlight::enter(st);
        let body: Value = serde_json::from_slice(&req.body).unwrap_or(Value::Null);
        let received = Received {
            at: st.clock.now(),
            path: req.path.clone(),
            authorization: req.authorization.clone(),
            body,
        };
        lock(&st.received).push(received.clone());
        if req.method != "POST" || !req.path.ends_with("/chat/completions") {
            let msg = format!("test server: no route {} {}", req.method, req.path);
            write_response(&mut stream, 404, "", &error_body(&msg, "not_found")).await?;
            continue;
        }
        if let Some(token) = &st.token
            && req.authorization.as_deref() != Some(&format!("Bearer {token}"))
        {
            let msg = "Incorrect API key provided. You can find your API key in your account.";
            write_response(
                &mut stream,
                401,
                "",
                &error_body(msg, "invalid_request_error"),
            )
            .await?;
            continue;
        }
        let scripted = lock(&st.script).pop_front();
        let reply = if let Some(r) = scripted {
            r
        } else {
            let handler = lock(&st.handler).clone();
            handler.map_or_else(
                || {
                    let body = error_body(
                        "test server: no scripted reply left and no handler",
                        "invalid_request_error",
                    );
                    Reply::Raw(400, String::from_utf8_lossy(&body).into_owned())
                },
                |h| h(&received),
            )
        };
        let id = st.served.fetch_add(1, Ordering::SeqCst);
        let model = received.body["model"].as_str().unwrap_or("test-model");
        let completion = |text: &str| completion_body(id, model, text, req.body.len()).to_string();
        match reply {
            Reply::Text(t) => {
                write_response(&mut stream, 200, "", completion(&t).as_bytes()).await?;
            }
            Reply::Raw(status, b) => {
                write_response(&mut stream, status, "", b.as_bytes()).await?;
            }
            Reply::Status(status, retry_after) => {
                let headers =
                    retry_after.map_or_else(String::new, |s| format!("Retry-After: {s}\r\n"));
                let msg = format!("test server: scripted {status} {}", reason(status));
                write_response(
                    &mut stream,
                    status,
                    &headers,
                    &error_body(&msg, "server_error"),
                )
                .await?;
            }
            Reply::Slow(d, t) => {
                tokio::time::sleep(d).await;
                write_response(&mut stream, 200, "", completion(&t).as_bytes()).await?;
            }
            Reply::Truncated => {
                let full = completion("{\"reasoning\": \"cut short\"}");
                let head = format!(
                    "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\
                     \r\n",
                    full.len()
                );
                stream.write_all(head.as_bytes()).await?;
                stream.write_all(&full.as_bytes()[..full.len() / 2]).await?;
                stream.flush().await?;
                stream.shutdown().await?;
                return Ok(());
            }
            Reply::Hangup => {
                stream.shutdown().await?;
                return Ok(());
            }
        }
    }
    Ok(())
}
