//! One DQN update (Huber on the taken action, backward, Adam) at batch 32,
//! 64 and 256, with Double DQN at batch 64, and of the small CNN at batch 64;
//! and a replay sample of 64.

use learner::dqn::{Dqn, DqnConfig};
use learner::replay::{Batch, Replay};
use shared::SweepRng;
use shared::model::{Network, ObsLayout, PaperMlp, SmallCnn};

const PAPER: ObsLayout = ObsLayout::paper(shared::View::Egocentric);

fn main() {
    divan::main();
}

fn filled() -> Replay {
    Replay::synthetic(10_000, 1)
}

/// Times `config`'s update of `init` on one batch of `batch_size` from the
/// same synthetic replay.
fn bench_update(
    b: divan::Bencher,
    config: DqnConfig,
    layout: ObsLayout,
    init: Network,
    batch_size: usize,
) {
    let replay = filled();
    let mut dqn = Dqn::new(config, layout, &init);
    let mut rng = SweepRng::new(2);
    let mut batch = Batch::default();
    replay.sample(batch_size, &layout, &mut rng, &mut batch);
    b.bench_local(|| dqn.update(&batch));
}

#[divan::bench(args = [32, 64, 256])]
fn update(b: divan::Bencher, batch_size: usize) {
    let init = PaperMlp::init(1).into();
    bench_update(b, DqnConfig::default(), PAPER, init, batch_size);
}

/// Double DQN: the online network also rates s′, through the parameters
/// it hands actors.
#[divan::bench]
fn update_double_64(b: divan::Bencher) {
    let config = DqnConfig {
        double: true,
        ..DqnConfig::default()
    };
    bench_update(b, config, PAPER, PaperMlp::init(1).into(), 64);
}

/// The CNN at its default sizes on the learned agent's layout (seven 9x9
/// planes).
#[divan::bench]
fn update_cnn_64(b: divan::Bencher) {
    let layout: ObsLayout = "egocentric+split+frontier+bump+mask+coarse=2"
        .parse()
        .expect("a valid layout");
    let init = SmallCnn::init_default(&layout, 1).into();
    bench_update(b, DqnConfig::default(), layout, init, 64);
}

#[divan::bench]
fn sample_64(b: divan::Bencher) {
    let replay = filled();
    let mut rng = SweepRng::new(3);
    let mut batch = Batch::default();
    b.bench_local(|| replay.sample(64, &PAPER, &mut rng, &mut batch));
}
