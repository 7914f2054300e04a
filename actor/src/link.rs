//! The actor's gRPC link to the learner: connecting with raised HTTP/2
//! windows, registering with backoff, and following the weights stream.

use crate::wire;
use proto::v1;
use proto::v1::learner_client::LearnerClient;
use shared::View;
use shared::model::Network;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;
use tonic::transport::{Channel, Endpoint};

#[derive(Debug, Error)]
pub enum LinkError {
    #[error("bad server address {addr:?}: {reason}")]
    Address { addr: String, reason: String },
    #[error("the learner at {addr} refused this actor ({code:?}): {message}")]
    Refused {
        addr: String,
        code: tonic::Code,
        message: String,
    },
    #[error("no learner at {addr} after trying for {secs:.1} s: {last}")]
    GaveUp {
        addr: String,
        secs: f64,
        last: String,
    },
    #[error("the learner sent unusable weights: {0}")]
    Weights(String),
}

/// An endpoint tuned for streaming: the default 64 KiB windows cap a client
/// stream at about 0.4 M transitions/s (DESIGN.md).
pub fn endpoint(addr: &str) -> Result<Endpoint, LinkError> {
    let bad = |reason: String| LinkError::Address {
        addr: addr.into(),
        reason,
    };
    let uri = if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    };
    let mut ep = Endpoint::from_shared(uri.clone())
        .map_err(|e| bad(e.to_string()))?
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true)
        .initial_stream_window_size(4 << 20)
        .initial_connection_window_size(8 << 20)
        // A link that goes silent (a cable, a network partition) shows as a
        // broken stream within ten seconds instead of never: then the actor
        // reconnects.
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(5))
        .keep_alive_while_idle(true);
    if uri.starts_with("https://") {
        let ca = crate::credentials::ca().ok_or_else(|| {
            bad(
                "https needs --tls-ca, the PEM of the CA that signed the server's certificate"
                    .into(),
            )
        })?;
        let tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(ca));
        ep = ep.tls_config(tls).map_err(|e| bad(e.to_string()))?;
    }
    Ok(ep)
}

/// What the actor asks for when it registers.
#[derive(Debug, Clone)]
pub struct Registration {
    pub run_id: String,
    pub name: String,
    pub transport: &'static str,
    pub view: Option<View>,
    pub envs: Option<u32>,
    pub max_steps: Option<u32>,
}

impl Registration {
    fn request(&self) -> v1::RegisterRequest {
        let layout = wire::layout(self.view);
        let settings = v1::ActorSettings {
            envs: self.envs,
            max_steps: self.max_steps,
            view: self.view.map(|v| v.name().to_string()),
        };
        v1::RegisterRequest {
            run_id: self.run_id.clone(),
            actor_name: self.name.clone(),
            transport: self.transport.into(),
            layout_hash: wire::layout_hash(&layout),
            layout: Some(layout),
            config_hash: wire::settings_hash(&settings),
            settings: Some(settings),
            protocol: wire::PROTOCOL,
        }
    }
}

/// How long a connection may take to open.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);

/// What the try after a sleep to the deadline has to be answered in.
const LAST_TRY: Duration = Duration::from_millis(100);

/// Why one try to register failed.
enum Attempt {
    /// "Not now": no connection, or one that broke mid-call.
    Retry(String),
    /// "Not you": the learner answered and said no.
    Refused(tonic::Status),
}

/// One connection and registration.
async fn attempt(
    endpoint: &Endpoint,
    reg: &Registration,
) -> Result<(LearnerClient<Channel>, v1::RegisterResponse), Attempt> {
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| Attempt::Retry(shared::error_text::chain(&e)))?;
    let mut client = LearnerClient::new(channel)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    match client
        .register(crate::credentials::request(reg.request()))
        .await
    {
        Ok(r) => Ok((client, r.into_inner())),
        // A connection that breaks mid-call (a learner dying as it accepted
        // us) is not a refusal: retry.
        Err(s) if retryable(s.code()) => Err(Attempt::Retry(s.message().to_string())),
        Err(s) => Err(Attempt::Refused(s)),
    }
}

