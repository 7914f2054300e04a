//! The Q-networks as plain numbers (the paper's MLP and a small CNN): their
//! parameters, fast inference kernels for actors, the versioned weights
//! format and the safetensors export.
//!
//! Training happens in the learner (burn); everything that only *uses* a
//! network (actors, evaluation, the policy service) runs this kernel over the
//! same parameters, so it needs neither burn nor autodiff.

mod cnn;
mod format;
mod mlp;
mod network;
mod safetensors;

pub use cnn::{FILTERS, MAX_FILTERS, SIDE2, SmallCnn, planes};
pub use format::{
    FORMAT_VERSION, Header, ModelKind, ObsLayout, WeightsError, decode, encode, weights_version,
};
pub use mlp::{ACTIONS, HIDDEN, INPUTS, PaperMlp, argmax};
pub use network::{Network, describe};
pub use safetensors::to_safetensors;
