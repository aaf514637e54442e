//! The server's TLS credentials and the robots' tokens (DESIGN §8).
//!
//! - [`ServerCredentials::generate`]: a self-signed certificate (ECDSA P-256, by rcgen with
//!   ring) for `localhost` and `127.0.0.1` (or the names given), with its SHA-256 fingerprint,
//!   which robots pin.
//! - [`generate_token`]: a robot's secret token, 32 random bytes from the OS as hex. Tokens are
//!   secrets: never logged ([`TokenStore`]'s `Debug` shows robot ids only).
//! - [`write_secret`]: files created with mode 0600 (the key and tokens; the certificate is public
//!   but written the same way).

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write;
use std::path::Path;

/// Errors making or storing credentials.
#[derive(Debug, thiserror::Error)]
pub enum CredentialsError {
    /// rcgen could not make the certificate.
    #[error("generating the self-signed certificate failed: {0}")]
    Generate(#[from] rcgen::Error),
    /// The OS random source failed.
    #[error("the OS random number generator failed")]
    Random,
    /// A PEM file holds no certificate.
    #[error("no PEM certificate found")]
    NoCertificate,
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        source: std::io::Error,
    },
}

/// The server's TLS identity.
#[derive(Clone)]
pub struct ServerCredentials {
    /// The certificate, PEM.
    pub cert_pem: String,
    /// The private key, PEM (PKCS#8). Secret.
    pub key_pem: String,
    /// SHA-256 of the certificate's DER, lowercase hex (64 characters): what robots pin.
    pub fingerprint: String,
}

impl fmt::Debug for ServerCredentials {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerCredentials")
            .field("fingerprint", &self.fingerprint)
            .field("key_pem", &"<redacted>")
            .finish_non_exhaustive()
    }
}

impl ServerCredentials {
    /// A fresh self-signed certificate for `localhost` and `127.0.0.1`.
    pub fn generate_localhost() -> Result<Self, CredentialsError> {
        Self::generate(&["localhost", "127.0.0.1"])
    }

    /// A fresh self-signed certificate whose subject alternative names are `names` (DNS names or
    /// IP addresses).
    pub fn generate(names: &[&str]) -> Result<Self, CredentialsError> {
        let names: Vec<String> = names.iter().map(|&n| n.to_owned()).collect();
        let key = rcgen::KeyPair::generate()?;
        let mut params = rcgen::CertificateParams::new(names)?;
        params.distinguished_name = rcgen::DistinguishedName::new();
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, "gta-offboard");
        params.extended_key_usages = vec![rcgen::ExtendedKeyUsagePurpose::ServerAuth];
        let cert = params.self_signed(&key)?;
        Ok(Self {
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
            fingerprint: fingerprint_of_der(cert.der()),
        })
    }

    /// Writes `server.crt` and `server.key` (both mode 0600) into `dir`.
    pub fn write_to(&self, dir: &Path) -> Result<(), CredentialsError> {
        write_secret(&dir.join("server.crt"), self.cert_pem.as_bytes())?;
        write_secret(&dir.join("server.key"), self.key_pem.as_bytes())
    }

    /// Reads `server.crt` and `server.key` from `dir`.
    pub fn read_from(dir: &Path) -> Result<Self, CredentialsError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read_to_string(&path).map_err(|source| CredentialsError::Io {
                path: path.display().to_string(),
                source,
            })
        };
        let cert_pem = read("server.crt")?;
        let key_pem = read("server.key")?;
        let fingerprint = fingerprint_of_pem(&cert_pem)?;
        Ok(Self {
            cert_pem,
            key_pem,
            fingerprint,
        })
    }
}

/// SHA-256 of `der`, lowercase hex.
pub fn fingerprint_of_der(der: &[u8]) -> String {
    hex(ring::digest::digest(&ring::digest::SHA256, der).as_ref())
}

/// The fingerprint of the first certificate in a PEM text.
pub fn fingerprint_of_pem(pem: &str) -> Result<String, CredentialsError> {
    const BEGIN: &str = "-----BEGIN CERTIFICATE-----";
    const END: &str = "-----END CERTIFICATE-----";
    let start = pem.find(BEGIN).ok_or(CredentialsError::NoCertificate)? + BEGIN.len();
    let len = pem[start..]
        .find(END)
        .ok_or(CredentialsError::NoCertificate)?;
    let der = base64_decode(&pem[start..start + len]).ok_or(CredentialsError::NoCertificate)?;
    Ok(fingerprint_of_der(&der))
}

