//! The DQN update: the network in burn (the paper's MLP or the small CNN),
//! Huber loss on the taken action, Adam, a target network; Double and
//! Dueling DQN as options.

use crate::replay::Batch;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::activation::relu;
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use shared::model::{ACTIONS, Network, ObsLayout, PaperMlp};
use shared::observation::choose;
use thiserror::Error;

mod adam;
mod cnn;

use adam::FusedAdam;
use cnn::CnnNet;

/// The paper's network as a burn module: 82 → 64 ReLU → 3.
///
/// The first layer's bias is the last row of its weight matrix, fed by a
/// constant 1 appended to each observation: the same function, one fewer
/// parameter for Adam and one fewer broadcast add per update, which matter
/// at this size (burn's cost is per operation, not per FLOP).
///
/// Dueling (Wang et al. 2016): the head has a fourth output, the state's
/// value V, and Q = V + A - mean(A). That is still linear in the hidden
/// layer, so [`Online::params`] folds it into an ordinary 3-output head:
/// actors, checkpoints and the target network never know the difference.
#[derive(Module, Debug)]
pub struct MlpNet {
    l1: Linear,
    l2: Linear,
}

impl MlpNet {
    /// An untrained network for `layout`, to load a record into.
    fn template(layout: &ObsLayout, hidden: usize, dueling: bool, device: &Device) -> MlpNet {
        MlpNet {
            l1: LinearConfig::new(layout.inputs() + 1, hidden)
                .with_bias(false)
                .init(device),
            l2: LinearConfig::new(hidden, head_outputs(dueling)).init(device),
        }
    }

    /// The network computing exactly `p`'s Q-values.
    fn from_params(p: &PaperMlp, dueling: bool, device: &Device) -> MlpNet {
        MlpNet {
            l1: bias_as_row(&p.w1, &p.b1, device),
            l2: head(&p.w2, &p.b2, dueling, device),
        }
    }

    fn params(&self, layout: &ObsLayout) -> PaperMlp {
        let (w1, b1) = row_as_bias(&self.l1);
        let (w2, b2) = head_params(&self.l2);
        PaperMlp {
            inputs: layout.inputs(),
            exact: layout.exact_inputs(),
            hidden: b1.len(),
            w1,
            b1,
            w2,
            b2,
        }
    }

    /// The head's outputs of `x`, whose rows are observations followed by a 1.
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.l2.forward(relu(self.l1.forward(x)))
    }
}

/// The online network, of either kind (one per learner: its size is no matter).
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
enum Online {
    Mlp(MlpNet),
    Cnn(CnnNet),
}

impl Online {
    /// The network computing exactly `net`'s Q-values.
    fn from_params(net: &Network, dueling: bool, device: &Device) -> Online {
        match net {
            Network::Mlp(p) => Online::Mlp(MlpNet::from_params(p, dueling, device)),
            Network::Cnn(c) => Online::Cnn(CnnNet::from_params(c, dueling, device)),
        }
    }

    fn params(&self, layout: &ObsLayout) -> Network {
        match self {
            Online::Mlp(m) => m.params(layout).into(),
            Online::Cnn(c) => c.params(layout).into(),
        }
    }

    /// Q-values of `x`, whose rows are observations followed by a 1.
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        dueling_q(match self {
            Online::Mlp(m) => m.forward(x),
            Online::Cnn(c) => c.forward(x),
        })
    }

    fn record_bytes(&self) -> Result<Bytes, burn::store::RecordError> {
        match self {
            Online::Mlp(m) => m.clone().into_record().into_bytes(),
            Online::Cnn(c) => c.clone().into_record().into_bytes(),
        }
    }
}

/// Q of a head's outputs: the outputs themselves, or with a dueling head
/// (V, A...) V + A - mean(A).
fn dueling_q(y: Tensor<2>) -> Tensor<2> {
    if y.dims()[1] == ACTIONS {
        return y;
    }
    let v = y.clone().narrow(1, 0, 1);
    let a = y.narrow(1, 1, ACTIONS);
    a.clone() - a.mean_dim(1) + v
}

