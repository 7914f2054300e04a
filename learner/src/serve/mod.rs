//! The learner's network side: the state its transports share, the gRPC
//! services and the shared-memory ingest.

pub mod grpc;
pub mod hub;
pub mod shm;
