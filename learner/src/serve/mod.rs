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
pub mod shm;
pub mod spin;
