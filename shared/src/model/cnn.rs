//! A small CNN over the map channels, as parameters and a forward pass: two
//! 3x3 convolutions over the 9x9 planes of the observation, then one hidden
//! layer that also takes the rest of the observation, then the three Q-values.
//!
//! The planes are the leading inputs of the layout's flat observation, each
//! 81 values row-major: the window (one plane of codes, or the three one-hot
//! channels), the frontier channel, and with coarse maps the first map's three
//! channels (9x9 blocks of 3x3 cells, stacked on the window as Jonnarth et al.
//! stack their scales). What follows them (the second coarse map, the bump,
//! the hint, the time) goes straight to the hidden layer. So the CNN reads the
//! same flat observations as the MLP, and the wire, the replay and the
//! observers do not know which network they feed.
//!
//! conv1: P planes → F filters, 3x3, zero padding 1, ReLU (9x9);
//! conv2: F → F, 3x3, stride 2, zero padding 1, ReLU (5x5);
//! hidden: the 25·F features (PyTorch's flatten order, filter-major) and the
//! E other inputs → H ReLU; head: H → 3.

use super::mlp::{ACTIONS, HIDDEN};
use crate::SweepRng;
use crate::env::{WINDOW, WINDOW_CELLS};
use crate::observation::{Cells, ObsLayout};

/// Filters per convolution unless configured.
pub const FILTERS: usize = 16;
/// The most filters a convolution may have.
pub const MAX_FILTERS: usize = 64;
/// The most hidden units.
pub const MAX_HIDDEN: usize = 256;
/// The second convolution's output side: 9 → 5 at stride 2.
pub const SIDE2: usize = WINDOW.div_ceil(2);
const CELLS2: usize = SIDE2 * SIDE2;
const TAPS: usize = 9;
/// Filters and hidden units come in multiples of this: the kernel's
/// accumulators (two AVX vectors).
pub const LANES: usize = 16;

/// Parameters of the CNN. Convolution weights are tap-major with the output
/// filter innermost (`cw1[((c * 3 + ky) * 3 + kx) * filters + f]`), so that
/// the kernel adds whole rows; PyTorch's `[out, in, kh, kw]` is a transpose
/// ([`SmallCnn::conv_oihw`]). The hidden layer is input-major like the MLP's.
#[derive(Debug, Clone, PartialEq)]
pub struct SmallCnn {
    /// Inputs (the layout's flat length).
    pub inputs: usize,
    /// Leading 9x9 planes of the input.
    pub planes: usize,
    pub filters: usize,
    pub hidden: usize,
    pub cw1: Vec<f32>,
    pub cb1: Vec<f32>,
    pub cw2: Vec<f32>,
    pub cb2: Vec<f32>,
    pub w3: Vec<f32>,
    pub b3: Vec<f32>,
    pub w4: Vec<f32>,
    pub b4: Vec<f32>,
}

/// Each convolution weight's index in our order and in PyTorch's OIHW.
fn conv_order(channels_in: usize, filters: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..channels_in).flat_map(move |c| {
        (0..TAPS).flat_map(move |k| {
            (0..filters).map(move |f| {
                (
                    (c * TAPS + k) * filters + f,
                    (f * channels_in + c) * TAPS + k,
                )
            })
        })
    })
}

/// The 9x9 planes a layout's observation starts with.
pub fn planes(layout: &ObsLayout) -> usize {
    let f = &layout.features;
    let cells = match f.cells {
        Cells::Codes => 1,
        Cells::Split => 3,
    };
    cells + usize::from(f.frontier) + if f.coarse_maps > 0 { 3 } else { 0 }
}

impl SmallCnn {
    /// Whether the kernel runs these sizes: multiples of [`LANES`], so that
    /// every row it adds is whole vectors.
    pub const fn sizes_ok(filters: usize, hidden: usize) -> bool {
        filters > 0
            && filters <= MAX_FILTERS
            && filters.is_multiple_of(LANES)
            && hidden > 0
            && hidden <= MAX_HIDDEN
            && hidden.is_multiple_of(LANES)
    }

