//! `sweep serve`: the Policy service for a checkpoint, reloaded when the
//! checkpoint file is replaced, until SIGINT or SIGTERM.

use super::live::watch_checkpoint;
use super::policy::{Limits, MAX_BATCH, MAX_SESSIONS, PolicyService};
use super::server::{health_and_reflection, incoming, secured};
use crate::config::{ConfigError, load_toml};
use anyhow::Context;
use clap::Args;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// `sweep serve` flags; unset ones come from `--config`, then the defaults.
#[derive(Debug, Clone, Default, Args)]
pub struct ServeArgs {
    /// The checkpoint to serve: a checkpoint directory or its weights file.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:50061].
    #[arg(long)]
    pub listen: Option<String>,
    /// Seconds between checks for a replaced checkpoint file [default: 1].
    #[arg(long)]
    pub reload_every: Option<f64>,
    /// Observations one ActBatch may hold [default: 65536, the most].
    #[arg(long)]
    pub max_batch: Option<usize>,
    /// Drive sessions open at once [default: 1024].
    #[arg(long)]
    pub max_sessions: Option<usize>,
    /// Seconds a Drive session may wait for its client [default: 300].
    #[arg(long)]
    pub session_idle: Option<f64>,
    /// Threads answering calls [default: the machine's cores].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Milliseconds to keep a core awake after each call, so that the next
    /// one does not wait for an idle CPU to wake (about 80 µs on a VM); the
    /// spinning thread yields to any other work. 0 turns it off [default: 2].
    #[arg(long)]
    pub spin_ms: Option<f64>,
    /// A TOML file with any of the settings above (flags win).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub security: super::security::SecurityArgs,
}

/// The resolved settings of `sweep serve`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    pub checkpoint: PathBuf,
    pub listen: String,
    pub reload_every: f64,
    pub max_batch: usize,
    pub max_sessions: usize,
    pub session_idle: f64,
    pub workers: usize,
    pub spin_ms: f64,
}

impl Default for ServeConfig {
    fn default() -> ServeConfig {
        let limits = Limits::default();
        ServeConfig {
            checkpoint: PathBuf::new(),
            listen: "127.0.0.1:50061".into(),
            reload_every: 1.0,
            max_batch: limits.max_batch,
            max_sessions: limits.max_sessions,
            session_idle: limits.session_idle.as_secs_f64(),
            workers: std::thread::available_parallelism().map_or(1, |n| n.get()),
            spin_ms: 2.0,
        }
    }
}

fn seconds(name: &str, v: f64) -> Result<Duration, ConfigError> {
    Duration::try_from_secs_f64(v)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| {
            ConfigError::Value(format!("{name}: {v} is not a positive number of seconds"))
        })
}

impl ServeArgs {
    pub fn resolve(&self) -> Result<ServeConfig, ConfigError> {
        let mut c = match &self.config {
            Some(path) => load_toml::<ServeConfig>(path)?,
            None => ServeConfig::default(),
        };
        if let Some(v) = &self.checkpoint {
            c.checkpoint = v.clone();
        }
        if let Some(v) = &self.listen {
            c.listen = v.clone();
        }
        c.reload_every = self.reload_every.unwrap_or(c.reload_every);
        c.max_batch = self.max_batch.unwrap_or(c.max_batch);
        c.max_sessions = self.max_sessions.unwrap_or(c.max_sessions);
        c.session_idle = self.session_idle.unwrap_or(c.session_idle);
        c.workers = self.workers.unwrap_or(c.workers);
        c.spin_ms = self.spin_ms.unwrap_or(c.spin_ms);
        // A second at most: the spinner keeps a core awake that long after
        // each request, and far larger values overflow a Duration.
        if !(c.spin_ms.is_finite() && (0.0..=1000.0).contains(&c.spin_ms)) {
            return Err(ConfigError::Value(format!(
                "spin_ms: {} is not a number of milliseconds from 0 to 1000",
                c.spin_ms
            )));
        }
        if c.checkpoint.as_os_str().is_empty() {
            return Err(ConfigError::Value(
                "checkpoint: none given (--checkpoint PATH, a checkpoint directory or its weights file)"
                    .into(),
            ));
        }
        seconds("reload_every", c.reload_every)?;
        seconds("session_idle", c.session_idle)?;
        if c.max_batch == 0 || c.max_batch > MAX_BATCH {
            return Err(ConfigError::Value(format!(
                "max_batch: {} is not in 1..={MAX_BATCH}",
                c.max_batch
            )));
        }
        for (name, v) in [("max_sessions", c.max_sessions), ("workers", c.workers)] {
            if v == 0 {
                return Err(ConfigError::Value(format!("{name}: 0, must be at least 1")));
            }
        }
        if c.max_sessions > MAX_SESSIONS {
            return Err(ConfigError::Value(format!(
                "max_sessions: {} is not in 1..={MAX_SESSIONS}",
                c.max_sessions
            )));
        }
        Ok(c)
    }
}

/// SIGINT, SIGTERM and SIGHUP, caught from the moment this is made. Made
/// before anything else: a supervisor that stops the server as soon as it
/// has read its "serving" line must find the signal caught, not fatal.
struct StopSignals {
    #[cfg(unix)]
    int: tokio::signal::unix::Signal,
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
    #[cfg(unix)]
    hup: tokio::signal::unix::Signal,
}

