//! A small blocking HTTP/1.1 client for the operator API of `gta-offboard` on 127.0.0.1: JSON
//! requests with a bearer token, one connection per request (`Connection: close`), bodies by
//! `Content-Length`, chunked, or until the server closes.

use std::fmt::Write as _;
use std::io::{self, BufReader, Read as _, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Largest response body accepted.
pub const MAX_BODY: usize = 64 << 20;

/// Why a request failed.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// Connecting, writing or reading failed.
    #[error("{method} {path} on {addr}: {source}")]
    Io {
        /// The method.
        method: String,
        /// The path.
        path: String,
        /// The server.
        addr: SocketAddr,
        /// What went wrong.
        #[source]
        source: io::Error,
    },
    /// The response was not HTTP/1.x as this client reads it.
    #[error("{method} {path}: malformed response: {why}")]
    Malformed {
        /// The method.
        method: String,
        /// The path.
        path: String,
        /// What was wrong.
        why: String,
    },
}

/// A response.
#[derive(Debug, Clone)]
pub struct Response {
    /// The status code.
    pub status: u16,
    /// The `Content-Type`, if any.
    pub content_type: Option<String>,
    /// The body.
    pub body: Vec<u8>,
}

impl Response {
    /// The body as JSON.
    pub fn json(&self) -> Result<serde_json::Value, serde_json::Error> {
        serde_json::from_slice(&self.body)
    }

    /// The body as (lossy) text, for error messages.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// An operator API endpoint.
#[derive(Debug, Clone)]
pub struct Client {
    addr: SocketAddr,
    token: String,
    timeout: Duration,
}

impl Client {
    /// A client of the server at `addr` that sends `token` as its bearer token.
    pub fn new(addr: SocketAddr, token: impl Into<String>, timeout: Duration) -> Self {
        Self {
            addr,
            token: token.into(),
            timeout,
        }
    }

    /// `GET path`.
    pub fn get(&self, path: &str) -> Result<Response, HttpError> {
        self.request("GET", path, None)
    }

    /// `POST path` with a JSON body.
    pub fn post(&self, path: &str, body: &serde_json::Value) -> Result<Response, HttpError> {
        self.request("POST", path, Some(body))
    }

