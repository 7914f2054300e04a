//! The paper's sinusoidal ε schedule and its troughs (the checkpoint "epochs").

use serde::{Deserialize, Serialize};

/// ε(x) = ε0 · εd^x · ½(1 + cos(2π x n / X)) over the global episode count x.
///
/// The cosine has `n` periods over the `X` episodes of a run; each time it
/// reaches its trough (ε = 0, pure exploitation) the paper checkpoints the
/// network: epochs e1 … en.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sinusoidal {
    /// ε0: the amplitude at the start.
    pub start: f64,
    /// εd: the decay per episode.
    pub decay: f64,
    /// n: the number of periods (and of troughs).
    pub periods: u32,
    /// X: the number of episodes the schedule spans.
    pub episodes: u64,
}

impl Default for Sinusoidal {
    /// The paper's: ε0 = 1, εd = 0.9997, n = 5, X = 10000.
    fn default() -> Self {
        Sinusoidal {
            start: 1.0,
            decay: 0.9997,
            periods: 5,
            episodes: 10_000,
        }
    }
}

/// The most periods a schedule may have.
pub const MAX_PERIODS: u32 = 1000;

impl Sinusoidal {
    /// ε for the episode with global index `x` (0-based).
    pub fn epsilon(&self, x: u64) -> f64 {
        let x = x as f64;
        let phase = std::f64::consts::TAU * x * f64::from(self.periods) / self.episodes as f64;
        // `libm`, not the platform's: the same ε, to the bit, on every
        // machine, so that a lock-step run is the same everywhere.
        (self.start * libm::pow(self.decay, x) * 0.5 * (1.0 + libm::cos(phase))).clamp(0.0, 1.0)
    }

    /// The episodes at which the cosine reaches a trough: the middle of each
    /// period, `X (k - ½) / n` for k = 1 … n, rounded to an episode. In a
    /// run of fewer than `2n` episodes two troughs may round to the same
    /// episode, and the last is kept inside the run, so that every epoch
    /// `e1` … `en` is an episode of it.
    pub fn troughs(&self) -> Vec<u64> {
        (1..=u64::from(self.periods))
            .map(|k| {
                let at =
                    (2 * k - 1) as f64 * self.episodes as f64 / (2.0 * f64::from(self.periods));
                (at.round() as u64).min(self.episodes.saturating_sub(1))
            })
            .collect()
    }

    /// Checks that the schedule can be used.
    pub fn validate(&self) -> Result<(), ScheduleError> {
        if !(0.0..=1.0).contains(&self.start) {
            return Err(ScheduleError::Start(self.start));
        }
        if !(self.decay > 0.0 && self.decay <= 1.0) {
            return Err(ScheduleError::Decay(self.decay));
        }
        if self.periods == 0 || self.episodes == 0 {
            return Err(ScheduleError::Empty);
        }
        // Each trough is a checkpoint, validated on its own rooms.
        if self.periods > MAX_PERIODS {
            return Err(ScheduleError::Periods(self.periods));
        }
        Ok(())
    }
}

/// Why a schedule cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScheduleError {
    #[error("epsilon start {0} is outside 0..=1")]
    Start(f64),
    #[error("epsilon decay {0} is outside (0, 1]")]
    Decay(f64),
    #[error("epsilon periods and episodes must be at least 1")]
    Empty,
    #[error("epsilon periods: {0}, at most {MAX_PERIODS} (each trough is a checkpoint)")]
    Periods(u32),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_paper_formula() {
        let s = Sinusoidal::default();
        assert_eq!(s.epsilon(0), 1.0);
        // x = 1000: 0.9997^1000 · ½(1 + cos(π)) = 0, a trough.
        assert!(s.epsilon(1000) < 1e-12);
        // x = 2000: a crest, decayed: 0.9997^2000.
        assert!((s.epsilon(2000) - 0.9997f64.powi(2000)).abs() < 1e-12);
        let x = 1234;
        let by_hand = 0.9997f64.powi(x)
            * 0.5
            * (1.0 + (std::f64::consts::TAU * f64::from(x) * 5.0 / 10_000.0).cos());
        assert!((s.epsilon(x as u64) - by_hand).abs() < 1e-12);
    }

    #[test]
    fn troughs_are_the_minima() {
        let s = Sinusoidal::default();
        assert_eq!(s.troughs(), vec![1000, 3000, 5000, 7000, 9000]);
        for t in s.troughs() {
            assert!(s.epsilon(t) <= s.epsilon(t - 1) && s.epsilon(t) <= s.epsilon(t + 1));
        }
        let short = Sinusoidal { episodes: 300, ..s };
        assert_eq!(short.troughs(), vec![30, 90, 150, 210, 270]);
        // Fewer episodes than troughs need: shared, and all inside the run.
        assert_eq!(
            Sinusoidal { episodes: 3, ..s }.troughs(),
            vec![0, 1, 2, 2, 2]
        );
        assert_eq!(
            Sinusoidal { episodes: 4, ..s }.troughs(),
            vec![0, 1, 2, 3, 3]
        );
        assert!(
            Sinusoidal {
                periods: MAX_PERIODS + 1,
                ..s
            }
            .validate()
            .is_err()
        );
        assert!(Sinusoidal { decay: 0.0, ..s }.validate().is_err());
    }
}