/// Connects and registers, retrying with exponential backoff (0.1 s doubling
/// to 2 s) for up to `retry_for`; a refusal is final. It gives up by
/// `retry_for` or the 2 s connect timeout, whichever is longer, plus 0.1 s.
pub async fn register(
    addr: &str,
    reg: &Registration,
    retry_for: Duration,
    stop: &dyn Fn() -> bool,
) -> Result<(LearnerClient<Channel>, v1::RegisterResponse), LinkError> {
    let endpoint = endpoint(addr)?;
    let start = Instant::now();
    let mut delay = Duration::from_millis(100);
    // Quiet while a learner starts; then say why, now and then, so that a
    // wrong address or a certificate mismatch does not wait in silence.
    let mut warn_at = Duration::from_secs(5);
    let mut first = true;
    loop {
        // Each try ends by the deadline: a host that accepts and never
        // answers would otherwise hold the call until keep-alive gives up
        // (about 10 s). The first try has its connect timeout whatever
        // `retry_for` is, and the last one, after a sleep to the deadline,
        // a moment to be answered.
        let floor = if first { CONNECT_TIMEOUT } else { LAST_TRY };
        first = false;
        let budget = retry_for.saturating_sub(start.elapsed()).max(floor);
        let last = match within(budget, stop, attempt(&endpoint, reg)).await {
            Some(Ok(ok)) => return Ok(ok),
            Some(Err(Attempt::Retry(why))) => why,
            Some(Err(Attempt::Refused(s))) => {
                return Err(LinkError::Refused {
                    addr: addr.into(),
                    code: s.code(),
                    message: refusal(addr, &s),
                });
            }
            None if stop() => "stopped".to_string(),
            None => format!("no answer within {:.1} s", budget.as_secs_f64()),
        };
        if start.elapsed() >= retry_for || stop() {
            return Err(LinkError::GaveUp {
                addr: addr.into(),
                secs: start.elapsed().as_secs_f64(),
                last,
            });
        }
        if start.elapsed() >= warn_at {
            tracing::warn!(%addr, %last, "learner not reachable yet; still trying");
            warn_at = start.elapsed() + Duration::from_secs(60);
        } else {
            tracing::debug!(%addr, %last, ?delay, "learner not reachable, retrying");
        }
        // No sleep past the deadline (a refused port gave up a second or
        // two late).
        let pause = delay.min(retry_for.saturating_sub(start.elapsed()));
        within(pause, stop, tokio::time::sleep(pause)).await;
        delay = (delay * 2).min(Duration::from_secs(2));
    }
}

/// `work`'s output, or `None` once `limit` has passed or `stop` says so
/// (polled, since it is a plain flag set by a signal handler).
async fn within<T>(
    limit: Duration,
    stop: &dyn Fn() -> bool,
    work: impl Future<Output = T>,
) -> Option<T> {
    let deadline = tokio::time::Instant::now() + limit;
    let mut work = std::pin::pin!(work);
    loop {
        let tick = deadline.min(tokio::time::Instant::now() + Duration::from_millis(50));
        tokio::select! {
            out = &mut work => return Some(out),
            () = tokio::time::sleep_until(tick) => {
                if stop() || tokio::time::Instant::now() >= deadline {
                    return None;
                }
            }
        }
    }
}

/// `message`, with a hint where plain HTTP/2 met a TLS server: hyper only
/// says "h2 protocol error" when the learner answers with a TLS handshake.
pub fn with_tls_hint(addr: &str, message: &str) -> String {
    if !addr.starts_with("https://") && message.contains("h2 protocol error") {
        format!("{message} (a learner with TLS takes https://HOST:PORT and --tls-ca)")
    } else {
        message.to_string()
    }
}

/// What a learner's refusal says, with the hints above and one for a server
/// with no Learner service (`sweep serve`), whose refusal says nothing.
pub fn refusal(addr: &str, status: &tonic::Status) -> String {
    if status.code() == tonic::Code::Unimplemented {
        let sep = if status.message().is_empty() {
            ""
        } else {
            ": "
        };
        return format!(
            "{}{sep}no Learner service there (`sweep serve` answers policy queries only; \
             actors and status need `sweep train` or `sweep learner`)",
            status.message()
        );
    }
    // tonic says "transport error" of a broken connection, and what broke
    // it (hyper's "h2 protocol error" against TLS) only in its sources.
    let mut text = status.message().to_string();
    let mut cause = std::error::Error::source(status);
    while let Some(c) = cause {
        let said = c.to_string();
        if !text.contains(&said) {
            text.push_str(": ");
            text.push_str(&said);
        }
        cause = c.source();
    }
    with_tls_hint(addr, &text)
}

/// Codes that say "not now" rather than "not you": the learner is starting,
/// going away, or the connection broke (tonic reports a transport failure
/// during a call as Unknown). A deliberate refusal (a setting that differs,
/// a missing token, not a learner at all) has a code of its own.
fn retryable(code: tonic::Code) -> bool {
    use tonic::Code;
    matches!(
        code,
        Code::Unavailable
            | Code::Unknown
            | Code::Cancelled
            | Code::DeadlineExceeded
            | Code::Aborted
    )
}

