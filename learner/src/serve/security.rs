//! Who may talk to a sweep server. On loopback, anyone on this host (as
//! with any local service); on any other address, only clients that speak
//! TLS and send the shared token, unless `--insecure` says otherwise.

use crate::config::ConfigError;
use clap::Args;
use std::net::ToSocketAddrs;
use std::path::PathBuf;
use std::sync::Arc;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic::{Request, Status};

/// How long a client has to finish its TLS handshake.
const TLS_HANDSHAKE: std::time::Duration = std::time::Duration::from_secs(10);

/// Security flags of every sweep server.
#[derive(Debug, Clone, Default, Args)]
pub struct SecurityArgs {
    /// TLS certificate chain (PEM); needed, with --tls-key, to listen
    /// beyond loopback.
    #[arg(long)]
    pub tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long)]
    pub tls_key: Option<PathBuf>,
    /// A file holding the shared token that clients send as
    /// `authorization: Bearer TOKEN` [default: the SWEEP_TOKEN variable].
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Listen beyond loopback without TLS or token (logs a warning).
    #[arg(long)]
    pub insecure: bool,
}

/// What a server enforces.
#[derive(Clone, Default)]
pub struct Security {
    pub tls: Option<ServerTlsConfig>,
    pub token: Option<Arc<str>>,
}

impl std::fmt::Debug for Security {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the token itself.
        f.debug_struct("Security")
            .field("tls", &self.tls.is_some())
            .field("token", &self.token.is_some())
            .finish()
    }
}

/// The shared token: the file's first non-blank line, or `SWEEP_TOKEN`.
pub fn read_token(file: Option<&PathBuf>) -> Result<Option<Arc<str>>, ConfigError> {
    use actor::credentials::CredentialsError;
    actor::credentials::read_token(file.map(PathBuf::as_path)).map_err(|e| match e {
        // A file that cannot be read is EX_IOERR, as every file's.
        CredentialsError::Read { path, reason } => ConfigError::Read {
            path,
            what: "the token file",
            reason,
        },
        e => ConfigError::Value(e.to_string()),
    })
}

/// Whether every one of these addresses is a loopback one.
fn all_loopback(addrs: Vec<std::net::SocketAddr>) -> bool {
    !addrs.is_empty() && addrs.iter().all(|a| a.ip().is_loopback())
}

impl SecurityArgs {
    /// What a server on `listen` enforces, or why it must not start.
    pub fn resolve(&self, listen: &str) -> Result<Security, ConfigError> {
        // First: an address that does not resolve is neither loopback nor
        // anything else, and is best told so rather than asked for TLS.
        let addrs = listen.to_socket_addrs().map_err(|e| {
            ConfigError::Value(format!(
                "--listen {listen:?} is not an address to listen on (HOST:PORT, e.g. \
                 127.0.0.1:50051): {e}"
            ))
        })?;
        let loopback = all_loopback(addrs.collect());
        let token = read_token(self.token_file.as_ref())?;
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let read = |p: &PathBuf, what, pem: actor::credentials::Pem| {
                    use actor::credentials::CredentialsError;
                    pem.read(p).map_err(|e| match e {
                        // A file that cannot be read is EX_IOERR, as every file's.
                        CredentialsError::Read { path, reason } => {
                            ConfigError::Read { path, what, reason }
                        }
                        e => ConfigError::Value(e.to_string()),
                    })
                };
                // A connection that never finishes its handshake is let go,
                // not held (and its descriptor with it) for good.
                let config = ServerTlsConfig::new()
                    .identity(Identity::from_pem(
                        read(
                            cert,
                            "the TLS certificate",
                            actor::credentials::Pem::Certificate,
                        )?,
                        read(key, "the TLS key", actor::credentials::Pem::PrivateKey)?,
                    ))
                    .timeout(TLS_HANDSHAKE);
                // Checked now, so that a bad file stops the server before it
                // says it is serving, and the message names the files.
                tonic::transport::Server::builder()
                    .tls_config(config.clone())
                    .map_err(|e| {
                        let why = std::error::Error::source(&e)
                            .map_or_else(|| e.to_string(), ToString::to_string);
                        ConfigError::Value(format!(
                            "--tls-cert {} with --tls-key {}: {why}",
                            cert.display(),
                            key.display()
                        ))
                    })?;
                Some(config)
            }
            (None, None) => None,
            _ => {
                return Err(ConfigError::Value(
                    "--tls-cert and --tls-key go together: give both or neither".into(),
                ));
            }
        };
        if !loopback {
            let mut missing = Vec::new();
            if tls.is_none() {
                missing.push("TLS (--tls-cert and --tls-key)");
            }
            if token.is_none() {
                missing.push("a shared token (--token-file, or SWEEP_TOKEN)");
            }
            if !missing.is_empty() {
                if !self.insecure {
                    return Err(ConfigError::Value(format!(
                        "--listen {listen} is not a loopback address, and serving it needs {}; \
                         or give --insecure to serve it without (anyone who can reach it could \
                         then call every service it serves)",
                        missing.join(" and ")
                    )));
                }
                // Printed, not logged: RUST_LOG=error must not hide it.
                actor::say!(
                    "warning: serving {listen} without {} (--insecure): anyone who can reach it can use it",
                    missing.join(" and ")
                );
            }
        }
        Ok(Security { tls, token })
    }
}