    /// Parameters of a CNN for `layout` (in the flat order of
    /// [`SmallCnn::to_flat`]).
    pub fn params_for(layout: &ObsLayout, filters: usize, hidden: usize) -> usize {
        let (p, f) = (planes(layout), filters);
        let dense = Self::dense_inputs_for(layout, f);
        p * TAPS * f + f + f * TAPS * f + f + dense * hidden + hidden + hidden * ACTIONS + ACTIONS
    }

    /// Inputs of the hidden layer for `layout` and `filters`: the second
    /// convolution's features, then the observation's inputs after the planes.
    pub fn dense_inputs_for(layout: &ObsLayout, filters: usize) -> usize {
        CELLS2 * filters + layout.inputs() - planes(layout) * WINDOW_CELLS
    }

    /// Inputs of this network's hidden layer.
    pub fn dense_inputs(&self) -> usize {
        CELLS2 * self.filters + self.inputs - self.planes * WINDOW_CELLS
    }

    /// A CNN for `layout` with Kaiming-uniform weights and zero biases, from `seed`.
    pub fn init(layout: &ObsLayout, filters: usize, hidden: usize, seed: u64) -> SmallCnn {
        assert!(
            Self::sizes_ok(filters, hidden),
            "{filters} filters, {hidden} hidden"
        );
        let (inputs, p, f) = (layout.inputs(), planes(layout), filters);
        let mut rng = SweepRng::new(seed);
        let mut uniform = |fan_in: usize, n: usize| -> Vec<f32> {
            let bound = (6.0 / fan_in as f64).sqrt();
            (0..n)
                .map(|_| ((rng.unit_f64() * 2.0 - 1.0) * bound) as f32)
                .collect()
        };
        let dense = Self::dense_inputs_for(layout, f);
        SmallCnn {
            inputs,
            planes: p,
            filters: f,
            hidden,
            cw1: uniform(p * TAPS, p * TAPS * f),
            cb1: vec![0.0; f],
            cw2: uniform(f * TAPS, f * TAPS * f),
            cb2: vec![0.0; f],
            w3: uniform(dense, dense * hidden),
            b3: vec![0.0; hidden],
            w4: uniform(hidden, hidden * ACTIONS),
            b4: vec![0.0; ACTIONS],
        }
    }

    /// A CNN with the default sizes.
    pub fn init_default(layout: &ObsLayout, seed: u64) -> SmallCnn {
        Self::init(layout, FILTERS, HIDDEN, seed)
    }

    /// All parameters in one vector: cw1, cb1, cw2, cb2, w3, b3, w4, b4.
    pub fn to_flat(&self) -> Vec<f32> {
        [
            &self.cw1[..],
            &self.cb1,
            &self.cw2,
            &self.cb2,
            &self.w3,
            &self.b3,
            &self.w4,
            &self.b4,
        ]
        .concat()
    }

    /// The CNN for `layout` of these sizes from a flat vector; `None` if the
    /// length or the sizes do not fit.
    pub fn from_flat(
        layout: &ObsLayout,
        filters: usize,
        hidden: usize,
        p: &[f32],
    ) -> Option<SmallCnn> {
        if !Self::sizes_ok(filters, hidden) || p.len() != Self::params_for(layout, filters, hidden)
        {
            return None;
        }
        let (inputs, planes, f) = (layout.inputs(), planes(layout), filters);
        let dense = Self::dense_inputs_for(layout, f);
        let mut rest = p;
        let mut take = |n: usize| {
            let (a, b) = rest.split_at(n);
            rest = b;
            a.to_vec()
        };
        Some(SmallCnn {
            inputs,
            planes,
            filters: f,
            hidden,
            cw1: take(planes * TAPS * f),
            cb1: take(f),
            cw2: take(f * TAPS * f),
            cb2: take(f),
            w3: take(dense * hidden),
            b3: take(hidden),
            w4: take(hidden * ACTIONS),
            b4: take(ACTIONS),
        })
    }

