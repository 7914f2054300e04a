//! What a client shows a sweep server beyond loopback: the shared token (as
//! `authorization: Bearer TOKEN` metadata on every call) and the CA that
//! signed the server's TLS certificate. Set once per process.

use std::path::Path;
use std::sync::{Arc, OnceLock};
use thiserror::Error;

/// The flags of every sweep client (actors, `status`, `load-test`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ClientArgs {
    /// A file holding the server's shared token [default: the SWEEP_TOKEN variable].
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
    /// For an https:// server: the PEM of the CA that signed its certificate.
    #[arg(long)]
    pub tls_ca: Option<std::path::PathBuf>,
}

impl ClientArgs {
    /// Sets this process's credentials from the flags (see [`set`]).
    pub fn apply(&self) -> Result<(), CredentialsError> {
        set(self.token_file.as_deref(), self.tls_ca.as_deref())
    }
}

/// The environment variable that can hold the shared token.
pub const TOKEN_ENV: &str = "SWEEP_TOKEN";

#[derive(Debug, Error)]
pub enum CredentialsError {
    #[error("{path}: cannot read: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: the token file is empty")]
    Empty { path: String },
    #[error("{origin}: the token must be at least 16 printable characters, without spaces")]
    Weak { origin: String },
    #[error("{path}: no PEM {what} in it (a line \"-----BEGIN {label}-----\")")]
    NotPem {
        path: String,
        what: &'static str,
        label: &'static str,
    },
}

/// What a PEM file must hold: its description, and the label of a block.
#[derive(Debug, Clone, Copy)]
pub enum Pem {
    Certificate,
    PrivateKey,
}

impl Pem {
    fn what(self) -> (&'static str, &'static str) {
        match self {
            Pem::Certificate => ("certificate", "CERTIFICATE"),
            Pem::PrivateKey => ("private key", "PRIVATE KEY"),
        }
    }

    /// The file at `path` (at most [`MAX_PEM_BYTES`]), if it holds a block
    /// of this kind.
    pub fn read(self, path: &Path) -> Result<Vec<u8>, CredentialsError> {
        let bytes = shared::bounded_read::read(path, MAX_PEM_BYTES).map_err(|e| {
            CredentialsError::Read {
                path: path.display().to_string(),
                reason: e.to_string(),
            }
        })?;
        self.check(path, bytes)
    }

    /// `bytes`, if they hold a block of this kind (a key's label may say
    /// its algorithm: `EC PRIVATE KEY`, `RSA PRIVATE KEY`). rustls and
    /// tonic say only "no certificates" of anything else, or worse.
    pub fn check(self, path: &Path, bytes: Vec<u8>) -> Result<Vec<u8>, CredentialsError> {
        let (what, label) = self.what();
        let holds = bytes.split(|&b| b == b'\n').any(|line| {
            let line = line.trim_ascii();
            line.strip_prefix(b"-----BEGIN ")
                .and_then(|l| l.strip_suffix(b"-----"))
                .is_some_and(|l| l.ends_with(label.as_bytes()))
        });
        if holds {
            Ok(bytes)
        } else {
            Err(CredentialsError::NotPem {
                path: path.display().to_string(),
                what,
                label,
            })
        }
    }
}

/// The largest token file read: a token is one line.
const MAX_TOKEN_BYTES: u64 = 64 << 10;

/// The largest certificate, key or CA file read (PEM; a chain is kilobytes).
pub const MAX_PEM_BYTES: u64 = 16 << 20;

static TOKEN: OnceLock<Option<Arc<str>>> = OnceLock::new();
static CA: OnceLock<Option<Vec<u8>>> = OnceLock::new();

/// The shared token: the file's first non-blank line, or `SWEEP_TOKEN`.
pub fn read_token(file: Option<&Path>) -> Result<Option<Arc<str>>, CredentialsError> {
    let token = match file {
        Some(path) => {
            let unreadable = |reason: String| CredentialsError::Read {
                path: path.display().to_string(),
                reason,
            };
            let bytes = shared::bounded_read::read(path, MAX_TOKEN_BYTES)
                .map_err(|e| unreadable(e.to_string()))?;
            let text = String::from_utf8(bytes).map_err(|_| unreadable("not UTF-8 text".into()))?;
            // The first line that holds anything: an editor's leading blank
            // line is not an empty token.
            let t = text
                .lines()
                .map(str::trim)
                .find(|l| !l.is_empty())
                .unwrap_or("")
                .to_string();
            if t.is_empty() {
                return Err(CredentialsError::Empty {
                    path: path.display().to_string(),
                });
            }
            Some(t)
        }
        None => std::env::var(TOKEN_ENV)
            .ok()
            .map(|t| t.trim().to_string())
            .filter(|t| !t.is_empty()),
    };
    if let Some(t) = &token
        && (t.len() < 16 || !t.bytes().all(|b| b.is_ascii_graphic()))
    {
        return Err(CredentialsError::Weak {
            origin: file.map_or(TOKEN_ENV.to_string(), |p| p.display().to_string()),
        });
    }
    Ok(token.map(Arc::from))
}

/// Sets this process's token and CA (`--token-file`, `--tls-ca`); later
/// calls change nothing. Without a call the token comes from `SWEEP_TOKEN`.
pub fn set(token_file: Option<&Path>, ca_file: Option<&Path>) -> Result<(), CredentialsError> {
    let token = read_token(token_file)?;
    let ca = match ca_file {
        Some(p) => Some(Pem::Certificate.read(p)?),
        None => None,
    };
    let _ = TOKEN.set(token);
    let _ = CA.set(ca);
    Ok(())
}

fn token() -> Option<&'static Arc<str>> {
    TOKEN
        .get_or_init(|| {
            read_token(None).unwrap_or_else(|e| {
                tracing::warn!("{TOKEN_ENV} is not used: {e}");
                None
            })
        })
        .as_ref()
}

/// The CA certificate (PEM) to trust for `https://` servers, if one was set.
pub fn ca() -> Option<&'static [u8]> {
    CA.get_or_init(|| None).as_deref()
}

/// `msg` as a request that carries the token, if there is one.
pub fn request<T>(msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token()
        && let Ok(v) = format!("Bearer {t}").parse()
    {
        r.metadata_mut().insert("authorization", v);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pem_file_is_told_from_what_is_not_one() {
        let p = Path::new("ca.pem");
        let cert = b"junk\n-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n";
        assert!(Pem::Certificate.check(p, cert.to_vec()).is_ok());
        assert!(Pem::PrivateKey.check(p, cert.to_vec()).is_err());
        let key = b"  -----BEGIN RSA PRIVATE KEY-----  \r\nAAAA\n";
        assert!(Pem::PrivateKey.check(p, key.to_vec()).is_ok());
        let e = Pem::Certificate
            .check(p, b"width 3\n".to_vec())
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "ca.pem: no PEM certificate in it (a line \"-----BEGIN CERTIFICATE-----\")"
        );
        assert!(Pem::Certificate.check(p, Vec::new()).is_err());
    }
}
