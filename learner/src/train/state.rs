//! The resume state of a training run: everything needed to continue exactly.
//!
//! Little-endian binary: magic `SWEEPRUN`, a version, the counters, the RNG
//! positions, the learner (networks and optimizer), the published network, the
//! replay buffer, and a CRC-32 of all of it.

use crate::dqn::{Dqn, DqnConfig};
use crate::replay::Replay;
use shared::model::{Network, decode, encode};
use shared::transition::{PACKED_SIZE, Transition};
use thiserror::Error;

const MAGIC: &[u8; 8] = b"SWEEPRUN";
const VERSION: u32 = 3;

#[derive(Debug, Error)]
pub enum StateError {
    #[error("{path}: not a sweep run state")]
    Magic { path: String },
    #[error("{path}: run state version {got} is not supported (this build reads {VERSION})")]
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
}

impl StateRef<'_> {
    pub fn encode(&self) -> Result<Vec<u8>, crate::dqn::DqnStateError> {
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
        put_bytes(&mut out, &self.dqn.save_state()?);
        put_bytes(
            &mut out,
            &encode(self.published, self.dqn.layout(), self.published_version),
        );
        out.extend_from_slice(&(self.replay.capacity() as u64).to_le_bytes());
        out.extend_from_slice(&self.replay.inserted().to_le_bytes());
        out.extend_from_slice(&(self.replay.len() as u64).to_le_bytes());
        for t in self.replay.oldest_first() {
            t.pack_into(&mut out);
        }
        match self.replay.priorities() {
            None => out.push(0),
            Some((config, values, max)) => {
                out.push(match config.initial {
                    crate::replay::Initial::Max => 1,
                    crate::replay::Initial::Actor => 2,
                });
                for v in [config.alpha, config.beta, max].into_iter().chain(values) {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        Ok(out)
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
        let mut at = 8;
        let mut take = |n: usize| -> Result<&[u8], StateError> {
            let s = body.get(at..at + n).ok_or_else(|| damaged("truncated"))?;
            at += n;
            Ok(s)
        };
        let version = u32::from_le_bytes(take(4)?.try_into().expect("4 bytes"));
        if version != VERSION {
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
        let dqn = Dqn::load_state(dqn, take(len)?).map_err(|e| damaged(&e.to_string()))?;
        let len = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let (header, published) = decode(take(len)?).map_err(|e| damaged(&e.to_string()))?;
        let capacity = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        let inserted = u64::from_le_bytes(take(8)?.try_into().expect("8"));
        let stored = u64::from_le_bytes(take(8)?.try_into().expect("8")) as usize;
        if capacity == 0 || stored > capacity {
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
            let values = (0..replay.len())
                .map(|_| f64_())
                .collect::<Result<Vec<_>, _>>()?;
            replay = replay
                .with_priorities(config, &values, max)
                .ok_or_else(|| damaged("replay priorities"))?;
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
        })
    }
}