    /// A convolution's weights in PyTorch's `[out, in, kh, kw]` order.
    pub fn conv_oihw(w: &[f32], channels_in: usize, filters: usize) -> Vec<f32> {
        let mut t = vec![0.0; w.len()];
        for (ours, theirs) in conv_order(channels_in, filters) {
            t[theirs] = w[ours];
        }
        t
    }

    /// The inverse of [`SmallCnn::conv_oihw`].
    pub fn conv_from_oihw(t: &[f32], channels_in: usize, filters: usize) -> Vec<f32> {
        let mut w = vec![0.0; t.len()];
        for (ours, theirs) in conv_order(channels_in, filters) {
            w[ours] = t[theirs];
        }
        w
    }

    /// Q-values of `obs.len() / self.inputs` observations into `out` (3 per row).
    ///
    /// Plain Rust in a fixed order of operations: the layers' fused
    /// multiply-adds (`mul_add` rounds once on every machine) and the head's
    /// multiplications and additions (which Rust never fuses or reorders),
    /// so every machine gets the same bits; each observation is
    /// computed on its own, so a batch gives the bits of one observation at
    /// a time.
    ///
    /// On x86-64 with AVX2 and FMA the same code is compiled eight lanes
    /// wide onto the FMA instructions; elsewhere `mul_add` may be a library
    /// call, slower but the same bits.
    #[allow(unsafe_code)] // runtime feature dispatch, checked just before
    pub fn q_batch(&self, obs: &[f32], out: &mut [f32]) {
        // The scratch is borrowed out here: a closure would not inherit the
        // AVX2 function's features, and `mul_add` would become a library call.
        SCRATCH.with_borrow_mut(|s| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU was just checked to support AVX2 and FMA.
                unsafe { self.q_batch_avx2(s, obs, out) };
                return;
            }
            self.q_batch_with(s, obs, out);
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn q_batch_avx2(&self, s: &mut Scratch, obs: &[f32], out: &mut [f32]) {
        self.q_batch_with(s, obs, out);
    }

    /// The portable path (the tests compare it with the AVX2 one).
    #[cfg(test)]
    fn q_batch_portable(&self, obs: &[f32], out: &mut [f32]) {
        self.q_batch_with(&mut Scratch::default(), obs, out);
    }

    #[inline(always)]
    fn q_batch_with(&self, s: &mut Scratch, obs: &[f32], out: &mut [f32]) {
        let (p, f) = (self.planes, self.filters);
        let channels = p.max(f);
        // Every buffer is written before it is read, except the padded
        // images' borders, which are never written and so stay zero.
        grow(&mut s.patches, WINDOW_CELLS * TAPS * channels);
        grow(&mut s.padded, PADDED * channels);
        grow(&mut s.a1, WINDOW_CELLS * f);
        grow(&mut s.a2, CELLS2 * f);
        grow(&mut s.dense, self.dense_inputs());
        grow(&mut s.h, self.hidden);
        let Scratch {
            patches,
            padded,
            a1,
            a2,
            dense,
            h,
        } = s;
        let (a1, a2) = (&mut a1[..WINDOW_CELLS * f], &mut a2[..CELLS2 * f]);
        let (dense, h) = (&mut dense[..self.dense_inputs()], &mut h[..self.hidden]);
        for (x, q) in obs
            .chunks_exact(self.inputs)
            .zip(out.chunks_exact_mut(ACTIONS))
        {
            // conv1 as a product: a row of 9 P values around each pixel.
            let k1 = p * TAPS;
            let patches1 = &mut patches[..WINDOW_CELLS * k1];
            for (c, plane) in x[..p * WINDOW_CELLS].chunks_exact(WINDOW_CELLS).enumerate() {
                for (y, line) in plane.chunks_exact(WINDOW).enumerate() {
                    let at = c * PADDED + (y + 1) * (WINDOW + 2) + 1;
                    padded[at..at + WINDOW].copy_from_slice(line);
                }
            }
            im2col(padded, p, 1, WINDOW, patches1);
            gemm::<3, 1>(patches1, k1, &self.cw1, &self.cb1, a1);
            relu(a1);
            let k2 = f * TAPS;
            let patches2 = &mut patches[..CELLS2 * k2];
            for (i, px) in a1.chunks_exact(f).enumerate() {
                let at = (i / WINDOW + 1) * (WINDOW + 2) + i % WINDOW + 1;
                for (c, &v) in px.iter().enumerate() {
                    padded[c * PADDED + at] = v;
                }
            }
            im2col(padded, f, 2, SIDE2, patches2);
            gemm::<3, 1>(patches2, k2, &self.cw2, &self.cb2, a2);
            relu(a2);
            // PyTorch's flatten of [F, 5, 5]: filter-major.
            for (px, row) in a2.chunks_exact(f).enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    dense[k * CELLS2 + px] = v;
                }
            }
            dense[CELLS2 * f..].copy_from_slice(&x[p * WINDOW_CELLS..self.inputs]);
            // One row: wide tiles instead, for enough accumulators.
            if self.hidden.is_multiple_of(4 * LANES) {
                gemm::<1, 4>(dense, dense.len(), &self.w3, &self.b3, h);
            } else {
                gemm::<1, 1>(dense, dense.len(), &self.w3, &self.b3, h);
            }
            q.copy_from_slice(&self.b4);
            for (&hj, row) in h.iter().zip(self.w4.chunks_exact(ACTIONS)) {
                let hj = hj.max(0.0);
                for (qa, &w) in q.iter_mut().zip(row) {
                    *qa += hj * w;
                }
            }
        }
    }
}

