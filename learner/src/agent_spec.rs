//! Agents named on the command line: a classical one, or `dqn:PATH` for a checkpoint.

use shared::agents::{Agent, ClassicalAgent, DqnAgent};
use shared::model::{Header, Network, WeightsError, decode};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use thiserror::Error;

/// The file holding a checkpoint's network, inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "weights.sweepnet";

/// An agent to evaluate.
#[derive(Debug, Clone)]
pub enum AgentSpec {
    Classical(ClassicalAgent),
    Dqn {
        path: PathBuf,
        net: Arc<Network>,
        layout: shared::model::ObsLayout,
        version: u64,
        /// Of the file's bytes: a campaign's journal must not outlive the
        /// checkpoint its chunks were run with.
        digest: u64,
    },
}

#[derive(Debug, Error)]
pub enum AgentSpecError {
    #[error("{0}; or dqn:PATH for a trained checkpoint")]
    Unknown(String),
    #[error("dqn: needs a path, e.g. dqn:runs/paper/checkpoints/e3")]
    NoPath,
    #[error("{path}: cannot read the checkpoint: {reason}")]
    Read { path: String, reason: String },
    // The decode error is in the message, not a `source`: `{:#}` would
    // print it twice.
    #[error("{path}: {error}")]
    Weights { path: String, error: WeightsError },
}

/// Largest weights file read: far above any network a config can make, and
/// a bound on what a wrong path (a device, a huge file) can take.
pub const MAX_WEIGHTS_BYTES: u64 = 1 << 30;

/// Reads a weights file whole, refusing one larger than [`MAX_WEIGHTS_BYTES`].
pub fn read_weights(file: &Path) -> std::io::Result<Vec<u8>> {
    shared::bounded_read::read(file, MAX_WEIGHTS_BYTES)
}

/// The weights file of a checkpoint directory, or the file itself.
pub fn weights_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(WEIGHTS_FILE)
    } else {
        path.to_path_buf()
    }
}

/// Reads and decodes the network of a checkpoint directory or weights file:
/// its bytes, header and network. Typed, for the exit status: unreadable
/// (74) or not weights (65).
pub fn load_weights(path: &Path) -> Result<(Vec<u8>, Header, Network), AgentSpecError> {
    let file = weights_file(path);
    let bytes = read_weights(&file).map_err(|e| {
        let mut reason = e.to_string();
        let aside = crate::atomic::set_aside(path);
        if e.kind() == std::io::ErrorKind::NotFound && aside.is_dir() {
            reason += &format!(
                "; a write that was cut short left the previous checkpoint at {} \
                 (rename it back to use it)",
                aside.display()
            );
        }
        AgentSpecError::Read {
            path: file.display().to_string(),
            reason,
        }
    })?;
    let (header, net) = decode(&bytes).map_err(|error| AgentSpecError::Weights {
        path: file.display().to_string(),
        error,
    })?;
    Ok((bytes, header, net))
}

impl AgentSpec {
    /// Parses `NAME` or `dqn:PATH` (a checkpoint directory or its weights file).
    pub fn parse(s: &str) -> Result<AgentSpec, AgentSpecError> {
        if let Some(path) = s.strip_prefix("dqn:") {
            if path.is_empty() {
                return Err(AgentSpecError::NoPath);
            }
            return Self::load_dqn(Path::new(path));
        }
        s.parse()
            .map(AgentSpec::Classical)
            .map_err(AgentSpecError::Unknown)
    }

    fn load_dqn(path: &Path) -> Result<AgentSpec, AgentSpecError> {
        let (bytes, header, net) = load_weights(path)?;
        Ok(AgentSpec::Dqn {
            path: path.to_path_buf(),
            net: Arc::new(net),
            layout: header.layout,
            version: header.version,
            digest: actor::wire::fnv1a(&[&bytes]),
        })
    }

    pub fn name(&self) -> String {
        match self {
            AgentSpec::Classical(a) => a.name().to_string(),
            AgentSpec::Dqn { path, .. } => format!("dqn:{}", path.display()),
        }
    }

    /// A fresh agent; `epsilon` applies to networks only.
    pub fn build(&self, epsilon: f64) -> Box<dyn Agent> {
        match self {
            AgentSpec::Classical(a) => a.build(),
            AgentSpec::Dqn { net, layout, .. } => {
                Box::new(DqnAgent::new(net.clone(), *layout, epsilon))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::model::{ObsLayout, PaperMlp, encode};

    #[test]
    fn loads_checkpoints_and_refuses_bad_ones() {
        let dir = tempfile::tempdir().unwrap();
        let net = Network::from(PaperMlp::init(4));
        std::fs::write(
            dir.path().join(WEIGHTS_FILE),
            encode(&net, ObsLayout::paper(shared::View::Allocentric), 9),
        )
        .unwrap();
        let spec = AgentSpec::parse(&format!("dqn:{}", dir.path().display())).unwrap();
        match &spec {
            AgentSpec::Dqn {
                net: n,
                layout,
                version,
                ..
            } => {
                assert_eq!(**n, net);
                assert_eq!(*layout, ObsLayout::paper(shared::View::Allocentric));
                assert_eq!(*version, 9);
            }
            other => panic!("{other:?}"),
        }
        let bad = dir.path().join("bad.sweepnet");
        std::fs::write(&bad, b"SWEEPNET garbage").unwrap();
        let e = AgentSpec::parse(&format!("dqn:{}", bad.display()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.sweepnet") && e.contains("truncated"), "{e}");
        let e = AgentSpec::parse("dqn:/nonexistent/x")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/x") && e.contains("cannot read"),
            "{e}"
        );
        assert!(
            AgentSpec::parse("rumba")
                .unwrap_err()
                .to_string()
                .contains("dqn:PATH")
        );
    }

    #[test]
    fn a_checkpoint_left_aside_by_a_cut_write_is_named() {
        let base = tempfile::tempdir().unwrap();
        let best = base.path().join("best");
        std::fs::create_dir(crate::atomic::set_aside(&best)).unwrap();
        let e = AgentSpec::parse(&format!("dqn:{}", best.display()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(".best.old") && e.contains("rename it back"),
            "{e}"
        );
    }
}
