//! The paper's network, 82 → 64 ReLU → 3, as parameters and a forward pass;
//! wider observation layouts give it more inputs, and a larger MLP more
//! hidden units (a multiple of 32, up to 256); nothing else changes.

use crate::SweepRng;
use crate::env::OBS_LEN;
use crate::observation::ObsLayout;

/// Inputs of the paper's layout.
pub const INPUTS: usize = OBS_LEN;
/// Hidden units of the paper's network.
pub const HIDDEN: usize = 64;
/// The most hidden units a network may have.
pub const MAX_HIDDEN: usize = 256;
pub const ACTIONS: usize = 3;

/// Observations evaluated together by the batched kernel.
const TILE: usize = 3;
/// Hidden units summed together (four vectors of eight).
const BLOCK: usize = 32;

/// Parameters of the paper's MLP. Weights are input-major (`w1[i * hidden + j]`
/// connects input `i` to hidden unit `j`), as burn's `Linear` stores them;
/// PyTorch's layout is the transpose.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperMlp {
    /// Inputs (the layout's flat length).
    pub inputs: usize,
    /// The leading inputs whose values are small integers (see `q_batch`).
    pub exact: usize,
    /// Hidden units: 64 (the paper), or a multiple of 32 up to [`MAX_HIDDEN`].
    pub hidden: usize,
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
}

impl PaperMlp {
    /// Number of parameters of the paper's network, in the order w1, b1, w2, b2.
    pub const PARAMS: usize = Self::params_for(INPUTS, HIDDEN);

    /// Number of parameters with `inputs` inputs and `hidden` hidden units.
    pub const fn params_for(inputs: usize, hidden: usize) -> usize {
        inputs * hidden + hidden + hidden * ACTIONS + ACTIONS
    }

    /// Whether the kernel runs `hidden` hidden units.
    pub const fn hidden_ok(hidden: usize) -> bool {
        hidden > 0 && hidden <= MAX_HIDDEN && hidden.is_multiple_of(BLOCK)
    }

    /// The paper's network with Kaiming-uniform weights and zero biases, from `seed`.
    pub fn init(seed: u64) -> PaperMlp {
        Self::init_for(&ObsLayout::paper(crate::View::Egocentric), seed)
    }

    /// A network for `layout`'s observations, initialised as [`PaperMlp::init`].
    pub fn init_for(layout: &ObsLayout, seed: u64) -> PaperMlp {
        Self::init_sized(layout, HIDDEN, seed)
    }

    /// A network for `layout` with `hidden` hidden units (see [`PaperMlp::hidden_ok`]).
    pub fn init_sized(layout: &ObsLayout, hidden: usize, seed: u64) -> PaperMlp {
        assert!(Self::hidden_ok(hidden), "{hidden} hidden units");
        let inputs = layout.inputs();
        let mut rng = SweepRng::new(seed);
        let mut uniform = |fan_in: usize, n: usize| -> Vec<f32> {
            let bound = (6.0 / fan_in as f64).sqrt();
            (0..n)
                .map(|_| ((rng.unit_f64() * 2.0 - 1.0) * bound) as f32)
                .collect()
        };
        PaperMlp {
            inputs,
            exact: layout.exact_inputs(),
            hidden,
            w1: uniform(inputs, inputs * hidden),
            b1: vec![0.0; hidden],
            w2: uniform(hidden, hidden * ACTIONS),
            b2: vec![0.0; ACTIONS],
        }
    }

    /// All parameters in one vector (w1, b1, w2, b2).
    pub fn to_flat(&self) -> Vec<f32> {
        [&self.w1[..], &self.b1, &self.w2, &self.b2].concat()
    }

    /// The network for `layout` of a flat parameter vector, its hidden size
    /// told by the length; `None` if no supported size fits.
    pub fn from_flat(layout: &ObsLayout, p: &[f32]) -> Option<PaperMlp> {
        let inputs = layout.inputs();
        let hidden = p.len().checked_sub(ACTIONS)? / (inputs + 1 + ACTIONS);
        if !Self::hidden_ok(hidden) || p.len() != Self::params_for(inputs, hidden) {
            return None;
        }
        let (w1, rest) = p.split_at(inputs * hidden);
        let (b1, rest) = rest.split_at(hidden);
        let (w2, b2) = rest.split_at(hidden * ACTIONS);
        Some(PaperMlp {
            inputs,
            exact: layout.exact_inputs(),
            hidden,
            w1: w1.to_vec(),
            b1: b1.to_vec(),
            w2: w2.to_vec(),
            b2: b2.to_vec(),
        })
    }

    /// Q-values of one observation.
    pub fn q_values(&self, obs: &[f32]) -> [f32; ACTIONS] {
        let mut q = [0f32; ACTIONS];
        self.q_batch(&obs[..self.inputs], &mut q);
        q
    }