/// The newest policy the learner published, as the rollout loop reads it.
#[derive(Debug, Clone)]
pub struct Policy {
    pub net: Arc<Network>,
    /// The observation layout the weights' header names.
    pub layout: shared::model::ObsLayout,
    pub version: u64,
    pub epsilon: f64,
}

/// Shared between the weights' path (the gRPC stream, or shared memory) and
/// the rollout loop, which looks inside only when `generation` moved.
#[derive(Debug, Default)]
pub struct PolicyCell {
    inner: Mutex<Option<Policy>>,
    /// Set when the weights stream broke: the learner is gone.
    lost: Mutex<Option<String>>,
    /// Set when the learner sent weights this actor cannot use (another
    /// format or model): registering again would only get the same.
    refused: Mutex<Option<String>>,
    run_over: AtomicBool,
    generation: AtomicU64,
}

impl PolicyCell {
    /// Changes so far; compare it to skip the locks when nothing happened.
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::Acquire)
    }

    fn changed(&self) {
        self.generation.fetch_add(1, Ordering::Release);
    }

    pub fn get(&self) -> Option<Policy> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    pub fn lost(&self) -> Option<String> {
        self.lost.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    pub fn refused(&self) -> Option<String> {
        self.refused
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    pub fn set_refused(&self, why: String) {
        *self.refused.lock().unwrap_or_else(|e| e.into_inner()) = Some(why);
        self.changed();
    }

    pub fn run_over(&self) -> bool {
        self.run_over.load(Ordering::Acquire)
    }

    /// Takes the weights and ε in `w` unless they are older than what the
    /// cell holds; notes the end of the run. Empty weights (a control-only
    /// stream) carry only the end of the run.
    pub fn apply(&self, w: &v1::Weights) -> Result<(), LinkError> {
        if !w.weights.is_empty() {
            if !(0.0..=1.0).contains(&w.epsilon) {
                return Err(LinkError::Weights(format!("ε = {}", w.epsilon)));
            }
            let mut inner = self.inner.lock().unwrap_or_else(|e| e.into_inner());
            if inner.as_ref().is_none_or(|p| w.version >= p.version) {
                let (net, layout) =
                    if let Some(p) = inner.as_ref().filter(|p| p.version == w.version) {
                        (p.net.clone(), p.layout)
                    } else {
                        let (header, net) = shared::model::decode(&w.weights)
                            .map_err(|e| LinkError::Weights(e.to_string()))?;
                        (Arc::new(net), header.layout)
                    };
                *inner = Some(Policy {
                    net,
                    layout,
                    version: w.version,
                    epsilon: w.epsilon,
                });
            }
        }
        if w.run_over {
            self.run_over.store(true, Ordering::Release);
        }
        self.changed();
        Ok(())
    }

    pub fn set_lost(&self, why: String) {
        *self.lost.lock().unwrap_or_else(|e| e.into_inner()) = Some(why);
        self.changed();
    }
}

/// Follows the weights stream into `cell` until it ends. With `control_only`
/// the learner sends ε-free, weight-free messages: the stream then only says
/// that the learner lives and when the run is over (the weights come over
/// shared memory).
pub async fn follow_weights(
    mut client: LearnerClient<Channel>,
    actor_id: u32,
    session_key: u64,
    control_only: bool,
    cell: Arc<PolicyCell>,
) {
    let request = v1::WeightsRequest {
        actor_id,
        have_version: 0,
        control_only,
        session_key,
    };
    let why = match client
        .stream_weights(crate::credentials::request(request))
        .await
    {
        Ok(stream) => {
            let mut stream = stream.into_inner();
            loop {
                match stream.message().await {
                    Ok(Some(w)) => {
                        if let Err(e) = cell.apply(&w) {
                            cell.set_refused(e.to_string());
                            return;
                        }
                        if w.run_over {
                            return;
                        }
                    }
                    Ok(None) => break "the learner ended the weights stream".to_string(),
                    Err(s) => break format!("weights stream: {}", s.message()),
                }
            }
        }
        Err(s) => format!("weights stream refused: {}", s.message()),
    };
    cell.set_lost(why);
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::model::PaperMlp;
    use shared::model::{ObsLayout, encode};

    fn registration() -> Registration {
        Registration {
            run_id: String::new(),
            name: "test".into(),
            transport: "grpc",
            view: None,
            envs: None,
            max_steps: None,
        }
    }

    /// A host that takes the connection and never answers: the kernel
    /// accepts into the backlog, nobody reads.
    fn silent_host() -> (std::net::TcpListener, String) {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = format!("http://{}", l.local_addr().unwrap());
        (l, addr)
    }

    #[test]
    fn a_host_that_never_answers_is_given_up_on_by_the_deadline() {
        let (_host, addr) = silent_host();
        let rt = tokio::runtime::Runtime::new().unwrap();
        let t = Instant::now();
        let out = rt.block_on(register(
            &addr,
            &registration(),
            Duration::from_secs(3),
            &|| false,
        ));
        // Before, the registration waited on keep-alive (about 10 s).
        let took = t.elapsed();
        match out {
            Err(LinkError::GaveUp { last, .. }) => {
                assert!(last.contains("no answer within"), "{last}");
            }
            other => panic!("{other:?}"),
        }
        assert!(took < Duration::from_secs(9), "{took:?}");
        assert!(took >= Duration::from_secs(3), "{took:?}");
    }

    #[test]
    fn a_stop_ends_a_try_that_hangs() {
        let (_host, addr) = silent_host();
        let rt = tokio::runtime::Runtime::new().unwrap();
        let t = Instant::now();
        let stop = move || t.elapsed() > Duration::from_millis(300);
        let out = rt.block_on(register(
            &addr,
            &registration(),
            Duration::from_secs(300),
            &stop,
        ));
        assert!(matches!(out, Err(LinkError::GaveUp { .. })), "{out:?}");
        assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    }

    #[test]
    fn plain_http2_against_tls_gets_a_hint() {
        let h2 = "h2 protocol error: http2 error";
        assert!(with_tls_hint("http://l:1", h2).ends_with("and --tls-ca)"));
        assert!(with_tls_hint("l:1", h2).contains("https://HOST:PORT"));
        assert_eq!(with_tls_hint("https://l:1", h2), h2);
        // tonic's own message says only "transport error"; its source says why.
        let mut status = tonic::Status::internal("transport error");
        status.set_source(Arc::new(std::io::Error::other(h2)));
        assert_eq!(
            refusal("http://l:1", &status),
            "transport error: h2 protocol error: http2 error \
             (a learner with TLS takes https://HOST:PORT and --tls-ca)"
        );
        assert_eq!(
            with_tls_hint("http://l:1", "missing token"),
            "missing token"
        );
        // `sweep serve` has no Learner service; tonic says nothing more.
        let none = refusal("l:1", &tonic::Status::unimplemented(""));
        assert!(none.starts_with("no Learner service there"), "{none}");
        let h2 = refusal("l:1", &tonic::Status::unavailable(h2));
        assert!(h2.ends_with("and --tls-ca)"), "{h2}");
    }

    fn weights(version: u64, epsilon: f64, run_over: bool) -> v1::Weights {
        let net = Network::from(PaperMlp::init(version));
        v1::Weights {
            version,
            epsilon,
            weights: encode(&net, ObsLayout::paper(View::Egocentric), version).into(),
            run_over,
        }
    }

    #[test]
    fn broken_connections_are_retried_and_refusals_are_not() {
        use tonic::Code;
        for c in [Code::Unavailable, Code::Unknown, Code::Cancelled] {
            assert!(retryable(c), "{c:?}");
        }
        for c in [
            Code::FailedPrecondition,
            Code::InvalidArgument,
            Code::Unauthenticated,
            Code::Unimplemented,
        ] {
            assert!(!retryable(c), "{c:?}");
        }
    }

    #[test]
    fn the_cell_keeps_the_newest_weights_and_the_end_of_the_run() {
        let cell = PolicyCell::default();
        let g0 = cell.generation();
        cell.apply(&weights(5, 0.5, false)).unwrap();
        assert!(cell.generation() > g0);
        // Older weights (from the slower of two paths) are ignored.
        cell.apply(&weights(3, 0.9, false)).unwrap();
        let p = cell.get().unwrap();
        assert_eq!((p.version, p.epsilon), (5, 0.5));
        assert_eq!(*p.net, Network::from(PaperMlp::init(5)));
        // A control-only message touches neither weights nor ε.
        let control = v1::Weights {
            weights: Default::default(),
            ..weights(9, 0.1, false)
        };
        cell.apply(&control).unwrap();
        assert_eq!(cell.get().unwrap().version, 5);
        assert!(!cell.run_over());
        cell.apply(&v1::Weights {
            run_over: true,
            ..control
        })
        .unwrap();
        assert!(cell.run_over());
        assert!(
            cell.apply(&weights(6, 1.5, false)).is_err(),
            "ε out of range"
        );
        let mut bad = weights(7, 0.5, false);
        bad.weights = bad.weights.slice(..100);
        assert!(cell.apply(&bad).is_err(), "damaged weights");
        assert_eq!(cell.get().unwrap().version, 5, "nothing damaged got in");
    }
}