/// The kernel's working buffers, kept per thread: a call allocates nothing
/// (actors and evaluation call it every step).
#[derive(Default)]
struct Scratch {
    patches: Vec<f32>,
    padded: Vec<f32>,
    a1: Vec<f32>,
    a2: Vec<f32>,
    dense: Vec<f32>,
    h: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// `v` at least `n` long, new values zero.
fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// A 9x9 image with zero padding 1: 11x11.
const PADDED: usize = (WINDOW + 2) * (WINDOW + 2);

/// The 3x3 patches of a zero-padded image with `channels` channels
/// (`padded`, channel-major, 11x11 each) around every output pixel of a
/// `stride` convolution, `side` pixels a side: row `o`, column
/// `c * 9 + ky * 3 + kx`, as the weights are laid out.
#[inline(always)]
fn im2col(padded: &[f32], channels: usize, stride: usize, side: usize, out: &mut [f32]) {
    let k = channels * TAPS;
    let pw = WINDOW + 2;
    for (o, row) in out.chunks_exact_mut(k).enumerate().take(side * side) {
        let (oy, ox) = (o / side, o % side);
        let (row, _) = row.as_chunks_mut::<TAPS>();
        for (c, taps) in row.iter_mut().enumerate() {
            let base = c * PADDED + stride * oy * pw + stride * ox;
            let image = &padded[base..base + 2 * pw + 3];
            for ky in 0..3 {
                for kx in 0..3 {
                    taps[ky * 3 + kx] = image[ky * pw + kx];
                }
            }
        }
    }
}

/// Rows of `x` (`k` values each) times `w` (`k` rows of `b.len()`) plus `b`
/// into `out`, `R` rows by `B` blocks of [`LANES`] columns at a time, so
/// that the accumulators stay in registers and each weight row is loaded
/// once per tile. Every output is `b + x·w` summed in order of `k`, so the
/// tile it falls in changes no bit.
#[inline(always)]
fn gemm<const R: usize, const B: usize>(
    x: &[f32],
    k: usize,
    w: &[f32],
    b: &[f32],
    out: &mut [f32],
) {
    let n = b.len();
    let rows = x.len() / k;
    debug_assert!(w.len() == k * n && out.len() >= rows * n && n.is_multiple_of(B * LANES));
    for r0 in (0..rows).step_by(R) {
        let last = (rows - r0).min(R) - 1;
        // A short tile repeats its last row: rows are computed apart.
        let xs: [&[f32]; R] = std::array::from_fn(|t| &x[(r0 + t.min(last)) * k..][..k]);
        for lo in (0..n).step_by(B * LANES) {
            let bias: [[f32; LANES]; B] = std::array::from_fn(|j| {
                b[lo + j * LANES..][..LANES]
                    .try_into()
                    .expect("a whole block")
            });
            let mut acc = [bias; R];
            // The weights' block column, whole vectors a row.
            let (rows_w, _) = w.as_chunks::<LANES>();
            let stride = n / LANES;
            for i in 0..k {
                let wv: [&[f32; LANES]; B] =
                    std::array::from_fn(|j| &rows_w[i * stride + lo / LANES + j]);
                for (a, xt) in acc.iter_mut().zip(&xs) {
                    let v = xt[i];
                    for (aj, wj) in a.iter_mut().zip(&wv) {
                        for (al, &wl) in aj.iter_mut().zip(*wj) {
                            *al = v.mul_add(wl, *al);
                        }
                    }
                }
            }
            for (t, a) in acc.iter().enumerate().take(last + 1) {
                for (j, aj) in a.iter().enumerate() {
                    out[(r0 + t) * n + lo + j * LANES..][..LANES].copy_from_slice(aj);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::View;

    /// The CNN's Q-values by the textbook definitions, in f64: zero-padded
    /// cross-correlation over NCHW, flatten, linear layers.
    fn reference(net: &SmallCnn, x: &[f32]) -> [f64; ACTIONS] {
        let (p, f, side) = (net.planes, net.filters, WINDOW as i64);
        let oihw1 = SmallCnn::conv_oihw(&net.cw1, p, f);
        let oihw2 = SmallCnn::conv_oihw(&net.cw2, f, f);
        let conv = |input: &dyn Fn(usize, i64, i64) -> f64,
                    cin: usize,
                    w: &[f32],
                    b: &[f32],
                    stride: i64,
                    out_side: i64| {
            let mut out = vec![0f64; f * (out_side * out_side) as usize];
            for o in 0..f {
                for oy in 0..out_side {
                    for ox in 0..out_side {
                        let mut s = f64::from(b[o]);
                        for c in 0..cin {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = (oy * stride + ky - 1, ox * stride + kx - 1);
                                    if (0..side).contains(&iy) && (0..side).contains(&ix) {
                                        s += input(c, iy, ix)
                                            * f64::from(
                                                w[(o * cin + c) * 9 + (ky * 3 + kx) as usize],
                                            );
                                    }
                                }
                            }
                        }
                        out[(o as i64 * out_side * out_side + oy * out_side + ox) as usize] =
                            s.max(0.0);
                    }
                }
            }
            out
        };
        let a1 = conv(
            &|c, y, x_| f64::from(x[c * 81 + (y * side + x_) as usize]),
            p,
            &oihw1,
            &net.cb1,
            1,
            side,
        );
        let a2 = conv(
            &|c, y, x_| a1[c * 81 + (y * side + x_) as usize],
            f,
            &oihw2,
            &net.cb2,
            2,
            SIDE2 as i64,
        );
        let mut dense: Vec<f64> = a2;
        dense.extend(x[p * 81..net.inputs].iter().map(|&v| f64::from(v)));
        let h: Vec<f64> = (0..net.hidden)
            .map(|j| {
                let s: f64 = dense
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v * f64::from(net.w3[i * net.hidden + j]))
                    .sum();
                (s + f64::from(net.b3[j])).max(0.0)
            })
            .collect();
        std::array::from_fn(|a| {
            f64::from(net.b4[a])
                + h.iter()
                    .enumerate()
                    .map(|(j, v)| v * f64::from(net.w4[j * ACTIONS + a]))
                    .sum::<f64>()
        })
    }

    fn q_values(net: &SmallCnn, x: &[f32]) -> [f32; ACTIONS] {
        let mut q = [0f32; ACTIONS];
        net.q_batch(x, &mut q);
        q
    }

    fn random_obs(layout: &ObsLayout, rng: &mut SweepRng) -> Vec<f32> {
        let exact = layout.exact_inputs();
        (0..layout.inputs())
            .map(|i| {
                if i < exact {
                    [-1.0, 0.0, 1.0, 2.0][rng.below(4) as usize]
                } else {
                    rng.unit_f64() as f32
                }
            })
            .collect()
    }

    #[test]
    fn forward_matches_the_textbook_definition() {
        let mut rng = SweepRng::new(4);
        for (name, filters, hidden) in [
            ("egocentric", 16, 32),
            (
                "egocentric+split+frontier+bump+hint=planner+mask+coarse=2",
                16,
                64,
            ),
            ("allocentric+coarse=1", 32, 48),
        ] {
            let layout: ObsLayout = name.parse().unwrap();
            let mut net = SmallCnn::init(&layout, filters, hidden, 2);
            // Non-zero biases, so that padding and the bias paths matter.
            for b in net.cb1.iter_mut().chain(&mut net.cb2).chain(&mut net.b3) {
                *b = rng.unit_f64() as f32 - 0.5;
            }
            assert_eq!(
                net.to_flat().len(),
                SmallCnn::params_for(&layout, filters, hidden)
            );
            for _ in 0..5 {
                let x = random_obs(&layout, &mut rng);
                let q = q_values(&net, &x);
                let want = reference(&net, &x);
                for (a, b) in q.iter().zip(want) {
                    assert!(
                        (f64::from(*a) - b).abs() < 1e-3 * (1.0 + b.abs()),
                        "{name}: {q:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn batches_give_the_bits_of_single_observations_and_flat_round_trips() {
        let layout: ObsLayout = "egocentric+split+frontier+coarse=2".parse().unwrap();
        let net = SmallCnn::init_default(&layout, 7);
        let mut rng = SweepRng::new(1);
        let obs: Vec<f32> = (0..5).flat_map(|_| random_obs(&layout, &mut rng)).collect();
        let mut out = vec![0f32; 5 * ACTIONS];
        net.q_batch(&obs, &mut out);
        let mut portable = vec![0f32; 5 * ACTIONS];
        net.q_batch_portable(&obs, &mut portable);
        let bits = |v: &[f32]| v.iter().map(|q| q.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&out),
            bits(&portable),
            "the AVX2 build gives the portable bits"
        );
        for (x, q) in obs
            .chunks_exact(layout.inputs())
            .zip(out.chunks_exact(ACTIONS))
        {
            assert_eq!(q_values(&net, x), q);
        }
        let back = SmallCnn::from_flat(&layout, FILTERS, HIDDEN, &net.to_flat()).unwrap();
        assert_eq!(back, net);
        assert!(SmallCnn::from_flat(&layout, FILTERS, HIDDEN, &net.to_flat()[1..]).is_none());
        assert!(SmallCnn::from_flat(&layout, 0, HIDDEN, &[]).is_none());
        let t = SmallCnn::conv_oihw(&net.cw2, FILTERS, FILTERS);
        assert_eq!(SmallCnn::conv_from_oihw(&t, FILTERS, FILTERS), net.cw2);
        assert_eq!(planes(&ObsLayout::paper(View::Egocentric)), 1);
        assert_eq!(planes(&layout), 7);
    }
}
