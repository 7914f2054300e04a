//! Fits the frontier planner's probe model and writes `src/agents/probe_weights.rs`.
//!
//! `cargo run --release -p shared --example fit_probe_model [-- --write]`
//!
//! Imitation in rounds (DAgger): run the planner with the current weights on
//! training rooms, record every probe it scores with the truth about the cell,
//! refit the network on all records so far, repeat. Rooms come from
//! seeds kept apart from the evaluation sets (`generated:N@1` and friends).
//! The fit is deterministic: the same code gives the same weights.

use shared::agents::probe_model::{FREE_AT, Model, OBSTACLE_AT, SIDE};
use shared::agents::{Agent, Frontier, Percept};
use shared::env::Env;
use shared::generator::generate;

const TRAIN_SEED: u64 = 0x05ee_df17;
const CHECK_SEED: u64 = 0x05ee_dc4e;
const ROUNDS: usize = 4;
const ROOMS_PER_ROUND: u64 = 600;
/// Keep one probe in this many (they repeat heavily from one replan to the next).
const KEEP_ONE_IN: u64 = 2;
const EPOCHS: usize = 8;

struct Sample {
    features: Vec<u16>,
    obstacle: bool,
}

/// Runs one episode; returns its steps, collisions and free cells.
fn run(
    agent: &mut Frontier,
    seed: u64,
    stream: u64,
    samples: Option<&mut Vec<Sample>>,
) -> (u32, u32, u32) {
    let room = generate(seed, stream).room;
    let mut env = Env::new(&room, 100_000);
    if samples.is_some() {
        agent.record_probes();
    }
    agent.begin(&Percept::new(&env), 0);
    while !env.is_done() {
        let a = agent.act(&Percept::new(&env));
        env.step(a).expect("running");
    }
    if let Some(out) = samples {
        for (i, r) in agent.take_recorded().into_iter().enumerate() {
            if !(i as u64 + stream).is_multiple_of(KEEP_ONE_IN) {
                continue;
            }
            let obstacle = room.is_obstacle(r.cell);
            out.push(Sample {
                features: r.features.clone(),
                obstacle,
            });
            // The world is left-right symmetric: add the mirror image.
            out.push(Sample {
                features: mirror(&r.features),
                obstacle,
            });
        }
    }
    (env.t(), env.collisions(), env.free_cells())
}

fn mirror(features: &[u16]) -> Vec<u16> {
    features
        .iter()
        .map(|&f| {
            let f = f as usize;
            let flip = |base: usize| {
                let k = f - base;
                base + (k / SIDE) * SIDE + (SIDE - 1 - k % SIDE)
            };
            (if (OBSTACLE_AT..FREE_AT).contains(&f) {
                flip(OBSTACLE_AT)
            } else if (FREE_AT..FREE_AT + SIDE * SIDE).contains(&f) {
                flip(FREE_AT)
            } else {
                f
            }) as u16
        })
        .collect()
}

/// A one-hidden-layer network fitted by minibatch Adam on the log-loss.
fn fit(samples: &[Sample], init: &Model) -> Model {
    let mut model = init.clone();
    let mut rng = shared::SweepRng::new(7);
    let mut adam = Adam::new(model.params.len());
    let batch = 256;
    let mut order: Vec<usize> = (0..samples.len()).collect();
    for epoch in 1..=EPOCHS {
        for i in (1..order.len()).rev() {
            order.swap(i, rng.index(i + 1));
        }
        let mut loss = 0.0;
        for chunk in order.chunks(batch) {
            let mut grad = vec![0f32; model.params.len()];
            for &k in chunk {
                let s = &samples[k];
                loss += model.backward(&s.features, s.obstacle, &mut grad);
            }
            for g in &mut grad {
                *g /= chunk.len() as f32;
            }
            adam.step(&mut model.params, &grad, 2e-3);
        }
        eprintln!(
            "  epoch {epoch}: log-loss {:.4}",
            loss / samples.len() as f64
        );
    }
    model
}

struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    fn new(n: usize) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }
    fn step(&mut self, w: &mut [f32], g: &[f32], lr: f32) {
        self.t += 1;
        let (b1, b2) = (0.9f32, 0.999f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..w.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
            w[i] -= lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + 1e-8);
        }
    }
}

/// Mean steps and mean collisions over mean free cells, on check rooms.
fn check(model: &Model) -> (f64, f64) {
    let mut agent = Frontier::with_model(model.clone());
    let (mut s, mut c, mut f) = (0u64, 0u64, 0u64);
    for i in 0..300 {
        let (steps, collisions, free) = run(&mut agent, CHECK_SEED, i, None);
        s += u64::from(steps);
        c += u64::from(collisions);
        f += u64::from(free);
    }
    (s as f64 / f as f64, c as f64 / f as f64)
}

fn main() {
    let write = std::env::args().any(|a| a == "--write");
    let mut model = Model::new(&vec![0.0; shared::agents::probe_model::PARAMS]);
    let mut samples = Vec::new();
    let (s, c) = check(&model);
    eprintln!("round 0 (no model): steps/free {s:.3}, collisions/free {c:.3}");
    for round in 1..=ROUNDS {
        let mut agent = Frontier::with_model(model.clone());
        for i in 0..ROOMS_PER_ROUND {
            let stream = round as u64 * 1_000_000 + i;
            run(&mut agent, TRAIN_SEED, stream, Some(&mut samples));
        }
        eprintln!("round {round}: {} samples, fitting", samples.len());
        let init = if round == 1 {
            Model::random(&mut shared::SweepRng::new(1))
        } else {
            model.clone()
        };
        model = fit(&samples, &init);
        let (s, c) = check(&model);
        eprintln!("round {round}: steps/free {s:.3}, collisions/free {c:.3}");
    }
    if write {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/src/agents/probe_weights.rs");
        let mut text = String::from(
            "//! Fitted parameters of the frontier planner's probe model (generated: see `probe_model`).\n\n\
             /// Written by `cargo run --release -p shared --example fit_probe_model -- --write`.\n\
             #[rustfmt::skip]\n\
             pub const PARAMS: &[f32] = &[\n",
        );
        for chunk in model.params.chunks(8) {
            text.push_str("   ");
            for w in chunk {
                text.push_str(&format!(" {w:?},"));
            }
            text.push('\n');
        }
        text.push_str("];\n");
        std::fs::write(path, text).expect("write the parameters");
        eprintln!("wrote {path}");
    }
}