fn head_outputs(dueling: bool) -> usize {
    if dueling { ACTIONS + 1 } else { ACTIONS }
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Param<Tensor<D>> {
    Param::from_tensor(Tensor::from_data(TensorData::new(v, shape), device))
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the network's parameters are f32 tensors")
}

/// A hidden layer (input-major weights `w`, biases `b`) whose bias is the
/// last row of its weights, fed by the constant 1 at the end of each row.
fn bias_as_row(w: &[f32], b: &[f32], device: &Device) -> Linear {
    Linear {
        weight: tensor([w, b].concat(), [w.len() / b.len() + 1, b.len()], device),
        bias: None,
    }
}

/// The weights and biases of a [`bias_as_row`] layer.
fn row_as_bias(l: &Linear) -> (Vec<f32>, Vec<f32>) {
    let outputs = l.weight.val().dims()[1];
    let mut w = values(l.weight.val());
    let b = w.split_off(w.len() - outputs);
    (w, b)
}

/// The head computing exactly the 3-output head `w`, `b` (see [`unfold_head`]).
fn head(w: &[f32], b: &[f32], dueling: bool, device: &Device) -> Linear {
    let (w, b) = unfold_head(w, b, dueling);
    let outputs = head_outputs(dueling);
    let rows = w.len() / outputs;
    Linear {
        weight: tensor(w, [rows, outputs], device),
        bias: Some(tensor(b, [outputs], device)),
    }
}

/// A trained head's parameters as the 3-output head it computes.
fn head_params(l: &Linear) -> (Vec<f32>, Vec<f32>) {
    fold_head(
        values(l.weight.val()),
        values(l.bias.as_ref().expect("the head has a bias").val()),
    )
}

/// A 3-output head (`hidden` rows of 3, then 3 biases) as the head to train:
/// itself, or a dueling head whose V is the mean of the row and whose A is
/// the row itself (so A - mean(A) + V = Q).
fn unfold_head(w: &[f32], b: &[f32], dueling: bool) -> (Vec<f32>, Vec<f32>) {
    if !dueling {
        return (w.to_vec(), b.to_vec());
    }
    let mut wd = Vec::with_capacity(w.len() / ACTIONS * (ACTIONS + 1));
    for row in w.chunks_exact(ACTIONS) {
        wd.push(row.iter().sum::<f32>() / ACTIONS as f32);
        wd.extend_from_slice(row);
    }
    let mut bd = vec![b.iter().sum::<f32>() / ACTIONS as f32];
    bd.extend_from_slice(b);
    (wd, bd)
}

/// A trained head as the 3-output head it computes.
fn fold_head(w: Vec<f32>, b: Vec<f32>) -> (Vec<f32>, Vec<f32>) {
    if b.len() == ACTIONS {
        return (w, b);
    }
    (
        w.chunks_exact(ACTIONS + 1).flat_map(fold_dueling).collect(),
        fold_dueling(&b).to_vec(),
    )
}

/// One row of a dueling head (V, A...) as the Q head it computes.
fn fold_dueling(row: &[f32]) -> [f32; ACTIONS] {
    let (v, a) = (row[0], &row[1..]);
    let mean = a.iter().sum::<f32>() / ACTIONS as f32;
    std::array::from_fn(|k| v + a[k] - mean)
}

/// Observations as rows with the constant 1 appended, for [`QNet::forward`].
fn augmented(obs: &[f32], inputs: usize, out: &mut Vec<f32>) {
    out.clear();
    for row in obs.chunks_exact(inputs) {
        out.extend_from_slice(row);
        out.push(1.0);
    }
}

/// Hyper-parameters of the update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    /// Discount γ.
    pub gamma: f32,
    /// Adam's learning rate (the paper: 2e-4).
    pub learning_rate: f64,
    /// Adam's ε (PyTorch's default; burn's is 1e-5).
    pub adam_epsilon: f32,
    /// Huber loss threshold.
    pub huber_delta: f32,
    /// Copy the online network to the target network every this many updates.
    pub target_sync: u64,
    /// Double DQN: the online network picks the next action, the target rates it.
    pub double: bool,
    /// Dueling DQN: a value and an advantage head (folded into one for actors).
    #[serde(default)]
    pub dueling: bool,
}

impl DqnConfig {
    /// Refuses values that would train nothing, or nonsense, without a word.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err(format!("dqn.gamma must be from 0 to 1, not {}", self.gamma));
        }
        for (name, v) in [
            ("dqn.learning_rate", self.learning_rate),
            ("dqn.adam_epsilon", f64::from(self.adam_epsilon)),
            ("dqn.huber_delta", f64::from(self.huber_delta)),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{name} must be a positive number, not {v}"));
            }
        }
        Ok(())
    }
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            gamma: 0.99,
            learning_rate: 2e-4,
            adam_epsilon: 1e-8,
            huber_delta: 1.0,
            target_sync: 500,
            double: false,
            dueling: false,
        }
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    pub loss: f32,
    /// Mean Q of the taken actions.
    pub mean_q: f32,
}

