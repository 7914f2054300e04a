//! The resume state of a training run: everything needed to continue exactly.
//!
//! Little-endian binary: magic `SWEEPRUN`, a version, the counters, the RNG
//! positions, the learner (networks and optimizer), the published network, the
//! replay buffer, the metrics window in progress, `checkpoints/best` as it
//! stood, and a CRC-32 of all of it.

use crate::dqn::{Dqn, DqnConfig};
use crate::replay::Replay;
use shared::model::{Network, decode, encode};
use shared::transition::{PACKED_SIZE, Transition};
use thiserror::Error;

const MAGIC: &[u8; 8] = b"SWEEPRUN";
const VERSION: u32 = 4;
/// Version 3 lacks the metrics window and the best checkpoint; it is still
/// read, so that a run of an earlier build can be resumed, but only with
/// this build's 176-byte transitions: the builds of 2026-12-13 between
/// `0345818` and `c5d2542` wrote version 3 with 188-byte ones, and their
/// states are refused as damaged.
const LEGACY: u32 = 3;

#[derive(Debug, Error)]
pub enum StateError {
    #[error("{path}: not a sweep run state")]
    Magic { path: String },
    #[error(
        "{path}: run state version {got} is not supported (this build reads {LEGACY} and {VERSION})"
    )]
    Version { path: String, got: u32 },
    #[error("{path}: the run state is damaged ({what})")]
    Damaged { path: String, what: String },
    #[error("{path}: the run state does not fit the configuration: {what}")]
    Mismatch { path: String, what: String },
}

/// Counters of the run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Counters {
    pub episodes: u64,
    pub env_steps: u64,
    /// Samples the replay ratio still owes.
    pub credit: f64,
    /// Length of metrics.jsonl when this state was saved.
    pub metrics_len: u64,
}

/// The sums behind the next `"kind":"train"` metrics line: saved, so that a
/// resumed run logs the averages an uninterrupted one would.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Window {
    pub loss: f64,
    pub mean_q: f64,
    pub updates: u64,
    /// Over the window's inserted transitions: the sum of the actors'
    /// initial priorities, how many carried one, and how many there were.
    pub priority_sum: f64,
    pub prioritized: u64,
    pub inserted: u64,
}

/// `checkpoints/best` as it stood: a resume writes it back, since a best
/// found after the state was saved belongs to a run that is being redone.
#[derive(Debug, Clone, PartialEq)]
pub struct Best {
    /// Its validation coverage, 0..=1.
    pub coverage: f64,
    /// Its `weights.sweepnet`.
    pub weights: Vec<u8>,
    /// Its `checkpoint.json`.
    pub note: String,
}

/// Everything a run needs to continue.
pub struct RunState {
    pub counters: Counters,
    pub sampler_rng: [u8; 56],
    pub rollout_rng: Vec<u8>,
    pub rollout_episodes: Vec<u64>,
    pub dqn: Dqn,
    pub published: Network,
    pub published_version: u64,
    pub replay: Replay,
    pub window: Window,
    /// `None` from a version-3 state, which kept no record of it.
    pub best: Option<Option<Best>>,
}

impl std::fmt::Debug for RunState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunState")
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

fn put_bytes(out: &mut Vec<u8>, b: &[u8]) {
    out.extend_from_slice(&(b.len() as u64).to_le_bytes());
    out.extend_from_slice(b);
}

/// The parts of a running training, borrowed, to save them.
#[derive(Debug)]
pub struct StateRef<'a> {
    pub counters: Counters,
    pub sampler_rng: [u8; 56],
    pub rollout_rng: &'a [u8],
    pub rollout_episodes: &'a [u64],
    pub dqn: &'a Dqn,
    pub published: &'a Network,
    pub published_version: u64,
    pub replay: &'a Replay,
    pub window: Window,
    pub best: Option<&'a Best>,
}

/// A writer that sums what passes through it.
struct Summed<'a> {
    w: &'a mut dyn std::io::Write,
    crc: crc32fast::Hasher,
}

impl std::io::Write for Summed<'_> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.w.write(b)?;
        self.crc.update(&b[..n]);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }
}