    /// Q-values of `obs.len() / self.inputs` observations into `out` (3 per row).
    ///
    /// On x86-64 with AVX2 and FMA the same sums run eight lanes wide with
    /// fused multiply-adds. That changes no bit: the leading `exact` inputs
    /// (window cells, channels, flags) are -1, 0, 1 or 2, so each product is
    /// exact and rounding it first (as the portable path does) is a no-op;
    /// the others (time, hint distance), laid out last, are always multiplied
    /// and added separately. Every machine gets the same Q-values and so the
    /// same greedy actions.
    #[allow(unsafe_code)] // runtime feature dispatch, checked just before
    pub fn q_batch(&self, obs: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU was just checked to support AVX2 and FMA.
            unsafe { self.q_batch_fma(obs, out) };
            return;
        }
        self.q_batch_portable(obs, out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn q_batch_fma(&self, obs: &[f32], out: &mut [f32]) {
        let mut obs = obs.chunks_exact(self.inputs);
        let mut out = out.chunks_exact_mut(ACTIONS);
        let mut h = [[0f32; MAX_HIDDEN]; TILE];
        loop {
            let xs: [&[f32]; TILE] = match [obs.next(), obs.next(), obs.next()] {
                [Some(a), Some(b), Some(c)] => [a, b, c],
                [Some(a), b, _] => {
                    // The last one or two, in one tile padded with copies:
                    // each lane is computed on its own, so the bits are the
                    // same as in a full tile.
                    let n = 1 + usize::from(b.is_some());
                    let xs = [a, b.unwrap_or(a), a];
                    fma::hidden(&self.w1, &self.b1, self.hidden, self.exact, xs, &mut h);
                    for hk in &h[..n] {
                        if let Some(q) = out.next() {
                            q.copy_from_slice(&self.head(hk));
                        }
                    }
                    return;
                }
                [None, ..] => return,
            };
            fma::hidden(&self.w1, &self.b1, self.hidden, self.exact, xs, &mut h);
            for hk in &h {
                if let Some(q) = out.next() {
                    q.copy_from_slice(&self.head(hk));
                }
            }
        }
    }

    fn q_batch_portable(&self, obs: &[f32], out: &mut [f32]) {
        let mut h = [[0f32; MAX_HIDDEN]; 1];
        for (x, q) in obs
            .chunks_exact(self.inputs)
            .zip(out.chunks_exact_mut(ACTIONS))
        {
            self.hidden_layer::<1>([x], &mut h);
            q.copy_from_slice(&self.head(&h[0]));
        }
    }

    /// Hidden pre-activations of `N` observations, the portable way.
    #[inline(always)]
    fn hidden_layer<const N: usize>(&self, xs: [&[f32]; N], h: &mut [[f32; MAX_HIDDEN]; N]) {
        for (hk, x) in h.iter_mut().zip(xs) {
            let hk = &mut hk[..self.hidden];
            hk.copy_from_slice(&self.b1);
            for (&xi, row) in x[..self.inputs]
                .iter()
                .zip(self.w1.chunks_exact(self.hidden))
            {
                // Adding x · w for x = 0 changes no value, so skip the work.
                if xi != 0.0 {
                    for (hj, &w) in hk.iter_mut().zip(row) {
                        *hj += xi * w;
                    }
                }
            }
        }
    }

    #[inline(always)]
    fn head(&self, h: &[f32; MAX_HIDDEN]) -> [f32; ACTIONS] {
        let mut q = [0f32; ACTIONS];
        q.copy_from_slice(&self.b2);
        for (j, &hj) in h[..self.hidden].iter().enumerate() {
            let hj = hj.max(0.0);
            let row = &self.w2[j * ACTIONS..(j + 1) * ACTIONS];
            for (qa, &w) in q.iter_mut().zip(row) {
                *qa += hj * w;
            }
        }
        q
    }

    /// The greedy action (ties to the lowest index, so `forward` first).
    pub fn greedy(&self, obs: &[f32]) -> usize {
        argmax(&self.q_values(obs))
    }
}

/// The first layer with AVX2 and FMA intrinsics.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)] // SIMD intrinsics; callers have checked the CPU features
mod fma {
    use super::{BLOCK, MAX_HIDDEN, TILE};
    use std::arch::x86_64::{
        __m256, _mm256_add_ps, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_set1_ps,
        _mm256_storeu_ps,
    };

    const LANES: usize = 8;
    const VECS: usize = BLOCK / LANES;

