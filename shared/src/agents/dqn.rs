//! `dqn:PATH`: a trained Q-network acting greedily (or ε-greedily).

use super::{Agent, Percept};
use crate::geometry::Action;
use crate::model::{ACTIONS, Network};
use crate::observation::{ObsLayout, Observer, choose, forward_blocked};
use crate::rng::SweepRng;
use std::sync::Arc;

#[derive(Debug, Clone)]
pub struct DqnAgent {
    net: Arc<Network>,
    observer: Observer,
    epsilon: f64,
    rng: SweepRng,
    obs: Vec<f32>,
}

impl DqnAgent {
    /// Acts on `layout` observations; random with probability `epsilon`.
    pub fn new(net: Arc<Network>, layout: ObsLayout, epsilon: f64) -> DqnAgent {
        DqnAgent {
            obs: vec![0.0; layout.inputs()],
            net,
            observer: Observer::new(layout),
            epsilon,
            rng: SweepRng::new(0),
        }
    }
}

impl Agent for DqnAgent {
    fn begin(&mut self, p: &Percept<'_>, seed: u64) {
        self.rng = SweepRng::new(seed);
        self.observer.begin(p);
    }

    fn act(&mut self, p: &Percept<'_>) -> Action {
        // The observer follows every step (its hint's plan), random ones too.
        let packed = self.observer.observe(p);
        let layout = *self.observer.layout();
        let blocked = forward_blocked(&layout, &packed);
        let a = if self.epsilon > 0.0 && self.rng.unit_f64() < self.epsilon {
            random_action(&mut self.rng, blocked)
        } else {
            layout.write_flat(&packed, &mut self.obs);
            choose(&self.net.q_values(&self.obs), blocked)
        };
        let a = Action::from_index(a).expect("three actions");
        self.observer.taken(a);
        a
    }
}

/// A uniformly random action among those allowed.
pub fn random_action(rng: &mut SweepRng, forward_blocked: bool) -> usize {
    if forward_blocked {
        1 + rng.index(ACTIONS - 1)
    } else {
        rng.index(ACTIONS)
    }
}