/// Transitions (or priorities) packed for one write: the replay goes out a
/// part at a time, never whole in a second copy.
const PART: usize = 4096;

/// Why a state could not be saved.
#[derive(Debug, Error)]
pub enum SaveError {
    #[error(transparent)]
    Dqn(#[from] crate::dqn::DqnStateError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

impl StateRef<'_> {
    /// The state as bytes (what [`StateRef::save`] writes).
    pub fn encode(&self) -> Result<Vec<u8>, SaveError> {
        let dqn = self.dqn.save_state()?;
        let mut out = Vec::new();
        self.write(&dqn, &mut out)?;
        Ok(out)
    }

    /// Writes the state as the file `path`, whole or not at all.
    pub fn save(&self, path: &std::path::Path) -> Result<(), SaveError> {
        let dqn = self.dqn.save_state()?;
        crate::atomic::write_atomic_with(path, |w| self.write(&dqn, w))?;
        Ok(())
    }

    fn write(&self, dqn: &[u8], w: &mut dyn std::io::Write) -> std::io::Result<()> {
        use std::io::Write;
        let mut sink = Summed {
            w,
            crc: crc32fast::Hasher::new(),
        };
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        let c = &self.counters;
        out.extend_from_slice(&c.episodes.to_le_bytes());
        out.extend_from_slice(&c.env_steps.to_le_bytes());
        out.extend_from_slice(&c.credit.to_le_bytes());
        out.extend_from_slice(&c.metrics_len.to_le_bytes());
        out.extend_from_slice(&self.sampler_rng);
        put_bytes(&mut out, self.rollout_rng);
        out.extend_from_slice(&(self.rollout_episodes.len() as u64).to_le_bytes());
        for e in self.rollout_episodes {
            out.extend_from_slice(&e.to_le_bytes());
        }
        put_bytes(&mut out, dqn);
        put_bytes(
            &mut out,
            &encode(self.published, self.dqn.layout(), self.published_version),
        );
        out.extend_from_slice(&(self.replay.capacity() as u64).to_le_bytes());
        out.extend_from_slice(&self.replay.inserted().to_le_bytes());
        out.extend_from_slice(&(self.replay.len() as u64).to_le_bytes());
        let mut flush = |out: &mut Vec<u8>| -> std::io::Result<()> {
            sink.write_all(out)?;
            out.clear();
            Ok(())
        };
        for (k, t) in self.replay.oldest_first().enumerate() {
            t.pack_into(&mut out);
            if k % PART == PART - 1 {
                flush(&mut out)?;
            }
        }
        match self.replay.priorities() {
            None => out.push(0),
            Some((config, values, max)) => {
                out.push(match config.initial {
                    crate::replay::Initial::Max => 1,
                    crate::replay::Initial::Actor => 2,
                });
                let all = [config.alpha, config.beta, max].into_iter().chain(values);
                for (k, v) in all.enumerate() {
                    out.extend_from_slice(&v.to_le_bytes());
                    if k % PART == PART - 1 {
                        flush(&mut out)?;
                    }
                }
            }
        }
        let w = &self.window;
        for v in [w.loss, w.mean_q, w.priority_sum] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in [w.updates, w.prioritized, w.inserted] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        match self.best {
            None => out.push(0),
            Some(b) => {
                out.push(1);
                out.extend_from_slice(&b.coverage.to_le_bytes());
                put_bytes(&mut out, &b.weights);
                put_bytes(&mut out, b.note.as_bytes());
            }
        }
        flush(&mut out)?;
        let Summed { w, crc } = sink;
        w.write_all(&crc.finalize().to_le_bytes())
    }
}

impl RunState {
    pub fn decode(bytes: &[u8], dqn: DqnConfig, path: &str) -> Result<RunState, StateError> {
        let damaged = |what: &str| StateError::Damaged {
            path: path.to_string(),
            what: what.to_string(),
        };
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(StateError::Magic {
                path: path.to_string(),
            });
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(damaged("checksum mismatch"));
        }
        let mut at: usize = 8;
        let mut take = |n: usize| -> Result<&[u8], StateError> {
            let end = at.checked_add(n).ok_or_else(|| damaged("truncated"))?;
            let s = body.get(at..end).ok_or_else(|| damaged("truncated"))?;
            at += n;
            Ok(s)
        };
        let version = u32::from_le_bytes(take(4)?.try_into().expect("4 bytes"));
        if version != VERSION && version != LEGACY {
            return Err(StateError::Version {
                path: path.to_string(),
                got: version,
            });
        }
        let mut u64_ = || -> Result<u64, StateError> {
            Ok(u64::from_le_bytes(take(8)?.try_into().expect("8 bytes")))
        };
        let episodes = u64_()?;
        let env_steps = u64_()?;
        let credit = f64::from_bits(u64_()?);
        let metrics_len = u64_()?;
        let sampler_rng: [u8; 56] = take(56)?.try_into().expect("56 bytes");
        let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let rollout_rng = take(len)?.to_vec();
        let n = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let mut rollout_episodes = Vec::with_capacity(n.min(1 << 16));
        for _ in 0..n {
            rollout_episodes.push(u64::from_le_bytes(take(8)?.try_into().expect("8")));
        }
        let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let dqn = Dqn::load_state(dqn, take(len)?).map_err(|e| match e {
            crate::dqn::DqnStateError::Mismatch(what) => StateError::Mismatch {
                path: path.to_string(),
                what,
            },
            e => damaged(&e.to_string()),
        })?;
        let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let (header, published) = decode(take(len)?).map_err(|e| damaged(&e.to_string()))?;
        // The actors act with it: it must read the learner's observations.
        if header.layout != dqn.layout() || published.describe() != dqn.params().describe() {
            return Err(damaged("the published network is not the learner's"));
        }
        let capacity = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let inserted = u64::from_le_bytes(take(8)?.try_into().expect("8"));
        let stored = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        // Bounded as a configuration is, before anything is sized by it.
        if capacity == 0
            || stored > capacity
            || capacity > super::config::MAX_REPLAY_CAPACITY
            || !(credit.is_finite() && credit >= 0.0)
        {
            return Err(damaged("replay sizes"));
        }
        let bytes = take(
            stored
                .checked_mul(PACKED_SIZE)
                .ok_or_else(|| damaged("replay sizes"))?,
        )?;
        let mut items = Vec::with_capacity(stored);
        Transition::unpack_all(bytes, &mut items).map_err(|e| damaged(&e.to_string()))?;
        let mut replay = Replay::from_parts(capacity, items, inserted);
        let initial = match take(1)?[0] {
            0 => None,
            1 => Some(crate::replay::Initial::Max),
            2 => Some(crate::replay::Initial::Actor),
            _ => return Err(damaged("replay sampling")),
        };
        let mut f64_ = || -> Result<f64, StateError> {
            Ok(f64::from_le_bytes(take(8)?.try_into().expect("8")))
        };
        if let Some(initial) = initial {
            let config = crate::replay::Prioritized {
                alpha: f64_()?,
                beta: f64_()?,
                initial,
            };
            let max = f64_()?;
            if config.validate().is_err() || !(max.is_finite() && max >= 0.0) {
                return Err(damaged("replay priorities"));
            }
            let values = (0..replay.len())
                .map(|_| f64_())
                .collect::<Result<Vec<_>, _>>()?;
            replay = replay
                .with_priorities(config, &values, max)
                .ok_or_else(|| damaged("replay priorities"))?;
        }
        let (mut window, mut best) = (Window::default(), None);
        if version == VERSION {
            let (loss, mean_q, priority_sum) = (f64_()?, f64_()?, f64_()?);
            let mut u64_ = || -> Result<u64, StateError> {
                Ok(u64::from_le_bytes(take(8)?.try_into().expect("8")))
            };
            window = Window {
                loss,
                mean_q,
                priority_sum,
                updates: u64_()?,
                prioritized: u64_()?,
                inserted: u64_()?,
            };
            best = Some(match take(1)?[0] {
                0 => None,
                1 => {
                    let coverage = f64::from_le_bytes(take(8)?.try_into().expect("8"));
                    let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
                    let weights = take(len)?.to_vec();
                    decode(&weights).map_err(|e| damaged(&format!("best checkpoint: {e}")))?;
                    let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
                    let note = String::from_utf8(take(len)?.to_vec())
                        .map_err(|_| damaged("best checkpoint note"))?;
                    Some(Best {
                        coverage,
                        weights,
                        note,
                    })
                }
                _ => return Err(damaged("best checkpoint")),
            });
        }
        if at != body.len() {
            return Err(damaged("trailing bytes"));
        }
        Ok(RunState {
            counters: Counters {
                episodes,
                env_steps,
                credit,
                metrics_len,
            },
            sampler_rng,
            rollout_rng,
            rollout_episodes,
            dqn,
            published,
            published_version: header.version,
            replay,
            window,
            best,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::model::{ObsLayout, PaperMlp};

    fn saved(best: Option<&Best>, window: Window) -> Vec<u8> {
        saved_with(best, window, &Replay::new(16), 0.5)
    }

    fn saved_with(best: Option<&Best>, window: Window, replay: &Replay, credit: f64) -> Vec<u8> {
        let layout = ObsLayout::paper(shared::View::Egocentric);
        let net: Network = PaperMlp::init(1).into();
        let dqn = Dqn::new(DqnConfig::default(), layout, &net);
        StateRef {
            counters: Counters {
                episodes: 7,
                env_steps: 70,
                credit,
                metrics_len: 99,
            },
            sampler_rng: [3; 56],
            rollout_rng: &[4; 56],
            rollout_episodes: &[1, 2],
            dqn: &dqn,
            published: &net,
            published_version: 5,
            replay,
            window,
            best,
        }
        .encode()
        .unwrap()
    }

    #[test]
    fn the_window_and_the_best_checkpoint_come_back_and_version_3_still_reads() {
        let layout = ObsLayout::paper(shared::View::Egocentric);
        let best = Best {
            coverage: 0.625,
            weights: encode(&PaperMlp::init(2).into(), layout, 11),
            note: r#"{"name":"best"}"#.into(),
        };
        let window = Window {
            loss: 1.5,
            mean_q: -2.25,
            updates: 3,
            priority_sum: 0.75,
            prioritized: 4,
            inserted: 6,
        };
        let s = RunState::decode(&saved(Some(&best), window), DqnConfig::default(), "s").unwrap();
        assert_eq!((s.window, s.best), (window, Some(Some(best))));
        let s = RunState::decode(&saved(None, window), DqnConfig::default(), "s").unwrap();
        assert_eq!(s.best, Some(None));

        // Version 3: the same without the window and the best.
        let v4 = saved(None, window);
        let mut v3 = v4[..v4.len() - 4 - (6 * 8 + 1)].to_vec();
        v3[8..12].copy_from_slice(&LEGACY.to_le_bytes());
        v3.extend_from_slice(&crc32fast::hash(&v3).to_le_bytes());
        let s = RunState::decode(&v3, DqnConfig::default(), "s").unwrap();
        assert_eq!((s.window, s.best), (Window::default(), None));
        assert_eq!(s.counters.episodes, 7);

        // Sizes past what a configuration may ask are damage, refused before
        // anything is sized by them.
        let huge = Replay::new(super::super::config::MAX_REPLAY_CAPACITY + 1);
        for bytes in [
            saved_with(None, window, &huge, 0.5),
            saved_with(None, window, &Replay::new(16), -1.0),
            saved_with(None, window, &Replay::new(16), f64::NAN),
        ] {
            let e = RunState::decode(&bytes, DqnConfig::default(), "s").unwrap_err();
            assert!(e.to_string().contains("replay sizes"), "{e}");
        }

        // Bytes past the end are damage, not a newer field to skip.
        let mut long = v4[..v4.len() - 4].to_vec();
        long.push(0);
        long.extend_from_slice(&crc32fast::hash(&long).to_le_bytes());
        let e = RunState::decode(&long, DqnConfig::default(), "s").unwrap_err();
        assert!(e.to_string().contains("trailing bytes"), "{e}");
    }
}
