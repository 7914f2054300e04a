//! The `sweep.v1` wire protocol between actors, the learner and policy clients:
//! the `.proto` files in `proto/sweep/v1/`, compiled to tonic and prost code.

#![allow(missing_debug_implementations, unused_qualifications, clippy::all)]

/// The generated `sweep.v1` messages, clients and servers.
pub mod v1 {
    tonic::include_proto!("sweep.v1");
}

/// The encoded descriptor set of `sweep.v1`, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/sweep_descriptor.bin"));
