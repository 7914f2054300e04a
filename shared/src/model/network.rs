//! Either network kind behind one type: what actors, evaluation and the
//! policy service run, whichever kind a run trained.

use super::cnn::SmallCnn;
use super::format::ModelKind;
use super::mlp::{ACTIONS, PaperMlp};
use crate::observation::ObsLayout;

/// A Q-network's parameters and its inference kernel.
#[derive(Debug, Clone, PartialEq)]
pub enum Network {
    Mlp(PaperMlp),
    Cnn(SmallCnn),
}

impl From<PaperMlp> for Network {
    fn from(n: PaperMlp) -> Network {
        Network::Mlp(n)
    }
}

impl From<SmallCnn> for Network {
    fn from(n: SmallCnn) -> Network {
        Network::Cnn(n)
    }
}

impl Network {
    /// An initialised network of `kind` for `layout`, from `seed`; `filters`
    /// matters only to the CNN.
    pub fn init(
        kind: ModelKind,
        layout: &ObsLayout,
        hidden: usize,
        filters: usize,
        seed: u64,
    ) -> Network {
        match kind {
            ModelKind::PaperMlp => PaperMlp::init_sized(layout, hidden, seed).into(),
            ModelKind::Cnn => SmallCnn::init(layout, filters, hidden, seed).into(),
        }
    }

    pub fn kind(&self) -> ModelKind {
        match self {
            Network::Mlp(_) => ModelKind::PaperMlp,
            Network::Cnn(_) => ModelKind::Cnn,
        }
    }

    /// Inputs: the layout's flat length.
    pub fn inputs(&self) -> usize {
        match self {
            Network::Mlp(n) => n.inputs,
            Network::Cnn(n) => n.inputs,
        }
    }

    pub fn hidden(&self) -> usize {
        match self {
            Network::Mlp(n) => n.hidden,
            Network::Cnn(n) => n.hidden,
        }
    }

    /// All parameters in the kind's flat order.
    pub fn to_flat(&self) -> Vec<f32> {
        match self {
            Network::Mlp(n) => n.to_flat(),
            Network::Cnn(n) => n.to_flat(),
        }
    }

    /// The index of the first parameter that is not finite (or beyond
    /// ±1e30, as good as infinite), if one is: such a network is refused
    /// when its weights are decoded.
    pub fn first_non_finite(&self) -> Option<usize> {
        // The bound the weights format keeps: what passes here can be read back.
        self.to_flat()
            .iter()
            .position(|p| !super::format::in_range(*p))
    }

    /// Q-values of `obs.len() / inputs` observations into `out` (3 per row);
    /// a batch gives the bits of one observation at a time on every machine.
    pub fn q_batch(&self, obs: &[f32], out: &mut [f32]) {
        match self {
            Network::Mlp(n) => n.q_batch(obs, out),
            Network::Cnn(n) => n.q_batch(obs, out),
        }
    }

    /// Q-values of one observation.
    pub fn q_values(&self, obs: &[f32]) -> [f32; ACTIONS] {
        let mut q = [0f32; ACTIONS];
        self.q_batch(&obs[..self.inputs()], &mut q);
        q
    }

    /// What the network is, in words: "an MLP of 64 hidden units", "a CNN
    /// of 16 filters and 64 hidden units".
    pub fn describe(&self) -> String {
        match self {
            Network::Mlp(n) => describe(ModelKind::PaperMlp, n.hidden, 0),
            Network::Cnn(n) => describe(ModelKind::Cnn, n.hidden, n.filters),
        }
    }

    /// The MLP, if this is one.
    pub fn as_mlp(&self) -> Option<&PaperMlp> {
        match self {
            Network::Mlp(n) => Some(n),
            Network::Cnn(_) => None,
        }
    }
}

/// A network of `kind` and these sizes in words, as [`Network::describe`]
/// says it (`filters` matters only to the CNN).
pub fn describe(kind: ModelKind, hidden: usize, filters: usize) -> String {
    match kind {
        ModelKind::PaperMlp => format!("an MLP of {hidden} hidden units"),
        ModelKind::Cnn => format!("a CNN of {filters} filters and {hidden} hidden units"),
    }
}
