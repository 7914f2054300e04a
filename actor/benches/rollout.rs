//! An actor's step: 8 environments stepped ε-greedily with one batched
//! inference, with and without the initial priorities of prioritized replay.

use actor::{RolloutConfig, VecRollout};
use divan::counter::ItemsCount;
use shared::model::{Network, ObsLayout, PaperMlp};

fn main() {
    divan::main();
}

const ENVS: usize = 8;

#[divan::bench(args = [false, true])]
fn step_8_envs(b: divan::Bencher, priorities: bool) {
    let layout = ObsLayout::paper(shared::View::Egocentric);
    let net = Network::from(PaperMlp::init(1));
    let mut rollout = VecRollout::new(RolloutConfig {
        envs: ENVS,
        max_steps: 1800,
        layout,
        step_penalty: 0.0,
        hint_bonus: 0.0,
        n_steps: 1,
        gamma: 0.99,
        priorities,
        seed: 1,
    });
    let (mut ts, mut done) = (Vec::with_capacity(4 * ENVS), Vec::new());
    b.counter(ItemsCount::new(ENVS)).bench_local(|| {
        ts.clear();
        done.clear();
        rollout.step(&net, 0, 0.05, &mut ts, &mut done);
        divan::black_box(ts.len())
    });
}
