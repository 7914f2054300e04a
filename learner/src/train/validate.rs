//! Model selection: greedy coverage on validation rooms whose seeds neither
//! training nor the usual evaluation sets use; the best network so far is
//! kept as `checkpoints/best`.

use actor::{EpisodeJob, run_pool};
use shared::agents::DqnAgent;
use shared::model::{Network, ObsLayout};
use shared::rng::derive_seed;
use shared::room::Room;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Tag of the validation rooms' seed: apart from the training rooms (which
/// derive theirs from the run's seed with other tags) and from
/// `generated:N@SEED` sets, whose seeds are used as given.
const VALIDATION_TAG: u64 = 0x7661_6c69;

/// The validation rooms of a run and the best score so far.
#[derive(Debug)]
pub struct Validation {
    rooms: Vec<Room>,
    jobs: Vec<EpisodeJob>,
    max_steps: u32,
    seed: u64,
    /// Mean greedy coverage of `checkpoints/best`, if there is one.
    pub best: Option<f64>,
}

/// What one validation measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Mean coverage, 0..=1.
    pub coverage: f64,
    pub collisions: f64,
}

impl Validation {
    /// `rooms` generated rooms for a run of `seed`.
    pub fn new(seed: u64, rooms: usize, max_steps: u32) -> Validation {
        let vseed = derive_seed(seed, &[VALIDATION_TAG]);
        let rooms: Vec<Room> = (0..rooms as u64)
            .map(|i| shared::generator::generate(vseed, i).room)
            .collect();
        // Agent seed 0, as `sweep eval` uses by default: the same episodes.
        let jobs = EpisodeJob::grid(rooms.len(), 1, 0);
        Validation {
            rooms,
            jobs,
            max_steps,
            seed: vseed,
            best: None,
        }
    }

    /// The seed the validation rooms are generated from (`generated:N@SEED`).
    pub fn rooms_seed(&self) -> u64 {
        self.seed
    }

    /// Greedy coverage and collisions of `net` on the validation rooms.
    pub fn score(&self, net: &Arc<Network>, layout: ObsLayout, threads: usize) -> Score {
        let cancel = AtomicBool::new(false);
        let results = run_pool(
            &self.rooms,
            &self.jobs,
            self.max_steps,
            threads,
            || Box::new(DqnAgent::new(net.clone(), layout, 0.0)),
            |_| {},
            &cancel,
        );
        let stats: Vec<_> = results.into_iter().flatten().collect();
        // The paper's metrics as `sweep eval` computes them.
        let s = shared::stats::Summary::new("validation", &stats);
        Score {
            coverage: s.coverage_mean / 100.0,
            collisions: s.collisions_mean,
        }
    }

    /// Whether `score` beats the best so far (and becomes it).
    pub fn improves(&mut self, score: Score) -> bool {
        if self.best.is_none_or(|b| score.coverage > b) {
            self.best = Some(score.coverage);
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_rooms_are_the_runs_own_and_scores_are_reproducible() {
        let a = Validation::new(3, 6, 300);
        let b = Validation::new(3, 6, 300);
        let c = Validation::new(4, 6, 300);
        assert_eq!(a.rooms, b.rooms);
        assert_ne!(a.rooms, c.rooms);
        // Not the training rooms (those of the actors' environments, as
        // `actor::rollout` draws them) nor a plain generated:N@3 set.
        for slot in 0..8 {
            let seed = derive_seed(3, &[0x726f_6f6d, slot]);
            for episode in 0..100 {
                let trained = shared::generator::generate(seed, episode).room;
                assert!(!a.rooms.contains(&trained), "slot {slot} episode {episode}");
            }
        }
        for i in 0..100 {
            assert!(!a.rooms.contains(&shared::generator::generate(3, i).room));
        }
        let net = Arc::new(shared::model::PaperMlp::init(1).into());
        let s1 = a.score(&net, ObsLayout::paper(shared::View::Egocentric), 1);
        let s2 = a.score(&net, ObsLayout::paper(shared::View::Egocentric), 2);
        assert_eq!(s1, s2, "independent of threads");
        // The base cell alone is more than nothing: the untrained net moves.
        let base_only = a
            .rooms
            .iter()
            .map(|r| 1.0 / r.free_cells() as f64)
            .sum::<f64>()
            / 6.0;
        assert!(s1.coverage > base_only && s1.coverage <= 1.0, "{s1:?}");
        let mut v = a;
        assert!(v.improves(s1));
        assert!(!v.improves(s1), "a tie is no improvement");
        assert!(v.improves(Score {
            coverage: s1.coverage + 0.01,
            ..s1
        }));
    }
}
