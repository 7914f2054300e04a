//! Environment throughput: steps per second on one core, random actions,
//! generated rooms; with the observation encoded every step (either view), and
//! without (`step_only`).

use divan::counter::ItemsCount;
use shared::env::{Env, OBS_LEN, View};
use shared::generator::generate;
use shared::{Action, Room, SweepRng};
use std::hint::black_box;

fn main() {
    divan::main();
    // Divan counts "items"; say it in the unit too. Skipped when the
    // harness is only being checked (`cargo test --benches` passes --test).
    if std::env::args().any(|a| a == "--bench") {
        let mut f = run(View::Egocentric, true);
        let start = std::time::Instant::now();
        let mut runs = 0;
        while start.elapsed().as_secs_f64() < 1.0 {
            f();
            runs += 1;
        }
        let rate = (runs * STEPS) as f64 / start.elapsed().as_secs_f64();
        println!(
            "env steps/s, one core, egocentric observation every step, random actions: {:.1} M",
            rate / 1e6
        );
    }
}

const STEPS: usize = 100_000;

fn rooms() -> Vec<Room> {
    (0..64).map(|i| generate(1, i).room).collect()
}

fn run(view: View, encode: bool) -> impl FnMut() -> f32 {
    let rooms = rooms();
    let mut env = Env::new(&rooms[0], 1800);
    let mut rng = SweepRng::new(7);
    let mut next_room = 0;
    let mut obs = [0f32; OBS_LEN];
    move || {
        let mut acc = 0.0;
        for _ in 0..STEPS {
            // One draw gives many actions: the figure is the simulator's, not the RNG's.
            let a = Action::ALL[(rng.next_u64() % 3) as usize];
            let r = env.step(a).expect("reset before the end");
            if encode {
                env.observe(view, &mut obs);
                acc += obs[40];
            }
            acc += r.reward;
            if r.done {
                next_room = (next_room + 1) % rooms.len();
                env.reset(&rooms[next_room], 1800);
            }
        }
        black_box(acc)
    }
}

/// Steps with the egocentric observation (the default view) encoded each step.
#[divan::bench(sample_count = 30)]
fn step_observe_egocentric(b: divan::Bencher) {
    let mut f = run(View::Egocentric, true);
    b.counter(ItemsCount::new(STEPS)).bench_local(&mut f);
}

#[divan::bench(sample_count = 30)]
fn step_observe_allocentric(b: divan::Bencher) {
    let mut f = run(View::Allocentric, true);
    b.counter(ItemsCount::new(STEPS)).bench_local(&mut f);
}

/// The bare step, without an observation.
#[divan::bench(sample_count = 30)]
fn step_only(b: divan::Bencher) {
    let mut f = run(View::Egocentric, false);
    b.counter(ItemsCount::new(STEPS)).bench_local(&mut f);
}
