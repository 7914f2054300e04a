//! Compiles `proto/sweep/v1/*.proto` with protox (pure Rust, no protoc) and
//! keeps the descriptor set for server reflection.

use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "proto/sweep/v1/learner.proto",
        "proto/sweep/v1/policy.proto",
    ];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["proto"])?;
    // compile_fds does not write the descriptor set that reflection needs.
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("sweep_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        // Ordered maps: `sweep status` and the metrics list the drop
        // reasons in the same order every time.
        .btree_map(".")
        .bytes(".sweep.v1.TransitionBatch.transitions")
        .bytes(".sweep.v1.Weights.weights")
        .bytes(".sweep.v1.PackedObservations.cells")
        .compile_fds(fds)?;
    Ok(())
}