fn base64_decode(text: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(text.len() * 3 / 4);
    let mut acc = 0u32;
    let mut bits = 0u32;
    for c in text.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            b'=' | b'\r' | b'\n' | b' ' | b'\t' => continue,
            _ => return None,
        };
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Some(out)
}

fn hex(bytes: &[u8]) -> String {
    use fmt::Write as _;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// A fresh robot token: 32 bytes from the OS random source, lowercase hex (64 characters).
/// Secret.
pub fn generate_token() -> Result<String, CredentialsError> {
    use ring::rand::SecureRandom as _;
    let mut bytes = [0u8; 32];
    ring::rand::SystemRandom::new()
        .fill(&mut bytes)
        .map_err(|_| CredentialsError::Random)?;
    Ok(hex(&bytes))
}

/// Writes `contents` to `path`, created (or truncated) with mode 0600 on Unix.
pub fn write_secret(path: &Path, contents: &[u8]) -> Result<(), CredentialsError> {
    let io_err = |source| CredentialsError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt as _, PermissionsExt as _};
        options.mode(0o600);
        let mut file = options.open(path).map_err(io_err)?;
        // An existing file keeps its mode on open: set it.
        file.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(io_err)?;
        file.write_all(contents).map_err(io_err)
    }
    #[cfg(not(unix))]
    {
        let mut file = options.open(path).map_err(io_err)?;
        file.write_all(contents).map_err(io_err)
    }
}

/// The tokens of the robots the server accepts: robot id → token.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct TokenStore {
    tokens: BTreeMap<String, String>,
}

impl fmt::Debug for TokenStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TokenStore")
            .field("robots", &self.tokens.keys().collect::<Vec<_>>())
            .finish()
    }
}

impl TokenStore {
    /// An empty store (accepts no robot).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) `robot_id`'s token.
    pub fn insert(&mut self, robot_id: impl Into<String>, token: impl Into<String>) {
        self.tokens.insert(robot_id.into(), token.into());
    }

    /// Makes a fresh token for `robot_id`, stores it and returns it.
    pub fn issue(&mut self, robot_id: &str) -> Result<String, CredentialsError> {
        let token = generate_token()?;
        self.insert(robot_id, token.clone());
        Ok(token)
    }

    /// Whether `token` is `robot_id`'s token (compared in constant time for equal lengths).
    pub fn verify(&self, robot_id: &str, token: &str) -> bool {
        let Some(expected) = self.tokens.get(robot_id) else {
            return false;
        };
        let (a, b) = (expected.as_bytes(), token.as_bytes());
        if a.len() != b.len() || a.is_empty() {
            return false;
        }
        a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }

    /// Number of robots.
    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    /// No robots.
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_certificate_has_the_pem_fingerprint() {
        let c = ServerCredentials::generate_localhost().expect("generate");
        assert_eq!(c.fingerprint.len(), 64);
        assert_eq!(fingerprint_of_pem(&c.cert_pem).expect("pem"), c.fingerprint);
        let d = ServerCredentials::generate_localhost().expect("generate");
        assert_ne!(c.fingerprint, d.fingerprint);
        assert!(!format!("{c:?}").contains("PRIVATE"));
    }

    #[test]
    fn tokens_verify_only_for_their_robot() {
        let mut store = TokenStore::new();
        let t = store.issue("r1").expect("token");
        assert_eq!(t.len(), 64);
        assert!(store.verify("r1", &t));
        assert!(!store.verify("r2", &t));
        assert!(!store.verify("r1", &t[..63]));
        assert!(!store.verify("r1", ""));
        assert!(!format!("{store:?}").contains(&t));
    }

    #[cfg(unix)]
    #[test]
    fn files_are_written_0600_and_read_back() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = std::env::temp_dir().join(format!("gta-cred-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let c = ServerCredentials::generate_localhost().expect("generate");
        c.write_to(&dir).expect("write");
        for name in ["server.crt", "server.key"] {
            let mode = std::fs::metadata(dir.join(name))
                .expect("meta")
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600, "{name}");
        }
        let back = ServerCredentials::read_from(&dir).expect("read");
        assert_eq!(back.fingerprint, c.fingerprint);
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