    /// Pre-activations `h[k] = b1 + x_k · w1` of TILE observations, the first
    /// `exact` inputs fused. 32 hidden units at a time: 3 × 4 accumulators
    /// and 3 broadcasts fill the 16 vector registers, and each weight vector
    /// is loaded once per tile.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::needless_range_loop)] // register blocking reads best with indices
    pub(super) fn hidden(
        w1: &[f32],
        b1: &[f32],
        hidden: usize,
        exact: usize,
        xs: [&[f32]; TILE],
        h: &mut [[f32; MAX_HIDDEN]; TILE],
    ) {
        assert!(super::PaperMlp::hidden_ok(hidden));
        let inputs = w1.len() / hidden;
        assert!(w1.len() == inputs * hidden && b1.len() == hidden && exact <= inputs);
        assert!(xs.iter().all(|x| x.len() >= inputs));
        for lo in (0..hidden).step_by(BLOCK) {
            // SAFETY: every load and store below stays inside w1, b1 and h,
            // whose lengths were checked above; the features are enabled.
            unsafe {
                let load = |p: &[f32], at: usize| _mm256_loadu_ps(p.as_ptr().add(at));
                let bias: [__m256; VECS] = std::array::from_fn(|v| load(b1, lo + v * LANES));
                let mut acc = [bias; TILE];
                for i in 0..exact {
                    let row = i * hidden + lo;
                    let x: [__m256; TILE] = std::array::from_fn(|k| _mm256_set1_ps(xs[k][i]));
                    for v in 0..VECS {
                        let w = load(w1, row + v * LANES);
                        for k in 0..TILE {
                            acc[k][v] = _mm256_fmadd_ps(x[k], w, acc[k][v]);
                        }
                    }
                }
                // The rest are not small integers: no fusing here.
                for i in exact..inputs {
                    let row = i * hidden + lo;
                    for k in 0..TILE {
                        let x = _mm256_set1_ps(xs[k][i]);
                        for v in 0..VECS {
                            let w = load(w1, row + v * LANES);
                            acc[k][v] = _mm256_add_ps(acc[k][v], _mm256_mul_ps(x, w));
                        }
                    }
                }
                for k in 0..TILE {
                    for v in 0..VECS {
                        _mm256_storeu_ps(h[k].as_mut_ptr().add(lo + v * LANES), acc[k][v]);
                    }
                }
            }
        }
    }
}

/// Index of the largest value; ties go to the lowest index.
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_matches_a_naive_matrix_product() {
        let net = PaperMlp::init(3);
        let obs: Vec<f32> = (0..INPUTS)
            .map(|i| [(-1.0), 0.0, 1.0, 2.0][i % 4])
            .collect();
        let h: Vec<f64> = (0..HIDDEN)
            .map(|j| {
                f64::from(net.b1[j])
                    + (0..INPUTS)
                        .map(|i| f64::from(obs[i]) * f64::from(net.w1[i * HIDDEN + j]))
                        .sum::<f64>()
            })
            .collect();
        let q = net.q_values(&obs);
        for (a, &qa) in q.iter().enumerate() {
            let expect = f64::from(net.b2[a])
                + h.iter()
                    .enumerate()
                    .map(|(j, hj)| hj.max(0.0) * f64::from(net.w2[j * ACTIONS + a]))
                    .sum::<f64>();
            assert!((f64::from(qa) - expect).abs() < 1e-4, "{qa} vs {expect}");
        }
        let paper = ObsLayout::paper(crate::View::Egocentric);
        let round = PaperMlp::from_flat(&paper, &net.to_flat()).unwrap();
        assert_eq!(round, net);
        assert!(PaperMlp::from_flat(&paper, &[0.0; 3]).is_none());
        let other: Vec<f32> = obs.iter().rev().copied().collect();
        let mut out = vec![0f32; 9];
        net.q_batch(
            &[obs.clone(), other.clone(), obs.clone()].concat(),
            &mut out,
        );
        assert_eq!(out[..3], q[..]);
        assert_eq!(out[3..6], net.q_values(&other)[..]);
        assert_eq!(out[6..], q[..]);
        assert_eq!(argmax(&[1.0, 1.0, 0.5]), 0);
    }

    #[test]
    fn every_path_gives_the_same_bits() {
        let mut rng = SweepRng::new(9);
        let layouts: [ObsLayout; 2] = [
            ObsLayout::paper(crate::View::Egocentric),
            "egocentric+split+frontier+bump+hint=planner"
                .parse()
                .unwrap(),
        ];
        for (layout, hidden) in layouts.into_iter().zip([HIDDEN, 96]) {
            let (inputs, exact) = (layout.inputs(), layout.exact_inputs());
            for seed in 0..4 {
                let mut net = PaperMlp::init_sized(&layout, hidden, seed);
                // Biases too, so that no path gets a zero start for free.
                net.b1
                    .iter_mut()
                    .for_each(|b| *b = rng.unit_f64() as f32 - 0.5);
                for n in [1, 2, 3, 4, 5, 7, 64] {
                    let obs: Vec<f32> = (0..n * inputs)
                        .map(|i| {
                            if i % inputs >= exact {
                                rng.unit_f64() as f32 * 3.0
                            } else {
                                [-1.0, 0.0, 1.0, 2.0][rng.below(4) as usize]
                            }
                        })
                        .collect();
                    let mut fast = vec![0f32; n * ACTIONS];
                    let mut portable = vec![0f32; n * ACTIONS];
                    net.q_batch(&obs, &mut fast);
                    net.q_batch_portable(&obs, &mut portable);
                    let bits = |v: &[f32]| v.iter().map(|q| q.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&fast),
                        bits(&portable),
                        "{layout}, seed {seed}, batch {n}"
                    );
                }
            }
        }
    }
}
