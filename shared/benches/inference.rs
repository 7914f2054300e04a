//! Inference with the actors' kernels: the paper's network at batch 1, 64 and
//! 1024, the CNN over the map channels at batch 1 and 64.

use divan::counter::ItemsCount;
use shared::model::{ACTIONS, INPUTS, ObsLayout, PaperMlp, SmallCnn};
use std::hint::black_box;

fn main() {
    divan::main();
}

/// Observations shaped like real ones: window values in -1..=2, then time.
fn observations(n: usize) -> Vec<f32> {
    (0..n * INPUTS)
        .map(|i| {
            if i % INPUTS == INPUTS - 1 {
                0.3
            } else {
                [-1.0, 0.0, 0.0, 1.0, 2.0, -1.0, 0.0][(i * 7 + i / 5) % 7]
            }
        })
        .collect()
}

#[divan::bench(args = [1, 64, 1024])]
fn q_batch(b: divan::Bencher, batch: usize) {
    let net = PaperMlp::init(1);
    let obs = observations(batch);
    let mut out = vec![0f32; batch * ACTIONS];
    b.counter(ItemsCount::new(batch))
        .bench_local(|| net.q_batch(black_box(&obs), black_box(&mut out)));
}

/// The CNN at its default sizes on the learned agent's layout (seven 9x9
/// planes: one-hot window, frontier, the first coarse map), fed observations
/// of real episodes' density: most one-hot inputs zero.
#[divan::bench(args = [1, 64])]
fn cnn_q_batch(b: divan::Bencher, batch: usize) {
    let layout: ObsLayout = "egocentric+split+frontier+bump+mask+coarse=2"
        .parse()
        .expect("a valid layout");
    let net = SmallCnn::init_default(&layout, 1);
    let n = layout.inputs();
    let obs: Vec<f32> = (0..batch * n)
        .map(|i| match (i % n, (i * 7 + i / 5) % 7) {
            (k, _) if k == n - 1 => 0.3,
            (_, 0 | 3) => 1.0,
            (_, 5) => 2.0,
            _ => 0.0,
        })
        .collect();
    let mut out = vec![0f32; batch * ACTIONS];
    b.counter(ItemsCount::new(batch))
        .bench_local(|| net.q_batch(black_box(&obs), black_box(&mut out)));
}
