//! The operator web console (issue 7): one page of plain HTML, CSS and JavaScript embedded in
//! the binary, served at `/` by the same axum server as the [operator API](crate::operator),
//! and a Server-Sent Events stream of each robot's live state.
//!
//! | method and path | answer |
//! |---|---|
//! | `GET /` | the page (`text/html`); it asks for the operator token and keeps it in `sessionStorage` |
//! | `GET /console.js`, `GET /console.css` | its script and style |
//! | `GET /api/robots/{id}/events` | `text/event-stream`: an `event: state` with the JSON of `GET /api/robots/{id}/state` whenever it changes, and an `event: heartbeat` (`{"seq": n}`) every second; the token as `Authorization: Bearer TOKEN` or, for `EventSource`, which cannot set headers, `?token=TOKEN` (401 JSON error when missing or wrong, 404 for a robot the server has never seen) |
//!
//! The stream reads the state through the API router itself (an in-process request), so it
//! always carries exactly what `GET .../state` answers.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, Request, StatusCode, Uri, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde_json::json;
use tokio_stream::wrappers::ReceiverStream;
use tower::ServiceExt;

const INDEX_HTML: &str = include_str!("index.html");
const CONSOLE_JS: &str = include_str!("console.js");
const CONSOLE_CSS: &str = include_str!("console.css");

/// How often the stream reads the state.
const POLL: Duration = Duration::from_millis(200);
/// How often it sends a heartbeat (the page calls its data stale after 3 s of silence).
const HEARTBEAT: Duration = Duration::from_secs(1);
/// The largest state JSON the stream forwards.
const MAX_STATE_BYTES: usize = 4 << 20;

#[derive(Clone)]
struct ConsoleState {
    api: Router,
    token: Arc<str>,
}

/// `api` with the console's routes merged in: the page at `/`, its assets, and the live
/// stream at `/api/robots/{id}/events` (which reads `api` with `token`).
pub fn with_console(api: Router, token: &str) -> Router {
    let state = ConsoleState {
        api: api.clone(),
        token: Arc::from(token),
    };
    let console = Router::new()
        .route("/", get(index))
        .route("/console.js", get(script))
        .route("/console.css", get(style))
        .route("/api/robots/{id}/events", get(events))
        .with_state(state);
    api.merge(console)
}

async fn index() -> Response {
    ([(header::CACHE_CONTROL, "no-store")], Html(INDEX_HTML)).into_response()
}

async fn script() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        CONSOLE_JS,
    )
        .into_response()
}

async fn style() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/css; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        CONSOLE_CSS,
    )
        .into_response()
}

fn error(status: StatusCode, text: &str) -> Response {
    (status, axum::Json(json!({ "error": text }))).into_response()
}

/// `%41` → `A`, `+` → space; malformed escapes stay as they are.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = s
                    .get(i + 1..i + 3)
                    .and_then(|h| u8::from_str_radix(h, 16).ok());
                if let Some(v) = hex {
                    out.push(v);
                    i += 3;
                    continue;
                }
                out.push(b'%');
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The token a request carries: `Authorization: Bearer` first, else `?token=`.
fn given_token(headers: &HeaderMap, uri: &Uri) -> Option<String> {
    if let Some(t) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    {
        return Some(t.trim().to_owned());
    }
    uri.query()?
        .split('&')
        .find_map(|kv| kv.strip_prefix("token="))
        .map(percent_decode)
}

/// Constant-time in the token's content (as the API's own check).
fn token_ok(given: &str, token: &str) -> bool {
    let (a, b) = (given.as_bytes(), token.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `GET /api/robots/{id}/state` through the API router: `(status, body)`.
async fn read_state(s: &ConsoleState, id: &str) -> (StatusCode, axum::body::Bytes) {
    let req = Request::get(format!("/api/robots/{id}/state"))
        .header(header::AUTHORIZATION, format!("Bearer {}", s.token))
        .body(Body::empty());
    let Ok(req) = req else {
        return (StatusCode::BAD_REQUEST, axum::body::Bytes::new());
    };
    let Ok(resp) = s.api.clone().oneshot(req).await;
    let status = resp.status();
    let body = axum::body::to_bytes(resp.into_body(), MAX_STATE_BYTES)
        .await
        .unwrap_or_default();
    (status, body)
}

async fn events(
    State(s): State<ConsoleState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    uri: Uri,
) -> Response {
    let Some(given) = given_token(&headers, &uri) else {
        return error(
            StatusCode::UNAUTHORIZED,
            "missing Authorization: Bearer token (or ?token=)",
        );
    };
    if !token_ok(&given, &s.token) {
        return error(StatusCode::UNAUTHORIZED, "the operator token is not valid");
    }
    let (status, first) = read_state(&s, &id).await;
    if status != StatusCode::OK {
        return (status, [(header::CONTENT_TYPE, "application/json")], first).into_response();
    }
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(8);
    tokio::spawn(async move {
        let mut last = first.clone();
        if tx
            .send(Ok(Event::default()
                .event("state")
                .data(String::from_utf8_lossy(&first))))
            .await
            .is_err()
        {
            return;
        }
        let mut poll = tokio::time::interval(POLL);
        let mut beat = tokio::time::interval(HEARTBEAT);
        let mut seq = 0u64;
        loop {
            let event = tokio::select! {
                _ = poll.tick() => {
                    let (status, body) = read_state(&s, &id).await;
                    if status == StatusCode::OK {
                        if body == last {
                            continue;
                        }
                        last = body.clone();
                        Event::default().event("state").data(String::from_utf8_lossy(&body))
                    } else {
                        Event::default().event("fault").data(String::from_utf8_lossy(&body))
                    }
                }
                _ = beat.tick() => {
                    seq += 1;
                    Event::default().event("heartbeat").data(json!({ "seq": seq }).to_string())
                }
                () = tx.closed() => return,
            };
            if tx.send(Ok(event)).await.is_err() {
                return;
            }
        }
    });
    Sse::new(ReceiverStream::new(rx))
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_tokens_are_percent_decoded() {
        assert_eq!(percent_decode("a%2Bb+c%3d"), "a+b c=");
        assert_eq!(percent_decode("100%"), "100%");
        assert_eq!(percent_decode("%zz%4"), "%zz%4");
        let uri: Uri = "/api/robots/r1/events?x=1&token=s%2Fecret"
            .parse()
            .expect("uri");
        assert_eq!(
            given_token(&HeaderMap::new(), &uri).as_deref(),
            Some("s/ecret")
        );
        assert!(token_ok("abc", "abc"));
        assert!(!token_ok("abd", "abc"));
        assert!(!token_ok("ab", "abc"));
    }
}
