//! What every sweep gRPC server shares: accepted sockets, TLS and the
//! token check, HTTP/2 settings and limits, the drain on a stop, and health
//! and reflection.

use tokio::net::TcpStream;
use tokio_stream::Stream;

/// HTTP/2 flow-control window per stream, in bytes.
pub const STREAM_WINDOW: u32 = 256 << 10;

/// Accepted connections with Nagle's algorithm off: `Server::tcp_nodelay`
/// applies only to addresses tonic binds itself, and with Nagle on, small
/// HTTP/2 window updates wait for delayed ACKs (stalls of 40 to 200 ms).
///
/// A failed accept is handled here: tonic would retry it at once, so out of
/// file descriptors (EMFILE) the server would spin a core and starve the
/// calls it has. Must be called inside a runtime: the accepting task lives
/// until the server drops the stream.
pub fn incoming(
    listener: tokio::net::TcpListener,
) -> impl Stream<Item = std::io::Result<TcpStream>> + use<> {
    use std::io::ErrorKind;
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(async move {
        let mut warned = false;
        loop {
            let accepted = tokio::select! {
                a = listener.accept() => a,
                () = tx.closed() => return,
            };
            match accepted {
                Ok((s, _)) => {
                    // A socket that cannot take the option is failing anyway.
                    let _ = s.set_nodelay(true);
                    if tx.send(Ok(s)).await.is_err() {
                        return;
                    }
                }
                // One peer gave up mid-accept: nothing to wait for.
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::ConnectionAborted | ErrorKind::ConnectionReset
                    ) => {}
                Err(e) => {
                    if !warned {
                        tracing::warn!(%e, "cannot accept connections; retrying every 100 ms");
                        warned = true;
                    }
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                }
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// [`builder`] with the TLS `security` asks for, and the token check to
/// wrap every service but health in.
pub fn secured(
    security: super::security::Security,
) -> Result<(tonic::transport::Server, super::security::Auth), tonic::transport::Error> {
    let auth = super::security::Auth::new(security.token);
    let server = match security.tls {
        Some(tls) => builder().tls_config(tls)?,
        None => builder(),
    };
    Ok((server, auth))
}

/// A server with the settings every sweep server shares.
pub fn builder() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        // Big enough for full speed on a fast link, small enough that a
        // stream does not hold seconds of stale transitions while the
        // trainer throttles the actors (64 KiB defaults cap a stream at about
        // 0.4 M transitions/s; 256 KiB is about six batches).
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(STREAM_WINDOW * 4)
        // A peer that vanished without closing (a robot out of range, a cut
        // link) is noticed, and its streams and Drive sessions freed.
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(10)))
        // Each open stream holds a task: one connection must not open them
        // without bound (health needs no token).
        .max_concurrent_streams(MAX_STREAMS_PER_CONNECTION)
}

/// Streams one connection may have open at once: an actor uses three, a
/// client of the Policy service one per call in flight.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 256;

/// How long a stopping server waits for its calls to end. Health.Watch
/// and reflection streams never end on their own, and health needs no
/// token: without a bound, any client that can reach the port would hold
/// the process open after SIGINT or SIGTERM.
pub const DRAIN_GRACE: std::time::Duration = std::time::Duration::from_secs(5);

/// Runs `server` (a `serve_with_incoming_shutdown` future whose shutdown
/// sets `stopping`) until it ends, or until [`DRAIN_GRACE`] after the stop
/// began; what is then still open is cut off when the runtime goes.
pub async fn drained<E>(
    server: impl Future<Output = Result<(), E>>,
    mut stopping: tokio::sync::watch::Receiver<bool>,
) -> Result<(), E> {
    tokio::select! {
        r = server => r,
        () = async {
            super::stopped(&mut stopping).await;
            tokio::time::sleep(DRAIN_GRACE).await;
        } => {
            tracing::warn!(
                grace_s = DRAIN_GRACE.as_secs(),
                "calls still open after the stop: cutting them off"
            );
            Ok(())
        }
    }
}

/// The Health service's view of a server.
#[derive(Clone, Debug)]
pub struct HealthReporter {
    reporter: tonic_health::server::HealthReporter,
    services: Vec<String>,
}

impl HealthReporter {
    /// Every service not serving: what a stopping server tells its
    /// watchers and load balancers.
    pub async fn stopping(&self) {
        for s in &self.services {
            self.reporter
                .set_service_status(s, tonic_health::ServingStatus::NotServing)
                .await;
        }
    }
}

/// Health and reflection for `services`, all reported serving. Reflection
/// lists these services (and health and itself) only: the descriptor set
/// holds every service sweep has, and `sweep serve` runs no learner.
pub async fn health_and_reflection(
    services: &[&str],
) -> (
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
    // For clients (grpcio's among them) that ask the older version.
    tonic_reflection::server::v1alpha::ServerReflectionServer<
        impl tonic_reflection::server::v1alpha::ServerReflection,
    >,
    HealthReporter,
) {
    let (health, health_service) = tonic_health::server::health_reporter();
    for s in services {
        health
            .set_service_status(*s, tonic_health::ServingStatus::Serving)
            .await;
    }
    let reporter = HealthReporter {
        reporter: health,
        services: services.iter().map(|s| s.to_string()).collect(),
    };
    let builder = || {
        let mut b = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            // Each version adds its own descriptors only: both are listed, so
            // both are described, in either.
            .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(
                tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
            )
            .with_service_name("grpc.health.v1.Health")
            .with_service_name("grpc.reflection.v1.ServerReflection")
            .with_service_name("grpc.reflection.v1alpha.ServerReflection");
        for s in services.iter().filter(|s| !s.is_empty()) {
            b = b.with_service_name(*s);
        }
        b
    };
    let v1 = builder()
        .build_v1()
        .expect("the embedded descriptor sets are valid");
    let v1alpha = builder()
        .build_v1alpha()
        .expect("the embedded descriptor sets are valid");
    (health_service, v1, v1alpha, reporter)
}
