//! The learner's network side: the state its transports share, the gRPC
//! services (Learner, Policy) and the shared-memory ingest.

pub mod command;
pub mod drive;
pub mod grpc;
pub mod hub;
pub mod live;
pub mod observation;
pub mod policy;
pub mod security;
pub mod server;
pub mod shm;
pub mod spin;

/// Resolves once `stopping` turns true (never, if its sender is gone): what
/// Drive sessions and actor streams wait on to end when a server shuts down.
pub async fn stopped(rx: &mut tokio::sync::watch::Receiver<bool>) {
    while !*rx.borrow_and_update() {
        if rx.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