/// Whether `given` is `secret`, in time that depends on the secret's length
/// alone: not on where the two differ, nor on how long `given` is (an early
/// return on a length mismatch would tell a prober the token's length).
fn same(given: &[u8], secret: &[u8]) -> bool {
    let differ = secret
        .iter()
        .enumerate()
        .fold(u8::from(given.len() != secret.len()), |acc, (i, s)| {
            acc | (s ^ given.get(i).copied().unwrap_or(0))
        });
    differ == 0
}

/// The check every call but health passes: the token, when there is one.
#[derive(Clone, Debug, Default)]
pub struct Auth {
    token: Option<Arc<str>>,
}

impl Auth {
    pub fn new(token: Option<Arc<str>>) -> Auth {
        Auth { token }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(request);
        };
        let Some(header) = request.metadata().get("authorization") else {
            return Err(Status::unauthenticated(
                "missing token: send `authorization: Bearer TOKEN` metadata",
            ));
        };
        // The scheme's name is case-insensitive (RFC 7235); the token is not.
        let given = header
            .to_str()
            .ok()
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"));
        match given {
            Some((_, g)) if same(g.as_bytes(), token.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated("wrong token")),
            None => Err(Status::unauthenticated(
                "authorization: not a Bearer token (send `authorization: Bearer TOKEN`)",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    /// Whether every address `listen` names is a loopback one.
    fn is_loopback(listen: &str) -> bool {
        listen
            .to_socket_addrs()
            .is_ok_and(|addrs| all_loopback(addrs.collect()))
    }

    /// What it compares (its timing, which a unit test cannot see, is the
    /// reason it is written this way).
    #[test]
    fn the_token_compare_is_exact() {
        assert!(same(b"secret", b"secret"));
        for given in [&b"secreT"[..], b"secre", b"secrets", b"", b"secret\0"] {
            assert!(!same(given, b"secret"), "{given:?}");
        }
        assert!(same(b"", b""));
    }

    #[test]
    fn loopback_needs_nothing_and_elsewhere_needs_tls_and_a_token() {
        assert!(is_loopback("127.0.0.1:1") && is_loopback("[::1]:1") && is_loopback("localhost:1"));
        assert!(!is_loopback("0.0.0.0:1") && !is_loopback("[::]:1") && !is_loopback("nonsense"));
        let none = SecurityArgs::default();
        assert!(none.resolve("127.0.0.1:50051").is_ok());
        let e = none.resolve("0.0.0.0:50051").unwrap_err().to_string();
        assert!(
            e.contains("not a loopback address") && e.contains("TLS") && e.contains("token"),
            "{e}"
        );
        assert!(e.contains("--insecure"), "{e}");
        let insecure = SecurityArgs {
            insecure: true,
            ..Default::default()
        };
        let s = insecure.resolve("0.0.0.0:50051").unwrap();
        assert!(s.tls.is_none());
        // An address without a port is told so, even with --insecure.
        for args in [&none, &insecure] {
            let e = args.resolve("127.0.0.1").unwrap_err().to_string();
            assert!(e.contains("not an address to listen on"), "{e}");
        }
        let half = SecurityArgs {
            tls_cert: Some("c.pem".into()),
            ..Default::default()
        };
        assert!(
            half.resolve("127.0.0.1:1")
                .unwrap_err()
                .to_string()
                .contains("go together")
        );
    }

    #[test]
    fn a_bad_certificate_or_key_is_refused_naming_the_files() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("junk.pem");
        std::fs::write(&junk, "not a PEM file\n").unwrap();
        let args = SecurityArgs {
            tls_cert: Some(junk.clone()),
            tls_key: Some(junk.clone()),
            ..Default::default()
        };
        let e = args.resolve("127.0.0.1:1").unwrap_err().to_string();
        assert_eq!(
            e,
            format!(
                "{}: no PEM certificate in it (a line \"-----BEGIN CERTIFICATE-----\")",
                junk.display()
            )
        );
        // PEM in form, not in content: what rustls says, with both files.
        let cert = dir.path().join("cert.pem");
        std::fs::write(
            &cert,
            "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n",
        )
        .unwrap();
        let with = |key: &std::path::Path| SecurityArgs {
            tls_cert: Some(cert.clone()),
            tls_key: Some(key.to_path_buf()),
            ..Default::default()
        };
        let e = with(&junk).resolve("127.0.0.1:1").unwrap_err().to_string();
        assert!(e.contains("junk.pem: no PEM private key in it"), "{e}");
        let key = dir.path().join("key.pem");
        std::fs::write(
            &key,
            "-----BEGIN EC PRIVATE KEY-----\nAAAA\n-----END EC PRIVATE KEY-----\n",
        )
        .unwrap();
        let e = with(&key).resolve("127.0.0.1:1").unwrap_err().to_string();
        assert!(
            e.starts_with("--tls-cert ") && e.contains(" with --tls-key "),
            "{e}"
        );
        let missing = SecurityArgs {
            tls_cert: Some(dir.path().join("nope.pem")),
            tls_key: Some(junk),
            ..Default::default()
        };
        let e = missing.resolve("127.0.0.1:1").unwrap_err().to_string();
        assert!(
            e.contains("nope.pem: cannot read the TLS certificate"),
            "{e}"
        );
        let no_token = SecurityArgs {
            token_file: Some(dir.path().join("nope.token")),
            ..Default::default()
        };
        let e = no_token.resolve("127.0.0.1:1").unwrap_err().to_string();
        assert!(e.contains("nope.token: cannot read the token file"), "{e}");
    }

    #[test]
    fn tokens_are_checked_in_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("token");
        std::fs::write(&f, "s3cret-token-0123456789\n").unwrap();
        let token = read_token(Some(&f)).unwrap();
        assert_eq!(token.as_deref(), Some("s3cret-token-0123456789"));
        std::fs::write(&f, "short\n").unwrap();
        assert!(read_token(Some(&f)).is_err());
        std::fs::write(&f, "\n").unwrap();
        assert!(
            read_token(Some(&f))
                .unwrap_err()
                .to_string()
                .contains("empty")
        );

        let mut auth = Auth::new(token);
        let with = |v: &str| {
            let mut r = Request::new(());
            r.metadata_mut().insert("authorization", v.parse().unwrap());
            r
        };
        assert!(auth.call(with("Bearer s3cret-token-0123456789")).is_ok());
        let e = auth
            .call(with("Bearer s3cret-token-0123456788"))
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = auth.call(Request::new(())).unwrap_err();
        assert!(e.message().contains("missing token"));
        // The scheme in any case; another scheme is named as such.
        assert!(auth.call(with("bearer s3cret-token-0123456789")).is_ok());
        let e = auth.call(with("Basic czNjcmV0")).unwrap_err();
        assert!(
            e.message().contains("not a Bearer token"),
            "{}",
            e.message()
        );
        assert!(Auth::new(None).call(Request::new(())).is_ok());
    }
}