#[derive(Debug, Error)]
pub enum DqnStateError {
    #[error("the saved training state is damaged: {0}")]
    Damaged(String),
    /// Sound, but not the network the configuration describes.
    #[error("{0}")]
    Mismatch(String),
}

/// The learner's networks and optimizer.
pub struct Dqn {
    config: DqnConfig,
    layout: ObsLayout,
    device: Device,
    online: Option<Online>,
    /// The target network, evaluated with the actors' kernel (no autodiff).
    target: Network,
    optim: ModuleOptimizer,
    updates: u64,
    targets: Vec<f32>,
    q_next: Vec<f32>,
    /// The online network's Q-values of s' (Double DQN's choice).
    q_choose: Vec<f32>,
    grad_q: Vec<f32>,
    /// Q(s, a) - target of each sample of the last update.
    td: Vec<f32>,
}

impl std::fmt::Debug for Dqn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dqn")
            .field("config", &self.config)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}

/// The device training runs on: burn's `flex` CPU backend, or NdArray with
/// the `ndarray` feature.
fn training_device() -> Device {
    #[cfg(feature = "ndarray")]
    #[allow(deprecated)]
    let device = Device::ndarray();
    #[cfg(not(feature = "ndarray"))]
    let device = Device::flex();
    device.autodiff()
}

fn optimizer(config: &DqnConfig) -> ModuleOptimizer {
    FusedAdam::init(config.adam_epsilon)
}

impl Dqn {
    /// A learner for `layout` starting from `init` (online and target alike).
    pub fn new(config: DqnConfig, layout: ObsLayout, init: &Network) -> Dqn {
        assert_eq!(
            init.inputs(),
            layout.inputs(),
            "the network fits the layout"
        );
        let device = training_device();
        Dqn {
            config,
            layout,
            online: Some(Online::from_params(init, config.dueling, &device)),
            target: init.clone(),
            optim: optimizer(&config),
            device,
            updates: 0,
            targets: Vec::new(),
            q_next: Vec::new(),
            q_choose: Vec::new(),
            grad_q: Vec::new(),
            td: Vec::new(),
        }
    }

    pub fn config(&self) -> &DqnConfig {
        &self.config
    }