impl StopSignals {
    fn new() -> std::io::Result<StopSignals> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(StopSignals {
                int: signal(SignalKind::interrupt())?,
                term: signal(SignalKind::terminate())?,
                hup: signal(SignalKind::hangup())?,
            })
        }
        #[cfg(not(unix))]
        Ok(StopSignals {})
    }

    /// The next of them.
    async fn recv(&mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.int.recv() => {}
            _ = self.term.recv() => {}
            _ = self.hup.recv() => {}
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// `sweep serve`.
pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let c = args.resolve()?;
    let security = args.security.resolve(&c.listen)?;
    let rt = if c.workers == 1 {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?
    } else {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(c.workers)
            .thread_name("policy")
            .enable_all()
            .build()?
    };
    rt.block_on(serve(c, security))
}

async fn serve(c: ServeConfig, security: super::security::Security) -> anyhow::Result<()> {
    use tonic::server::NamedService;
    use tonic::service::interceptor::InterceptedService;
    // First: a signal while the checkpoint loads is then a clean stop once
    // the server runs.
    let mut signals = StopSignals::new().context("cannot catch the stop signals")?;
    let (served, refused) =
        watch_checkpoint(&c.checkpoint, seconds("reload_every", c.reload_every)?)?;
    let listener = tokio::net::TcpListener::bind(&c.listen)
        .await
        .with_context(|| format!("cannot listen on {}", c.listen))?;
    let addr = listener.local_addr()?;
    let limits = Limits {
        max_batch: c.max_batch,
        max_sessions: c.max_sessions,
        session_idle: seconds("session_idle", c.session_idle)?,
    };
    let (stop_tx, stopping) = tokio::sync::watch::channel(false);
    let mut policy =
        PolicyService::new(served.clone(), limits, stopping.clone()).with_refused_reloads(refused);
    if c.spin_ms > 0.0 {
        let window = Duration::from_secs_f64(c.spin_ms / 1e3);
        policy = policy.with_spinner(super::spin::Spinner::start(window)?);
    }
    let (health, reflection, reflection_alpha, reporter) = health_and_reflection(&[
        "",
        proto::v1::policy_server::PolicyServer::<PolicyService>::NAME,
    ])
    .await;
    {
        let s = served.borrow();
        tracing::info!(config = ?c, "serve");
        actor::say!(
            "serving {} (weights version {}, {} observation) on {addr}",
            s.source,
            s.version,
            s.layout
        );
    }
    let (mut server, auth) = secured(security)?;
    let server = server
        .add_service(health)
        .add_service(InterceptedService::new(reflection, auth.clone()))
        .add_service(InterceptedService::new(reflection_alpha, auth.clone()))
        .add_service(InterceptedService::new(policy.server(), auth))
        .serve_with_incoming_shutdown(incoming(listener), async move {
            signals.recv().await;
            actor::say!("stopping: ending open Drive sessions (a second signal quits at once)");
            // As every sweep command: one more, later, does not wait out the
            // drain (Health watchers hold it for its whole grace).
            let first = std::time::Instant::now();
            tokio::spawn(async move {
                loop {
                    signals.recv().await;
                    if first.elapsed() >= actor::signals::SAME_SIGNAL {
                        actor::say!("a second signal: quitting at once");
                        std::process::exit(actor::signals::EXIT_SIGNALLED);
                    }
                }
            });
            reporter.stopping().await;
            let _ = stop_tx.send(true);
        });
    super::server::drained(server, stopping)
        .await
        .context("the policy server failed")?;
    drop(served);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_win_over_the_file_and_bad_values_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("serve.toml");
        std::fs::write(&f, "checkpoint = \"a\"\nmax_batch = 10\nlisten = \"0:1\"\n").unwrap();
        let args = ServeArgs {
            config: Some(f.clone()),
            listen: Some("127.0.0.1:7".into()),
            ..Default::default()
        };
        let c = args.resolve().unwrap();
        assert_eq!(
            (c.checkpoint.to_str(), c.max_batch, c.listen.as_str()),
            (Some("a"), 10, "127.0.0.1:7")
        );
        let e = ServeArgs::default().resolve().unwrap_err().to_string();
        assert!(e.starts_with("checkpoint: none given"), "{e}");
        let bad = |a: ServeArgs| a.resolve().unwrap_err().to_string();
        let with = ServeArgs {
            checkpoint: Some("x".into()),
            ..Default::default()
        };
        assert!(
            bad(ServeArgs {
                max_batch: Some(MAX_BATCH + 1),
                ..with.clone()
            })
            .starts_with("max_batch: 65537")
        );
        assert!(
            bad(ServeArgs {
                session_idle: Some(f64::NAN),
                ..with.clone()
            })
            .starts_with("session_idle: NaN")
        );
        assert!(
            bad(ServeArgs {
                spin_ms: Some(1e30),
                ..with.clone()
            })
            .starts_with("spin_ms: 1000000000000000000000000000000 is not")
        );
        std::fs::write(&f, "checkpoint = \"a\"\nmax_bach = 10\n").unwrap();
        let e = bad(ServeArgs {
            config: Some(f),
            ..Default::default()
        });
        assert!(
            e.contains("serve.toml:2:1: unknown field `max_bach`"),
            "{e}"
        );
    }
}