    /// One request.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        body: Option<&serde_json::Value>,
    ) -> Result<Response, HttpError> {
        let io_err = |source| HttpError::Io {
            method: method.to_owned(),
            path: path.to_owned(),
            addr: self.addr,
            source,
        };
        let stream = TcpStream::connect_timeout(&self.addr, self.timeout).map_err(io_err)?;
        stream
            .set_read_timeout(Some(self.timeout))
            .map_err(io_err)?;
        stream
            .set_write_timeout(Some(self.timeout))
            .map_err(io_err)?;
        let payload = body.map(serde_json::Value::to_string).unwrap_or_default();
        let mut head = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {}\r\n\
             Accept: */*\r\nConnection: close\r\n",
            self.addr, self.token
        );
        if body.is_some() {
            head.push_str("Content-Type: application/json\r\n");
        }
        let _ = write!(head, "Content-Length: {}\r\n\r\n", payload.len());
        let mut w = &stream;
        w.write_all(head.as_bytes()).map_err(io_err)?;
        w.write_all(payload.as_bytes()).map_err(io_err)?;
        w.flush().map_err(io_err)?;
        read_response(BufReader::new(&stream)).map_err(|e| match e {
            ReadError::Io(source) => io_err(source),
            ReadError::Malformed(why) => HttpError::Malformed {
                method: method.to_owned(),
                path: path.to_owned(),
                why,
            },
        })
    }
}

#[derive(Debug)]
enum ReadError {
    Io(io::Error),
    Malformed(String),
}

impl From<io::Error> for ReadError {
    fn from(e: io::Error) -> Self {
        Self::Io(e)
    }
}

fn read_response(mut r: impl io::BufRead) -> Result<Response, ReadError> {
    let bad = |why: String| ReadError::Malformed(why);
    let mut line = String::new();
    r.read_line(&mut line)?;
    let mut words = line.split_whitespace();
    let version = words.next().unwrap_or_default();
    if !version.starts_with("HTTP/1.") {
        return Err(bad(format!("status line {:?}", line.trim_end())));
    }
    let status: u16 = words
        .next()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| bad(format!("status line {:?}", line.trim_end())))?;
    let (mut length, mut chunked, mut content_type) = (None, false, None);
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            return Err(bad("the headers end early".into()));
        }
        let h = line.trim_end();
        if h.is_empty() {
            break;
        }
        let Some((name, value)) = h.split_once(':') else {
            return Err(bad(format!("header {h:?}")));
        };
        let value = value.trim();
        match name.to_ascii_lowercase().as_str() {
            "content-length" => {
                let n: usize = value
                    .parse()
                    .map_err(|_| bad(format!("Content-Length {value:?}")))?;
                if n > MAX_BODY {
                    return Err(bad(format!("a body of {n} bytes (limit {MAX_BODY})")));
                }
                length = Some(n);
            }
            "transfer-encoding" => chunked = value.eq_ignore_ascii_case("chunked"),
            "content-type" => content_type = Some(value.to_owned()),
            _ => {}
        }
    }
    let body = if chunked {
        read_chunked(&mut r)?
    } else if let Some(n) = length {
        let mut body = vec![0; n];
        r.read_exact(&mut body)?;
        body
    } else {
        let mut body = Vec::new();
        r.take(MAX_BODY as u64 + 1).read_to_end(&mut body)?;
        if body.len() > MAX_BODY {
            return Err(bad(format!("a body over {MAX_BODY} bytes")));
        }
        body
    };
    Ok(Response {
        status,
        content_type,
        body,
    })
}

fn read_chunked(r: &mut impl io::BufRead) -> Result<Vec<u8>, ReadError> {
    let mut body = Vec::new();
    let mut line = String::new();
    loop {
        line.clear();
        r.read_line(&mut line)?;
        let size_text = line.trim_end().split(';').next().unwrap_or_default();
        let size = usize::from_str_radix(size_text, 16)
            .map_err(|_| ReadError::Malformed(format!("chunk size {size_text:?}")))?;
        if size == 0 {
            // trailers, up to the blank line
            loop {
                line.clear();
                if r.read_line(&mut line)? == 0 || line.trim_end().is_empty() {
                    return Ok(body);
                }
            }
        }
        if body.len() + size > MAX_BODY {
            return Err(ReadError::Malformed(format!(
                "a body over {MAX_BODY} bytes"
            )));
        }
        let start = body.len();
        body.resize(start + size, 0);
        r.read_exact(&mut body[start..])?;
        line.clear();
        r.read_line(&mut line)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Response, ReadError> {
        read_response(text.as_bytes())
    }

    #[test]
    fn reads_length_chunked_and_close_delimited_bodies() {
        let r = parse("HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 7\r\n\r\n{\"a\":1}")
        .unwrap();
        assert_eq!((r.status, r.json().unwrap()["a"].as_i64()), (200, Some(1)));
        assert_eq!(r.content_type.as_deref(), Some("application/json"));

        let r = parse("HTTP/1.1 401 Unauthorized\r\nTransfer-Encoding: chunked\r\n\r\n4\r\nnope\r\n3;x=y\r\n!!!\r\n0\r\n\r\n")
        .unwrap();
        assert_eq!((r.status, r.text().as_str()), (401, "nope!!!"));

        let r = parse("HTTP/1.0 404 Not Found\r\n\r\nno such robot").unwrap();
        assert_eq!((r.status, r.text().as_str()), (404, "no such robot"));
    }

    #[test]
    fn refuses_what_is_not_http() {
        for text in [
            "SSH-2.0-OpenSSH\r\n",
            "HTTP/1.1 abc OK\r\n\r\n",
            "HTTP/1.1 200 OK\r\nbroken header\r\n\r\n",
            "HTTP/1.1 200 OK\r\ncontent-length: 99999999999\r\n\r\n",
            "HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
            "HTTP/1.1 200 OK\r\ncontent-length: 1",
        ] {
            assert!(
                matches!(parse(text), Err(ReadError::Malformed(_))),
                "{text:?}"
            );
        }
    }
}