    /// The observation layout the networks take.
    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// Updates done so far: the weights version.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn online(&self) -> &Online {
        self.online
            .as_ref()
            .expect("the online network is always present between updates")
    }

    /// The online network's parameters, for actors and checkpoints.
    pub fn params(&self) -> Network {
        self.online().params(&self.layout)
    }

    /// One gradient step on `batch`.
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        let n = batch.len();
        let c = self.config;
        // Targets y = r + γ^steps · (not terminal) · Q_target(s', a'), where
        // steps is how many rewards r sums (n-step returns), without autodiff.
        self.q_next.resize(n * ACTIONS, 0.0);
        self.target.q_batch(&batch.next_obs, &mut self.q_next);
        // Double DQN: the online network picks the next action (one batched
        // call, the same bits as one observation at a time).
        if c.double {
            self.q_choose.resize(n * ACTIONS, 0.0);
            self.params().q_batch(&batch.next_obs, &mut self.q_choose);
        }
        let inputs = self.layout.inputs();
        self.targets.clear();
        for i in 0..n {
            let next = &self.q_next[i * ACTIONS..(i + 1) * ACTIONS];
            // A masked `forward` is no action the policy could take in s'.
            let blocked = batch.next_blocked[i];
            let picker = if c.double {
                &self.q_choose[i * ACTIONS..(i + 1) * ACTIONS]
            } else {
                next
            };
            let best = next[choose(picker, blocked)];
            let discount = c.gamma.powi(i32::from(batch.steps[i]));
            self.targets
                .push(batch.rewards[i] + discount * batch.not_terminal[i] * best);
        }
        let dev = self.device.clone();
        let mut x = Vec::with_capacity(n * (inputs + 1));
        augmented(&batch.obs, inputs, &mut x);
        let x = Tensor::<2>::from_data(TensorData::new(x, [n, inputs + 1]), &dev);
        let online = self.online.take().expect("present");
        let q = online.forward(x);
        // The Huber loss and its gradient with respect to Q are cheap to get
        // by hand; handing burn only `sum(q · g)` (with g held constant) gives
        // the same parameter gradients through a much smaller graph.
        let q_values = q
            .clone()
            .into_data()
            .try_into_vec::<f32>()
            .expect("Q-values are f32");
        let (loss_value, mean_q) = self.huber_gradient(batch, &q_values);
        let g = Tensor::<2>::from_data(TensorData::new(self.grad_q.clone(), [n, ACTIONS]), &dev);
        let loss = (q * g).sum().backward();
        let lr = c.learning_rate;
        self.online = Some(match online {
            Online::Mlp(m) => {
                let grads = GradientsParams::from_grads(loss, &m);
                Online::Mlp(self.optim.step(lr, m, grads))
            }
            Online::Cnn(m) => {
                let grads = GradientsParams::from_grads(loss, &m);
                Online::Cnn(self.optim.step(lr, m, grads))
            }
        });
        self.updates += 1;
        if self.updates.is_multiple_of(c.target_sync.max(1)) {
            self.target = self.params();
        }
        UpdateStats {
            loss: loss_value,
            mean_q,
        }
    }

    /// The TD errors (Q(s, a) - target) of the last update's samples, in
    /// batch order: prioritized replay's new priorities.
    pub fn td_errors(&self) -> &[f32] {
        &self.td
    }

    /// Fills `grad_q` with dL/dQ of the mean Huber loss on the taken actions,
    /// each sample weighted (zero elsewhere); returns the loss and the mean
    /// Q of those actions.
    fn huber_gradient(&mut self, batch: &Batch, q: &[f32]) -> (f32, f32) {
        let n = batch.len();
        let delta = self.config.huber_delta;
        let scale = 1.0 / n as f32;
        self.grad_q.clear();
        self.grad_q.resize(n * ACTIONS, 0.0);
        let (mut loss, mut sum_q) = (0f64, 0f64);
        self.td.clear();
        for i in 0..n {
            let a = usize::try_from(batch.actions[i]).expect("actions are 0..3");
            let qa = q[i * ACTIONS + a];
            let d = qa - self.targets[i];
            self.td.push(d);
            let w = batch.weights[i];
            loss += f64::from(w)
                * f64::from(if d.abs() <= delta {
                    0.5 * d * d
                } else {
                    delta * (d.abs() - 0.5 * delta)
                });
            sum_q += f64::from(qa);
            self.grad_q[i * ACTIONS + a] = d.clamp(-delta, delta) * scale * w;
        }
        ((loss / n as f64) as f32, (sum_q / n as f64) as f32)
    }

    /// Everything needed to continue exactly: online network (with its
    /// parameter ids, which key the optimizer state), optimizer, target, count.
    pub fn save_state(&self) -> Result<Vec<u8>, DqnStateError> {
        let damaged = |e: burn::store::RecordError| DqnStateError::Damaged(e.to_string());
        let online = self.online().record_bytes().map_err(damaged)?;
        let optim = self.optim.into_bytes().map_err(damaged)?;
        let target = shared::model::encode(&self.target, self.layout, 0);
        let mut out = Vec::new();
        out.extend_from_slice(&self.updates.to_le_bytes());
        for part in [&online[..], &optim[..], &target[..]] {
            out.extend_from_slice(&(part.len() as u64).to_le_bytes());
            out.extend_from_slice(part);
        }
        Ok(out)
    }

    /// The learner saved by [`Dqn::save_state`], with `config`.
    pub fn load_state(config: DqnConfig, bytes: &[u8]) -> Result<Dqn, DqnStateError> {
        let bad = |what: &str| DqnStateError::Damaged(what.to_string());
        let mut at = 0usize;
        let mut take = |n: usize| -> Result<&[u8], DqnStateError> {
            let end = at.checked_add(n).ok_or_else(|| bad("truncated"))?;
            let s = bytes.get(at..end).ok_or_else(|| bad("truncated"))?;
            at += n;
            Ok(s)
        };
        let updates = u64::from_le_bytes(take(8)?.try_into().map_err(|_| bad("count"))?);
        let mut parts = Vec::new();
        for _ in 0..3 {
            let len = u64::from_le_bytes(take(8)?.try_into().map_err(|_| bad("length"))?);
            let len = usize::try_from(len).map_err(|_| bad("length"))?;
            parts.push(take(len)?.to_vec());
        }
        let device = training_device();
        // The target's header names the layout the online network has.
        let (header, target) =
            shared::model::decode(&parts[2]).map_err(|e| DqnStateError::Damaged(e.to_string()))?;
        let layout = header.layout;
        let record = || {
            ModuleRecord::from_bytes(Bytes::from_bytes_vec(parts[0].clone()))
                .map_err(|e| DqnStateError::Damaged(e.to_string()))
        };
        // The record read (the state's CRC held): one that does not load is
        // of another network than the configuration's.
        let loaded = |e: burn::store::RecordError| {
            DqnStateError::Mismatch(format!(
                "its networks do not load as the configuration's: {e} (dqn.dueling, the \
                 model or the layout changed?)"
            ))
        };
        let mismatch = |got: String, want: String| {
            DqnStateError::Mismatch(format!(
                "its online network is {got}, the configuration's {want} (dqn.dueling \
                 or the layout changed?)"
            ))
        };
        let hidden = target.hidden();
        let head = [hidden, head_outputs(config.dueling)];
        let online = match &target {
            Network::Mlp(_) => {
                let m = MlpNet::template(&layout, hidden, config.dueling, &device)
                    .try_load_record(record()?)
                    .map_err(loaded)?;
                let shapes = (m.l1.weight.val().dims(), m.l2.weight.val().dims());
                let want = ([layout.inputs() + 1, hidden], head);
                if shapes != want {
                    return Err(mismatch(format!("{shapes:?}"), format!("{want:?}")));
                }
                Online::Mlp(m)
            }
            Network::Cnn(t) => {
                let m = CnnNet::template(&layout, t.filters, hidden, config.dueling, &device)
                    .try_load_record(record()?)
                    .map_err(loaded)?;
                let shapes = m.shapes();
                let want = (
                    [t.filters, t.planes, 3, 3],
                    [t.dense_inputs() + 1, hidden],
                    head,
                );
                if shapes != want {
                    return Err(mismatch(format!("{shapes:?}"), format!("{want:?}")));
                }
                Online::Cnn(m)
            }
        };
        parts.remove(0);
        let optim = optimizer(&config)
            .from_bytes(Bytes::from_bytes_vec(parts.remove(0)))
            .map_err(|e| DqnStateError::Damaged(e.to_string()))?;
        Ok(Dqn {
            config,
            layout,
            device,
            online: Some(online),
            target,
            optim,
            updates,
            targets: Vec::new(),
            q_next: Vec::new(),
            q_choose: Vec::new(),
            grad_q: Vec::new(),
            td: Vec::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Replay;
    use shared::SweepRng;

    use shared::model::{INPUTS, argmax};

    const PAPER: ObsLayout = ObsLayout::paper(shared::View::Egocentric);

    fn replay() -> Replay {
        Replay::synthetic(256, 5)
    }

    /// Trains `dqn` on one batch `updates` times; the loss must halve.
    fn fits_one_batch(dqn: &mut Dqn, updates: usize) -> Batch {
        fits_one_batch_of(dqn, &PAPER, updates)
    }

    fn fits_one_batch_of(dqn: &mut Dqn, layout: &ObsLayout, updates: usize) -> Batch {
        let mut batch = Batch::default();
        replay().sample(64, layout, &mut SweepRng::new(1), &mut batch);
        let first = dqn.update(&batch);
        for _ in 0..updates {
            dqn.update(&batch);
        }
        let last = dqn.update(&batch);
        assert!(
            last.loss < first.loss * 0.5,
            "{} -> {}",
            first.loss,
            last.loss
        );
        batch
    }

    #[test]
    fn updates_reduce_the_loss_and_match_the_kernel() {
        let init: Network = PaperMlp::init(3).into();
        let mut dqn = Dqn::new(
            DqnConfig {
                gamma: 0.0,
                learning_rate: 1e-3,
                ..DqnConfig::default()
            },
            PAPER,
            &init,
        );
        assert_eq!(
            dqn.params(),
            init,
            "burn holds exactly the initial parameters"
        );
        let batch = fits_one_batch(&mut dqn, 300);
        assert_eq!(dqn.updates(), 302);
        // With γ = 0 the targets are the rewards: Q of the taken action learns them.
        let net = dqn.params();
        let q = net.q_values(&batch.obs[..INPUTS]);
        assert!((q[batch.actions[0] as usize] - batch.rewards[0]).abs() < 0.5);
    }

    #[test]
    fn targets_discount_n_steps_leave_out_a_masked_forward_and_double_picks_online() {
        let init: Network = PaperMlp::init(4).into();
        for double in [false, true] {
            let config = DqnConfig {
                gamma: 0.9,
                double,
                target_sync: 1_000_000,
                learning_rate: 1e-2,
                huber_delta: 0.5,
                ..DqnConfig::default()
            };
            let mut dqn = Dqn::new(config, PAPER, &init);
            let (r, mut batch, mut rng) = (replay(), Batch::default(), SweepRng::new(2));
            // The online network moves away from the target, which stays
            // the initial one.
            for _ in 0..30 {
                r.sample(64, &PAPER, &mut rng, &mut batch);
                dqn.update(&batch);
            }
            r.sample(64, &PAPER, &mut rng, &mut batch);
            let n = batch.len();
            for i in 0..n {
                batch.steps[i] = [1, 2, 3][i % 3];
                batch.not_terminal[i] = if i % 4 == 3 { 0.0 } else { 1.0 };
                batch.next_blocked[i] = i % 2 == 1;
                batch.weights[i] = 0.25 + i as f32 / n as f32;
            }
            let online = dqn.params();
            assert_ne!(online, init);
            let (mut masked, mut double_differs) = (0, 0);
            let best = |q: &[f32; ACTIONS], among: &[usize]| {
                *among
                    .iter()
                    .max_by(|&&x, &&y| q[x].total_cmp(&q[y]))
                    .unwrap()
            };
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let next = &batch.next_obs[i * INPUTS..(i + 1) * INPUTS];
                    let (qt, qo) = (init.q_values(next), online.q_values(next));
                    let picker = if double { &qo } else { &qt };
                    let among: &[usize] = if batch.next_blocked[i] {
                        &[1, 2]
                    } else {
                        &[0, 1, 2]
                    };
                    let a = best(picker, among);
                    masked += usize::from(batch.next_blocked[i] && best(picker, &[0, 1, 2]) == 0);
                    double_differs += usize::from(a != best(&qt, among));
                    let discount = 0.9f32.powi(i32::from(batch.steps[i]));
                    batch.rewards[i] + discount * batch.not_terminal[i] * qt[a]
                })
                .collect();
            // The cases under test happen in this batch.
            assert!(masked > 0, "no masked forward would have been picked");
            assert_eq!(double_differs > 0, double, "double: {double}");
            let q: Vec<f32> = (0..n)
                .map(|i| {
                    online.q_values(&batch.obs[i * INPUTS..(i + 1) * INPUTS])
                        [batch.actions[i] as usize]
                })
                .collect();
            let stats = dqn.update(&batch);
            let mut loss = 0f32;
            for i in 0..n {
                let d = q[i] - want[i];
                let got = dqn.td_errors()[i];
                assert!((got - d).abs() < 1e-4, "sample {i}: {got} vs {d}");
                let h = if d.abs() <= 0.5 {
                    0.5 * d * d
                } else {
                    0.5 * (d.abs() - 0.25)
                };
                loss += batch.weights[i] * h / n as f32;
            }
            assert!((stats.loss - loss).abs() < 1e-4, "{} vs {loss}", stats.loss);
        }
    }

    #[test]
    fn a_sample_of_weight_zero_moves_nothing_and_the_target_syncs_every_k_updates() {
        let init: Network = PaperMlp::init(5).into();
        let config = DqnConfig {
            target_sync: 3,
            learning_rate: 1e-2,
            ..DqnConfig::default()
        };
        let (mut a, mut b) = (
            Dqn::new(config, PAPER, &init),
            Dqn::new(config, PAPER, &init),
        );
        let mut batch = Batch::default();
        replay().sample(64, &PAPER, &mut SweepRng::new(3), &mut batch);
        batch.weights[5] = 0.0;
        // The same batch but for the target of the sample that weighs nothing.
        let mut other = batch.clone();
        other.rewards[5] += 100.0;
        for k in 1..=7 {
            let (before, target) = (a.params(), a.target.clone());
            a.update(&batch);
            b.update(&other);
            assert_ne!(a.params(), before, "update {k} moves the network");
            assert_eq!(a.params(), b.params(), "update {k}");
            if k % 3 == 0 {
                assert_eq!(a.target, a.params(), "synced at update {k}");
            } else {
                assert_eq!(a.target, target, "not synced at update {k}");
            }
        }
        batch.weights[5] = 1.0;
        other.weights[5] = 1.0;
        a.update(&batch);
        b.update(&other);
        assert_ne!(a.params(), b.params(), "a sample that weighs counts");
    }

    /// The update through burn's own Huber loss on gathered Q-values, which
    /// the hand-made gradient replaces.
    fn reference_update(dqn: &mut Dqn, batch: &Batch) {
        use burn::nn::loss::{HuberLossConfig, Reduction};
        use burn::tensor::Int;
        let n = batch.len();
        let dev = dqn.device.clone();
        let mut q_next = vec![0f32; n * ACTIONS];
        dqn.target.q_batch(&batch.next_obs, &mut q_next);
        let y: Vec<f32> = (0..n)
            .map(|i| {
                let next = &q_next[i * ACTIONS..(i + 1) * ACTIONS];
                batch.rewards[i] + dqn.config.gamma * batch.not_terminal[i] * next[argmax(next)]
            })
            .collect();
        let mut x = Vec::new();
        augmented(&batch.obs, INPUTS, &mut x);
        let x = Tensor::<2>::from_data(TensorData::new(x, [n, INPUTS + 1]), &dev);
        let a = Tensor::<2, Int>::from_data(TensorData::new(batch.actions.clone(), [n, 1]), &dev);
        let y = Tensor::<2>::from_data(TensorData::new(y, [n, 1]), &dev);
        let Some(Online::Mlp(online)) = dqn.online.take() else {
            panic!("an MLP")
        };
        let q = online.forward(x).gather(1, a);
        let loss =
            HuberLossConfig::new(dqn.config.huber_delta)
                .init()
                .forward(q, y, Reduction::Mean);
        let grads = GradientsParams::from_grads(loss.backward(), &online);
        dqn.online = Some(Online::Mlp(dqn.optim.step(
            dqn.config.learning_rate,
            online,
            grads,
        )));
    }

    #[test]
    fn the_hand_made_loss_gradient_is_burns_huber_gradient() {
        let init: Network = PaperMlp::init(6).into();
        // A large learning rate and small δ, so both Huber branches matter
        // and any gradient difference shows in the parameters.
        let config = DqnConfig {
            learning_rate: 1e-2,
            huber_delta: 0.3,
            ..DqnConfig::default()
        };
        let r = replay();
        let mut batch = Batch::default();
        let (mut ours, mut theirs) = (
            Dqn::new(config, PAPER, &init),
            Dqn::new(config, PAPER, &init),
        );
        let mut rng = SweepRng::new(8);
        for _ in 0..20 {
            r.sample(64, &PAPER, &mut rng, &mut batch);
            ours.update(&batch);
            reference_update(&mut theirs, &batch);
        }
        let (a, b) = (ours.params().to_flat(), theirs.params().to_flat());
        let worst = worst_difference(&a, &b);
        let moved = worst_difference(&a, &init.to_flat());
        assert!(moved > 0.05, "the networks should move: {moved}");
        assert!(worst < 1e-5, "parameters differ by up to {worst}");
    }

    #[test]
    fn a_dueling_network_starts_as_its_init_learns_and_folds_for_actors() {
        let init: Network = PaperMlp::init(3).into();
        let config = DqnConfig {
            gamma: 0.0,
            learning_rate: 1e-3,
            dueling: true,
            ..DqnConfig::default()
        };
        let mut dqn = Dqn::new(config, PAPER, &init);
        let start = dqn.params();
        let worst = worst_difference(&start.to_flat(), &init.to_flat());
        assert!(worst < 1e-5, "the folded head is the initial one: {worst}");
        let batch = fits_one_batch(&mut dqn, 300);
        // The folded network (what actors run) gives burn's Q-values.
        let net = dqn.params();
        let (q, burn_q) = both_q(&dqn, &batch);
        for (a, b) in q.iter().zip(&burn_q) {
            assert!((a - b).abs() < 1e-4, "{q:?} vs {burn_q:?}");
        }
        // And it resumes as a dueling network.
        let state = dqn.save_state().unwrap();
        let back = Dqn::load_state(config, &state).unwrap();
        assert_eq!(back.params(), net);
    }

    #[test]
    fn a_larger_network_trains_matches_the_kernel_and_resumes() {
        let init: Network = PaperMlp::init_sized(&PAPER, 128, 5).into();
        let config = DqnConfig {
            gamma: 0.0,
            learning_rate: 1e-3,
            ..DqnConfig::default()
        };
        let mut dqn = Dqn::new(config, PAPER, &init);
        assert_eq!(dqn.params(), init);
        fits_one_batch(&mut dqn, 200);
        let net = dqn.params();
        assert_eq!(net.hidden(), 128);
        let state = dqn.save_state().unwrap();
        assert_eq!(Dqn::load_state(config, &state).unwrap().params(), net);
    }

    #[test]
    fn saved_state_continues_exactly() {
        let init: Network = PaperMlp::init(4).into();
        let config = DqnConfig {
            target_sync: 3,
            double: true,
            ..DqnConfig::default()
        };
        let r = replay();
        let mut batch = Batch::default();
        let mut a = Dqn::new(config, PAPER, &init);
        let mut rng = SweepRng::new(2);
        for _ in 0..5 {
            r.sample(32, &PAPER, &mut rng, &mut batch);
            a.update(&batch);
        }
        let state = a.save_state().unwrap();
        let mut b = Dqn::load_state(config, &state).unwrap();
        for _ in 0..5 {
            r.sample(32, &PAPER, &mut rng, &mut batch);
            a.update(&batch);
            b.update(&batch);
        }
        assert_eq!(a.params(), b.params());
        assert_eq!(a.updates(), b.updates());
        assert!(Dqn::load_state(config, &state[..state.len() / 2]).is_err());
    }

    /// The largest elementwise difference of two parameter vectors.
    fn worst_difference(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    }

    /// The kernel's Q-values of the first observation of `batch`, and burn's.
    fn both_q(dqn: &Dqn, batch: &Batch) -> ([f32; ACTIONS], Vec<f32>) {
        let inputs = dqn.layout.inputs();
        let mut x = Vec::new();
        augmented(&batch.obs[..inputs], inputs, &mut x);
        let x = Tensor::<2>::from_data(TensorData::new(x, [1, inputs + 1]), &dqn.device);
        let burn_q = dqn
            .online()
            .forward(x)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        (dqn.params().q_values(&batch.obs[..inputs]), burn_q)
    }

    #[test]
    fn a_cnn_starts_as_its_init_learns_matches_the_kernel_and_resumes() {
        let layout: ObsLayout = "egocentric+split+frontier+bump+coarse=1".parse().unwrap();
        for dueling in [false, true] {
            let init: Network = shared::model::SmallCnn::init(&layout, 16, 32, 3).into();
            let config = DqnConfig {
                gamma: 0.0,
                learning_rate: 1e-3,
                dueling,
                target_sync: 7,
                ..DqnConfig::default()
            };
            let mut dqn = Dqn::new(config, layout, &init);
            let start = dqn.params();
            let worst = worst_difference(&start.to_flat(), &init.to_flat());
            assert!(worst < 1e-5, "burn holds the initial CNN: {worst}");
            let batch = fits_one_batch_of(&mut dqn, &layout, 150);
            let (q, burn_q) = both_q(&dqn, &batch);
            for (a, b) in q.iter().zip(&burn_q) {
                assert!(
                    (a - b).abs() < 1e-4,
                    "dueling {dueling}: {q:?} vs {burn_q:?}"
                );
            }
            let net = dqn.params();
            assert_eq!(net.kind(), shared::model::ModelKind::Cnn);
            // Resumed, it continues exactly as the uninterrupted one.
            let state = dqn.save_state().unwrap();
            let mut back = Dqn::load_state(config, &state).unwrap();
            assert_eq!(back.params(), net);
            let mut rng = SweepRng::new(5);
            let mut other = Batch::default();
            for _ in 0..3 {
                replay().sample(32, &layout, &mut rng, &mut other);
                dqn.update(&other);
                back.update(&other);
            }
            assert_eq!(back.params(), dqn.params());
            // Under the other head it is refused by name, not misread.
            let flipped = DqnConfig {
                dueling: !dueling,
                ..config
            };
            let err = Dqn::load_state(flipped, &state).unwrap_err().to_string();
            assert!(err.contains("dueling"), "{err}");
        }
    }
}
