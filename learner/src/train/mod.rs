//! `sweep train`: the paper's DQN, trained on generated rooms.
//!
//! Actors are processes (`remote`: over shared memory or gRPC) or, with
//! `--transport thread`, one thread that steps K environments and streams
//! transitions over a bounded channel, reading back the weights and ε the
//! learner publishes; the learner trains the configured number of samples per
//! inserted transition. A run directory holds
//! `config.toml` (the resolved configuration), `metrics.jsonl`,
//! `checkpoints/` (`initial`, `e1` … `en` at the ε troughs, periodic `ep-N`,
//! `best`, `final`, and `resume.state` to continue with `--resume`) and
//! `run.lock`, which the process training the run holds locked.
//!
//! `--deterministic` steps one environment in lock-step with the updates, on
//! one thread, so that every episode end is a point where the whole state can
//! be saved: a run stopped there and resumed ends bit-identical to one that
//! never stopped. Otherwise a resumed run restarts the episodes that were in
//! progress. Either way the resume state is saved with every periodic
//! checkpoint as well as when the run stops or ends, so that a learner that
//! was killed (`kill -9`, a lost host) continues from its last periodic
//! checkpoint.

mod config;
mod remote;
mod state;
mod validate;

pub use config::{TrainArgs, TrainConfig, Transport, default_actors};
pub use state::{Best, Counters, RunState, StateError, StateRef, Window};

use crate::agent_spec::WEIGHTS_FILE;
use crate::atomic::{write_atomic, write_dir_atomic};
use crate::config::{ConfigError, load_toml};
use crate::dqn::Dqn;
use crate::progress;
use crate::replay::{Batch, Replay};
use actor::{EpisodeReport, RolloutConfig, VecRollout};
use anyhow::Context;
use serde_json::json;
use shared::SweepRng;
use shared::model::{Network, ObsLayout, decode, describe, encode, to_safetensors};
use shared::rng::derive_seed;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

pub const CONFIG_FILE: &str = "config.toml";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const RESUME_FILE: &str = "resume.state";
pub const LOCK_FILE: &str = "run.lock";

/// Another process is training in the run directory.
#[derive(Debug, thiserror::Error)]
#[error(
    "{dir}: another process is training this run ({LOCK_FILE} is locked); wait for it to end, \
     or choose another --run-dir"
)]
pub struct RunBusy {
    pub dir: String,
}

/// What resuming a run that has trained all its episodes and written its
/// final checkpoint says, having changed nothing.
#[derive(Debug, thiserror::Error)]
#[error(
    "the run is already finished: {episodes} episodes ({updates} updates); checkpoints in {}",
    checkpoints.display()
)]
pub struct Finished {
    episodes: u64,
    updates: u64,
    checkpoints: PathBuf,
}

/// Removes what a killed process of this run left half-written in
/// `checkpoints/` (`.NAME.tmpPID` files, `.NAME.newPID` directories; the
/// resume state's can be as large as the replay): with the run locked, no
/// other process is writing them.
fn remove_stale_temporaries(checkpoints: &Path) {
    remove_stale(checkpoints, crate::atomic::is_temporary);
}

/// Temporary files of a `config.toml` written in `dir` by a process that
/// died mid-write: only the run's own (the directory may be the user's).
fn remove_stale_config_temporaries(dir: &Path) {
    remove_stale(dir, |name| {
        name.starts_with(".config.toml.tmp") && crate::atomic::is_temporary(name)
    });
}

/// Removes the entries of `dir` whose names `stale` picks.
fn remove_stale(dir: &Path, stale: impl Fn(&str) -> bool) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        if !stale(&e.file_name().to_string_lossy()) {
            continue;
        }
        let path = e.path();
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match removed {
            Ok(()) => tracing::info!(path = %path.display(), "removed a half-written file"),
            Err(why) => tracing::warn!(path = %path.display(), %why, "cannot remove"),
        }
    }
}

/// What a failed save of the run's state costs (the context of its error).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct StateNotSaved(String);

/// Whether the run in `dir` stopped (was killed) before it saved its first
/// state, as its start leaves it: no resume state, no checkpoint but the
/// untrained network's (`initial`, and `best` from it), and no episode in
/// its metrics. Nothing was trained, so it may start afresh; anything else
/// there (a state deleted by hand, pruned checkpoints) is a run's.
fn never_saved(dir: &Path) -> bool {
    let checkpoints = dir.join("checkpoints");
    if checkpoints.join(RESUME_FILE).exists() {
        return false;
    }
    let Ok(entries) = std::fs::read_dir(&checkpoints) else {
        return false;
    };
    let untrained = |name: &str| {
        let note = std::fs::read(checkpoints.join(name).join("checkpoint.json"));
        note.ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|n| n["episode"] == 0 && (name == "initial" || n["from"] == "initial"))
    };
    let only_untrained = entries.flatten().all(|e| {
        let name = e.file_name();
        let name = name.to_string_lossy();
        crate::atomic::is_temporary(&name)
            || ((name == "initial" || name == "best") && untrained(&name))
    });
    if !only_untrained {
        return false;
    }
    // What a start writes there before its first state: the untrained
    // network's validation line (a kill may cut it short). Anything more is
    // a run's; and a run's metrics are not read whole.
    let metrics = match shared::bounded_read::read(&dir.join(METRICS_FILE), 64 << 10) {
        Ok(m) => m,
        Err(e) => return e.kind() == std::io::ErrorKind::NotFound,
    };
    let initial = |line: &[u8]| {
        serde_json::from_slice::<serde_json::Value>(line)
            .is_ok_and(|v| v["kind"] == "validation" && v["checkpoint"] == "initial")
    };
    match metrics.iter().rposition(|&b| b == b'\n') {
        Some(end) => {
            metrics[end + 1..].is_empty() && metrics[..end].split(|&b| b == b'\n').all(initial)
        }
        // Nothing, or the first line cut short.
        None => true,
    }
}

/// Locks `dir` for this process's run, until the file is dropped: two
/// learners in one directory would truncate each other's metrics and
/// overwrite each other's states and checkpoints.
pub fn lock_run_dir(dir: &Path) -> anyhow::Result<std::fs::File> {
    std::fs::create_dir_all(dir).with_context(|| {
        // "File exists" alone does not say which: the path or one above it.
        let file = dir
            .ancestors()
            .find(|a| a.is_file())
            .map(|f| format!(" ({} is a file)", f.display()))
            .unwrap_or_default();
        format!("{}: cannot create the run directory{file}", dir.display())
    })?;
    let path = dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("{}: cannot open", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(RunBusy {
            dir: dir.display().to_string(),
        }
        .into()),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("{}: cannot lock", path.display()))
        }
    }
}

/// Such a network would be refused when loaded: better no checkpoint.
fn refuse_non_finite(dir: &Path, net: &Network) -> anyhow::Result<()> {
    match net.first_non_finite() {
        Some(i) => anyhow::bail!(
            "{}: not written: parameter {i} of the network is not finite (training diverged)",
            dir.display()
        ),
        None => Ok(()),
    }
}

/// Writes a checkpoint directory: the network, its safetensors export, and a
/// note. Returns the network's encoded weights, as written.
fn write_checkpoint(
    dir: &Path,
    net: &Network,
    layout: ObsLayout,
    version: u64,
    note: &serde_json::Value,
) -> anyhow::Result<Vec<u8>> {
    refuse_non_finite(dir, net)?;
    let weights = encode(net, layout, version);
    // One whole set: a crash must not pair a new network with an old note.
    write_dir_atomic(
        dir,
        &[
            (WEIGHTS_FILE, &weights),
            ("weights.safetensors", &to_safetensors(net, layout)),
            ("checkpoint.json", note.to_string().as_bytes()),
        ],
    )?;
    Ok(weights)
}

/// The training knobs one ingest step reads.
struct Knobs {
    learning_starts: usize,
    samples_per_insert: f64,
    batch_size: usize,
    publish_every: u64,
    log_every: u64,
}

struct Run {
    config: TrainConfig,
    dir: PathBuf,
    layout: ObsLayout,
    dqn: Dqn,
    replay: Replay,
    rollout: VecRollout,
    sampler: SweepRng,
    published: Network,
    published_version: u64,
    counters: Counters,
    metrics: std::fs::File,
    validation: validate::Validation,
    /// The metrics window in progress.
    window: Window,
    /// What `checkpoints/best` holds, kept for the resume state.
    best: Option<Best>,
    /// With the actor thread: the rollout's saved state as of the last
    /// message taken in. That is what a resume state must hold: `rollout` is
    /// a stand-in while the thread runs, and ahead of what was taken in
    /// once it is back.
    rollout_away: Option<(Vec<u8>, Vec<u64>)>,
    /// Episodes in the last state saved (or resumed from): what a resume
    /// would go on from if the next save failed.
    saved_episodes: Option<u64>,
}

impl Run {
    fn rollout_config(c: &TrainConfig) -> RolloutConfig {
        RolloutConfig {
            envs: c.envs,
            max_steps: c.max_steps,
            layout: c.layout(),
            step_penalty: c.step_penalty,
            hint_bonus: c.hint_bonus,
            n_steps: c.n_steps,
            gamma: c.dqn.gamma,
            priorities: c.actor_priorities(),
            seed: derive_seed(c.seed, &[0x726f_6c6c]),
        }
    }

    fn fresh(config: TrainConfig, dir: PathBuf) -> anyhow::Result<Run> {
        std::fs::create_dir_all(dir.join("checkpoints"))
            .with_context(|| format!("{}: cannot create the run directory", dir.display()))?;
        write_atomic(&dir.join(CONFIG_FILE), toml::to_string(&config)?.as_bytes())?;
        let init = Network::init(
            config.model,
            &config.layout(),
            config.hidden_units,
            config.filters,
            derive_seed(config.seed, &[0x006e_6574]),
        );
        let metrics = std::fs::File::create(dir.join(METRICS_FILE))
            .with_context(|| format!("{}: cannot create", dir.join(METRICS_FILE).display()))?;
        Ok(Run {
            layout: config.layout(),
            dqn: Dqn::new(config.dqn, config.layout(), &init),
            replay: match config.prioritized {
                Some(p) => Replay::prioritized(config.replay_capacity, p),
                None => Replay::new(config.replay_capacity),
            },
            rollout: VecRollout::new(Self::rollout_config(&config)),
            sampler: SweepRng::new(derive_seed(config.seed, &[0x7361_6d70])),
            published: init,
            published_version: 0,
            counters: Counters {
                episodes: 0,
                env_steps: 0,
                credit: 0.0,
                metrics_len: 0,
            },
            metrics,
            validation: validate::Validation::new(
                config.seed,
                config.validation_rooms,
                config.max_steps,
            ),
            window: Window::default(),
            best: None,
            rollout_away: None,
            saved_episodes: None,
            config,
            dir,
        })
    }

    fn resume(dir: PathBuf) -> anyhow::Result<Run> {
        let file = dir.join(CONFIG_FILE);
        let config: TrainConfig = load_toml(&file)?;
        // A hand-edited value is refused here, as it would be at the start.
        config
            .validate()
            .with_context(|| format!("{}: not a configuration to resume", file.display()))?;
        let path = dir.join("checkpoints").join(RESUME_FILE);
        let mismatch = |what: String| -> anyhow::Error {
            StateError::Mismatch {
                path: path.display().to_string(),
                what,
            }
            .into()
        };
        let bytes = std::fs::read(&path).map_err(|e| {
            let what = if e.kind() != std::io::ErrorKind::NotFound {
                format!("{}: cannot read", path.display())
            } else if never_saved(&dir) {
                format!(
                    "{}: no saved state to resume from: the run stopped before it saved its \
                     first one, and nothing was trained; start it again without --resume",
                    path.display()
                )
            } else {
                format!("{}: no saved state to resume from", path.display())
            };
            anyhow::Error::from(e).context(what)
        })?;
        let s = RunState::decode(&bytes, config.dqn, &path.display().to_string())?;
        let rollout = VecRollout::restore(
            Self::rollout_config(&config),
            &s.rollout_rng,
            &s.rollout_episodes,
        )
        .with_context(|| {
            format!(
                "{}: the saved rollout does not fit the configuration (it steps {} \
                 environments, config.toml says envs = {})",
                path.display(),
                s.rollout_episodes.len(),
                config.envs
            )
        })?;
        let saved_priority = s.replay.sampling();
        if saved_priority != config.prioritized {
            let sampled = |p: Option<crate::replay::Prioritized>| {
                p.map_or("uniformly".into(), |p| format!("by priority ({p:?})"))
            };
            return Err(mismatch(format!(
                "its replay is sampled {}, config.toml says {}",
                sampled(saved_priority),
                sampled(config.prioritized)
            )));
        }
        if s.replay.capacity() != config.replay_capacity {
            return Err(mismatch(format!(
                "its replay holds {} transitions, config.toml says replay_capacity = {}",
                s.replay.capacity(),
                config.replay_capacity
            )));
        }
        if s.dqn.layout() != config.layout() {
            return Err(mismatch(format!(
                "its network takes the {} observation, config.toml says {}",
                s.dqn.layout(),
                config.layout()
            )));
        }
        let (have, want) = (
            s.dqn.params().describe(),
            describe(config.model, config.hidden_units, config.filters),
        );
        if have != want {
            return Err(mismatch(format!(
                "its network is {have}, config.toml says {want}"
            )));
        }
        let checkpoints = dir.join("checkpoints");
        if s.counters.episodes >= config.episodes
            && checkpoints.join("final").join(WEIGHTS_FILE).exists()
        {
            // Going on would start actors for nothing, and cut and write
            // again the metrics the run wrote after its last state.
            return Err(Finished {
                episodes: s.counters.episodes,
                updates: s.dqn.updates(),
                checkpoints,
            }
            .into());
        }
        if s.counters.episodes > config.episodes {
            // A run never trains past its episodes: config.toml was edited.
            return Err(mismatch(format!(
                "it has trained {} episodes, and config.toml says the run has {}",
                s.counters.episodes, config.episodes
            )));
        }
        // Metrics written after the saved state would be written again: drop them.
        let metrics_path = dir.join(METRICS_FILE);
        let cannot = || format!("{}: cannot continue the metrics", metrics_path.display());
        let metrics = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&metrics_path)
            .with_context(cannot)?;
        // A state is saved between updates: its credit is under a batch. A
        // larger one (a hand-edited state) would train for ever at once.
        if s.counters.credit >= config.batch_size as f64 {
            return Err(StateError::Damaged {
                path: path.display().to_string(),
                what: format!(
                    "its replay credit {} is not under a batch ({})",
                    s.counters.credit, config.batch_size
                ),
            }
            .into());
        }
        let held = metrics.metadata().with_context(cannot)?.len();
        if held < s.counters.metrics_len {
            // Growing it would pad it with zero bytes: an older copy, not
            // this state's metrics.
            return Err(mismatch(format!(
                "{} holds {held} bytes, and the state was saved after {} bytes of it \
                     (an older copy of the run?)",
                metrics_path.display(),
                s.counters.metrics_len
            )));
        }
        // Cut anywhere but after this state's last episode, the file would
        // lose lines, or keep half of one (a state copied from another run).
        let mut metrics = metrics;
        let last = last_episode_line(&mut metrics, s.counters.metrics_len).with_context(cannot)?;
        let expected = s.counters.episodes.checked_sub(1);
        let found = match &last {
            MetricsEnd::Episode(line) => serde_json::from_slice::<serde_json::Value>(line)
                .ok()
                .and_then(|v| v["episode"].as_u64()),
            _ => None,
        };
        if matches!(last, MetricsEnd::MidLine) || (expected.is_some() && found != expected) {
            return Err(mismatch(format!(
                "it was saved after {} episodes and {} bytes of {}, which {} (a state \
                     of another run?)",
                s.counters.episodes,
                s.counters.metrics_len,
                metrics_path.display(),
                match (&last, found) {
                    (MetricsEnd::MidLine, _) => "end mid-line there".to_string(),
                    (_, Some(n)) => format!("end with episode {n} there"),
                    _ => "hold no episode up to there".to_string(),
                }
            )));
        }
        metrics
            .set_len(s.counters.metrics_len)
            .with_context(cannot)?;
        std::io::Seek::seek(&mut metrics, std::io::SeekFrom::End(0))?;
        let best = match s.best {
            Some(best) => {
                // A best found after the state was saved is undone with the
                // rest of what followed it.
                if let Some(b) = &best {
                    restore_best(&dir, b, &path)?;
                }
                best
            }
            // An earlier build's state: the directory is all there is.
            None => best_from_dir(&dir),
        };
        tracing::info!(episodes = s.counters.episodes, "resuming");
        let later = checkpoints_after(&dir.join("checkpoints"), s.counters.episodes);
        if !later.is_empty() {
            // Left, not removed: they are sound networks of the undone part,
            // and the run writes each again as it comes back to it.
            eprintln!(
                "warning: {} in {} {} of the undone part of the run (after episode {}): \
                 the run writes {} again when it gets there",
                later.join(", "),
                dir.join("checkpoints").display(),
                if later.len() == 1 { "is" } else { "are" },
                s.counters.episodes,
                if later.len() == 1 { "it" } else { "them" }
            );
        }
        Ok(Run {
            layout: config.layout(),
            dqn: s.dqn,
            replay: s.replay,
            rollout,
            sampler: SweepRng::from_state(&s.sampler_rng),
            published: s.published,
            published_version: s.published_version,
            counters: s.counters,
            metrics,
            validation: {
                let mut v = validate::Validation::new(
                    config.seed,
                    config.validation_rooms,
                    config.max_steps,
                );
                v.best = best.as_ref().map(|b| b.coverage);
                v
            },
            window: s.window,
            best,
            rollout_away: None,
            saved_episodes: Some(s.counters.episodes),
            config,
            dir,
        })
    }

    /// Appends one line to `metrics.jsonl`, saying where a failed write went.
    fn log(&mut self, line: &dyn std::fmt::Display) -> anyhow::Result<()> {
        // One write a line, so that a crash leaves at most the last line
        // unfinished, never two lines run together.
        self.metrics
            .write_all(format!("{line}\n").as_bytes())
            .with_context(|| {
                format!(
                    "{}: cannot write the metrics",
                    self.dir.join(METRICS_FILE).display()
                )
            })
    }

    fn save_state(&mut self) -> anyhow::Result<()> {
        // A state that could not be resumed must not replace one that can.
        if self.dqn.params().first_non_finite().is_some() {
            return Err(diverged(self, "a weight"));
        }
        let metrics = self.dir.join(METRICS_FILE);
        let cannot = || format!("{}: cannot write the metrics", metrics.display());
        self.metrics.flush().with_context(cannot)?;
        self.metrics.sync_all().with_context(cannot)?;
        self.counters.metrics_len = self.metrics.metadata().with_context(cannot)?.len();
        let (rollout_rng, rollout_episodes) = self
            .rollout_away
            .clone()
            .unwrap_or_else(|| self.rollout.save());
        let state = StateRef {
            counters: self.counters,
            sampler_rng: self.sampler.state(),
            rollout_rng: &rollout_rng,
            rollout_episodes: &rollout_episodes,
            dqn: &self.dqn,
            published: &self.published,
            published_version: self.published_version,
            replay: &self.replay,
            window: self.window,
            best: self.best.as_ref(),
        };
        let path = self.dir.join("checkpoints").join(RESUME_FILE);
        // The write's own error names the file (and is an I/O error, for
        // the exit status); the context says what the failure costs.
        let episodes = self.counters.episodes;
        let saved = self.saved_episodes;
        state
            .save(&path)
            .map_err(|e| match e {
                state::SaveError::Io(e) => anyhow::Error::from(e),
                state::SaveError::Dqn(e) => e.into(),
            })
            .with_context(|| {
                StateNotSaved(match saved {
                    Some(n) if n == episodes => format!(
                        "the state after {episodes} episodes was saved, but not again with the \
                     metrics written since"
                    ),
                    Some(n) => format!(
                        "the state after {episodes} episodes was not saved: --resume would go on \
                     from the last one saved, after {n} episodes"
                    ),
                    None => format!("the state after {episodes} episodes was not saved"),
                })
            })?;
        self.saved_episodes = Some(episodes);
        Ok(())
    }

    /// The run's identity for actors: stable across `--resume`.
    fn run_id(&self) -> String {
        let dir = std::fs::canonicalize(&self.dir).unwrap_or_else(|_| self.dir.clone());
        let hash = actor::wire::fnv1a(&[
            dir.to_string_lossy().as_bytes(),
            &self.config.seed.to_le_bytes(),
        ]);
        format!("{}-{:08x}", self.config.preset, hash as u32)
    }

    /// Writes checkpoint `name`, then scores it on the validation rooms and
    /// keeps it as `best` if it beats every earlier one.
    fn checkpoint_validated(&mut self, name: &str) -> anyhow::Result<()> {
        let net = Arc::new(self.dqn.params());
        refuse_non_finite(&self.dir.join("checkpoints").join(name), &net)?;
        // The checkpoint comes last: a run whose `final` is written has also
        // validated it and updated `best`, which is what `--resume` takes
        // for finished (a kill during the final validation is resumed).
        if self.config.validation_rooms > 0 {
            self.validate(name, &net)?;
        }
        self.checkpoint(name, &net)
    }

    /// Scores `net`, checkpoint `name`, on the validation rooms, logs it, and
    /// writes it as `best` if it scores higher than any before it.
    fn validate(&mut self, name: &str, net: &Arc<Network>) -> anyhow::Result<()> {
        let threads = crate::eval::default_threads();
        let score = self.validation.score(net, self.layout, threads);
        let best = self.validation.improves(score);
        let line = json!({
            "kind": "validation",
            "checkpoint": name,
            "episode": self.counters.episodes,
            "updates": self.dqn.updates(),
            "coverage": score.coverage,
            "collisions": score.collisions,
            "best": best,
        });
        self.log(&line)?;
        if best {
            let note = json!({
                "name": "best",
                "from": name,
                "episode": self.counters.episodes,
                "updates": self.dqn.updates(),
                "validation_coverage": score.coverage,
                "validation_collisions": score.collisions,
                "validation_rooms": format!(
                    "generated:{}@{}",
                    self.config.validation_rooms,
                    self.validation.rooms_seed()
                ),
            });
            let weights = write_checkpoint(
                &self.dir.join("checkpoints").join("best"),
                net,
                self.layout,
                self.dqn.updates(),
                &note,
            )?;
            self.best = Some(Best {
                coverage: score.coverage,
                weights,
                note: note.to_string(),
            });
        }
        Ok(())
    }

    fn checkpoint(&self, name: &str, net: &Network) -> anyhow::Result<()> {
        let note = json!({
            "name": name,
            "episode": self.counters.episodes,
            "updates": self.dqn.updates(),
            "env_steps": self.counters.env_steps,
            // That of the last episode it trained on: 0 at a trough.
            "epsilon": self
                .config
                .epsilon
                .epsilon(self.counters.episodes.saturating_sub(1)),
        });
        write_checkpoint(
            &self.dir.join("checkpoints").join(name),
            net,
            self.layout,
            self.dqn.updates(),
            &note,
        )
        .map(drop)
    }
}

/// The checkpoints in `dir` written after `episodes` episodes (by their
/// notes), in natural order; `best` is the state's own, restored.
fn checkpoints_after(dir: &Path, episodes: u64) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut later: Vec<String> = entries
        .flatten()
        .filter_map(|e| {
            // Hidden ones are set aside or half-written, not the run's.
            let name = e
                .file_name()
                .into_string()
                .ok()
                .filter(|n| !n.starts_with('.'))?;
            let note = std::fs::read(e.path().join("checkpoint.json")).ok()?;
            let at =
                serde_json::from_slice::<serde_json::Value>(&note).ok()?["episode"].as_u64()?;
            (name != "best" && at > episodes).then_some(name)
        })
        .collect();
    later.sort_by(|a, b| crate::campaign::spec::natural_cmp(a, b));
    later
}

/// A run's `checkpoints/best` as its files hold it, if they can be read
/// (resuming the state of an earlier build, which kept no copy).
fn best_from_dir(dir: &Path) -> Option<Best> {
    let best = dir.join("checkpoints/best");
    let note = std::fs::read_to_string(best.join("checkpoint.json")).ok()?;
    let coverage =
        serde_json::from_str::<serde_json::Value>(&note).ok()?["validation_coverage"].as_f64()?;
    let weights = std::fs::read(best.join(WEIGHTS_FILE)).ok()?;
    // A damaged one would go into the next resume state, and refuse it.
    decode(&weights).ok()?;
    Some(Best {
        coverage,
        weights,
        note,
    })
}

/// Writes `checkpoints/best` back as the resume state at `state` saw it.
fn restore_best(dir: &Path, best: &Best, state: &Path) -> anyhow::Result<()> {
    let damaged = |what: &str| StateError::Damaged {
        path: state.display().to_string(),
        what: format!("best checkpoint: {what}"),
    };
    let (header, net) = decode(&best.weights).map_err(|e| damaged(&e.to_string()))?;
    let note: serde_json::Value =
        serde_json::from_str(&best.note).map_err(|e| damaged(&e.to_string()))?;
    write_checkpoint(
        &dir.join("checkpoints/best"),
        &net,
        header.layout,
        header.version,
        &note,
    )
    .map(drop)
}

/// `BASE/PRESET`, or the first of `BASE/PRESET-2`, `-3`, … that holds no run:
/// a run without `--run-dir` never collides with an earlier one.
fn fresh_run_dir(base: &Path, preset: &str) -> PathBuf {
    let taken = |d: &Path| d.join(CONFIG_FILE).exists();
    let first = base.join(preset);
    if !taken(&first) {
        return first;
    }
    (2..)
        .map(|n| base.join(format!("{preset}-{n}")))
        .find(|d| !taken(d))
        .expect("some number is free")
}

/// `sweep learner` flags: training flags, for actors started elsewhere.
#[derive(Debug, Clone, clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub train: TrainArgs,
}

/// `sweep learner`: `sweep train` that listens on a known address and
/// starts no actors unless asked.
pub fn run_learner(args: &LearnerArgs) -> anyhow::Result<()> {
    let mut train = args.train.clone();
    train.listen.get_or_insert_with(|| "127.0.0.1:50051".into());
    // Under the file, not over it: a file that says `actors = 2` gets two.
    train.learner_defaults = true;
    check_resume_args(&train)?;
    run(&train)
}

/// How the first bytes of a metrics file end.
#[derive(Debug, PartialEq, Eq)]
enum MetricsEnd {
    MidLine,
    NoEpisode,
    /// The last episode line.
    Episode(Vec<u8>),
}

/// Whether a metrics line is an object of this `kind`: `"kind"`, a colon
/// and the kind's name, however spaced, without parsing the rest (an
/// accounting line can be megabytes). A string value cannot fake it: its
/// quotes are escaped.
pub fn line_is_kind(line: &[u8], kind: &str) -> bool {
    let key = br#""kind""#;
    let mut rest = line;
    while let Some(at) = rest.windows(key.len()).position(|w| w == key) {
        let after = rest[at + key.len()..].trim_ascii_start();
        if let Some(value) = after.strip_prefix(b":") {
            let value = value.trim_ascii_start();
            if let Some(v) = value.strip_prefix(b"\"")
                && let Some(v) = v.strip_prefix(kind.as_bytes())
                && v.starts_with(b"\"")
            {
                return true;
            }
        }
        rest = &rest[at + key.len()..];
    }
    false
}

/// The longest metrics line read back as a possible episode line (they are
/// about 250 bytes, training lines less); longer ones (accounting) are
/// passed over unread.
pub const MAX_EPISODE_LINE: usize = 64 << 10;

/// How `file`'s first `end` bytes end, read backwards.
fn last_episode_line(file: &mut std::fs::File, end: u64) -> std::io::Result<MetricsEnd> {
    use std::io::{Read, Seek, SeekFrom};
    const CHUNK: u64 = 64 << 10;
    if end == 0 {
        return Ok(MetricsEnd::NoEpisode);
    }
    let mut byte = [0u8];
    file.seek(SeekFrom::Start(end - 1))?;
    file.read_exact(&mut byte)?;
    if byte[0] != b'\n' {
        return Ok(MetricsEnd::MidLine);
    }
    // The line being read: its end so far, or none once it is too long to
    // be an episode's.
    let mut line: Option<Vec<u8>> = Some(Vec::new());
    let prepend = |line: &mut Option<Vec<u8>>, part: &[u8]| {
        if let Some(l) = line {
            if l.len() + part.len() > MAX_EPISODE_LINE {
                *line = None;
            } else {
                l.splice(0..0, part.iter().copied());
            }
        }
    };
    let episode = |line: &Option<Vec<u8>>| {
        line.as_ref()
            .filter(|l| line_is_kind(l, "episode"))
            .map(|l| MetricsEnd::Episode(l.clone()))
    };
    // Past the last newline, which ends the last line.
    let mut pos = end - 1;
    let mut chunk = Vec::new();
    while pos > 0 {
        let n = CHUNK.min(pos);
        pos -= n;
        chunk.resize(n as usize, 0);
        file.seek(SeekFrom::Start(pos))?;
        file.read_exact(&mut chunk)?;
        let mut right = chunk.len();
        while let Some(nl) = chunk[..right].iter().rposition(|&b| b == b'\n') {
            prepend(&mut line, &chunk[nl + 1..right]);
            if let Some(found) = episode(&line) {
                return Ok(found);
            }
            line = Some(Vec::new());
            right = nl;
        }
        prepend(&mut line, &chunk[..right]);
    }
    Ok(episode(&line).unwrap_or(MetricsEnd::NoEpisode))
}

/// The error that ends a run whose network has diverged: nothing of it is
/// saved, so the checkpoints and the resume state are of before.
fn diverged(run: &Run, what: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "training diverged at update {}: {what} is not finite; nothing after the last \
         checkpoint is kept (try a lower [dqn] learning_rate than {})",
        run.dqn.updates(),
        run.config.dqn.learning_rate
    )
}

/// The actors failed, not the learner (one that kept crashing, a lost actor
/// thread): what the learner took in is sound, and is saved before the run
/// stops with the error.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub(crate) struct ActorsFailed(pub String);

/// `word` as a shell reads it back: quoted where it holds anything but
/// the characters of plain paths and addresses.
fn shell_word(word: &str) -> String {
    let plain = |c: char| c.is_ascii_alphanumeric() || "/._-:@=+,".contains(c);
    if !word.is_empty() && word.chars().all(plain) {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', r"'\''"))
    }
}

/// The command that continues a stopped run as it was served: a learner's
/// actors elsewhere rejoin it only at the same address, with the same keys.
fn resume_hint(args: &TrainArgs, dir: &Path) -> String {
    let command = if args.learner_defaults {
        "learner"
    } else {
        "train"
    };
    let mut hint = format!(
        "sweep {command} --resume --run-dir {}",
        shell_word(&dir.display().to_string())
    );
    if let Some(listen) = &args.listen {
        hint.push_str(&format!(" --listen {}", shell_word(listen)));
    }
    let s = &args.security;
    for (flag, path) in [
        ("--tls-cert", &s.tls_cert),
        ("--tls-key", &s.tls_key),
        ("--token-file", &s.token_file),
    ] {
        if let Some(p) = path {
            hint.push_str(&format!(" {flag} {}", shell_word(&p.display().to_string())));
        }
    }
    if s.insecure {
        hint.push_str(" --insecure");
    }
    hint
}

/// Refuses the flags of a listening learner where the run's actors are
/// threads of its own: nothing would listen, and nothing would say so.
fn check_listening(args: &TrainArgs, config: &TrainConfig) -> Result<(), ConfigError> {
    if config.uses_actor_processes() {
        return Ok(());
    }
    if args.learner_defaults {
        return Err(config.not_for_a_learner());
    }
    let s = &args.security;
    let given = config::given(&[
        ("--listen", args.listen.is_some()),
        ("--tls-cert", s.tls_cert.is_some()),
        ("--tls-key", s.tls_key.is_some()),
        ("--token-file", s.token_file.is_some()),
        ("--insecure", s.insecure),
    ]);
    if given.is_empty() {
        return Ok(());
    }
    Err(ConfigError::Value(format!(
        "{}: this run's actors are threads of its own process (--deterministic, or \
         transport = \"thread\"), so it listens for none; leave {} out, or train with \
         actor processes",
        given.join(", "),
        if given.len() == 1 { "it" } else { "them" }
    )))
}

/// `sweep train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let listen = args
        .listen
        .clone()
        .unwrap_or_else(|| "127.0.0.1:0".to_string());
    // A resumed run's configuration is its own; a fresh one's is resolved
    // here, once (its preset names the default run directory).
    let fresh = if args.resume {
        None
    } else {
        Some(args.resolve()?)
    };
    // Before the flags of listening are read (a missing certificate is not
    // the point where nothing listens), and before a resume changes a file.
    match (&fresh, &args.run_dir) {
        (Some(config), _) => check_listening(args, config)?,
        (None, Some(dir)) => {
            // One that cannot be read is refused by the resume itself.
            if let Ok(saved) = load_toml::<TrainConfig>(&dir.join(CONFIG_FILE)) {
                check_listening(args, &saved)?;
            }
        }
        (None, None) => {}
    }
    // Before anything is written: a refused address leaves no half-made run.
    let security = args.security.resolve(&listen)?;
    if let (true, Some(config)) = (args.dry_run, &fresh) {
        crate::stdout::write(&toml::to_string(config)?)?;
        return Ok(());
    }
    let dir = match (&args.run_dir, &fresh) {
        (Some(d), _) => d.clone(),
        (None, c) => {
            let preset = c.as_ref().map_or("paper", |c| c.preset.as_str());
            let d = fresh_run_dir(Path::new("runs"), preset);
            eprintln!("writing the run to {}", d.display());
            d
        }
    };
    // Before anything is written: a Ctrl-C during the first validation must
    // stop the run where it can be resumed, not kill it half-made.
    let stop = crate::signals::stop_flag();
    // A resume of a directory that is not there is refused by name below.
    let made_dir = !dir.exists();
    // Nor does a directory that holds no run get a lock file left in it.
    let _lock = if fresh.is_some() || dir.join(CONFIG_FILE).exists() {
        Some(lock_run_dir(&dir)?)
    } else {
        None
    };
    if fresh.is_some() && dir.join(CONFIG_FILE).exists() {
        if !never_saved(&dir) {
            let with_state = dir.join("checkpoints").join(RESUME_FILE).exists();
            return Err(ConfigError::Value(if with_state {
                format!(
                    "{} already holds a run: continue it with --resume, or choose another \
                     --run-dir",
                    dir.display()
                )
            } else {
                format!(
                    "{} already holds a run, which has no saved state to resume from: choose \
                     another --run-dir, or move that one aside",
                    dir.display()
                )
            })
            .into());
        }
        // Killed while it started: there is nothing to continue, and
        // refusing both commands would leave the directory to be removed
        // by hand. Its untrained checkpoints go, so that none passes for
        // the new run's (a `best` where the new run validates nothing).
        eprintln!(
            "{}: its run stopped before it saved its first state (nothing was trained); \
             starting it afresh",
            dir.display()
        );
        for name in ["initial", "best"] {
            let old = dir.join("checkpoints").join(name);
            if old.exists() {
                std::fs::remove_dir_all(&old)
                    .with_context(|| format!("{}: cannot remove", old.display()))?;
            }
        }
    }
    // Only now that the run goes on (a refused one is left as it was).
    if _lock.is_some() {
        remove_stale_config_temporaries(&dir);
        remove_stale_temporaries(&dir.join("checkpoints"));
    }
    // Before the run is made: a busy port leaves no half-made run (a resumed
    // run's transport is in its files, so it binds later).
    let bound = match &fresh {
        Some(c) if c.uses_actor_processes() => {
            match std::net::TcpListener::bind(&listen) {
                Ok(l) => Some(l),
                Err(e) => {
                    if made_dir {
                        // Only its lock file is in it.
                        let _ = std::fs::remove_dir_all(&dir);
                    }
                    return Err(e).with_context(|| format!("cannot listen on {listen}"));
                }
            }
        }
        _ => None,
    };
    let mut run = if let Some(config) = fresh {
        let mut run = Run::fresh(config, dir)?;
        // The untrained network, for comparison with what training made of it.
        run.checkpoint_validated("initial")?;
        // A run that fails from here on (a busy port, a kill) can be resumed,
        // as the refusal of a second fresh one says.
        run.save_state()?;
        run
    } else {
        match Run::resume(dir) {
            Err(e) if e.downcast_ref::<Finished>().is_some() => {
                eprintln!("{e}");
                return Ok(());
            }
            resumed => resumed?,
        }
    };
    let mut remote = remote::Remote {
        listen,
        bound,
        spawn: run.config.actors,
        security,
    };
    let stopped = match train(&mut run, &stop, args.stop_after, &mut remote) {
        Ok(stopped) => stopped,
        Err(e) => {
            // Keep what was trained since the last periodic state, where the
            // actors failed; a learner's own failure (a write, divergence)
            // may have left it mid-way, and its last sound state stands.
            if e.downcast_ref::<ActorsFailed>().is_some() {
                match run.save_state() {
                    Err(why) => tracing::warn!("the state at the failure was not saved: {why:#}"),
                    // Said as every other stop says it (a campaign says its own).
                    Ok(()) if !args.caller_resumes => eprintln!(
                        "the state after {} episodes is saved; once the actors can run, \
                         continue with: {}",
                        run.counters.episodes,
                        resume_hint(args, &run.dir)
                    ),
                    Ok(()) => {}
                }
                return Err(e);
            }
            // A write that failed mid-run (a checkpoint, the metrics), or
            // divergence: what a resume goes back to.
            if e.downcast_ref::<StateNotSaved>().is_none()
                && let Some(n) = run.saved_episodes
            {
                return Err(e.context(format!(
                    "the run stopped after {} episodes: --resume would go on from the last \
                     state saved, after {n} episodes",
                    run.counters.episodes
                )));
            }
            return Err(e);
        }
    };
    let saved = run.save_state();
    if !stopped {
        // Also when the state could not be saved: it holds the replay, and a
        // disk too full for it may still take the trained network.
        let last = run.checkpoint_validated("final");
        let final_dir = run.dir.join("checkpoints/final");
        match (&saved, &last) {
            (Err(_), Ok(())) => eprintln!(
                "the trained network is written to {}; the run's state is not:",
                final_dir.display()
            ),
            (Err(_), Err(f)) => eprintln!(
                "{} is not written either ({f:#}); the run's state:",
                final_dir.display()
            ),
            _ => {}
        }
        saved?;
        last?;
    } else {
        saved?;
    }
    if stopped && args.caller_resumes {
        eprintln!("stopped after {} episodes", run.counters.episodes);
    } else if stopped {
        eprintln!(
            "stopped after {} episodes; continue with: {}",
            run.counters.episodes,
            resume_hint(args, &run.dir)
        );
    } else {
        eprintln!(
            "trained {} ({} updates); checkpoints in {}",
            crate::report::counted(run.counters.episodes as usize, "episode"),
            run.dqn.updates(),
            run.dir.join("checkpoints").display()
        );
    }
    Ok(())
}

/// What the loop keeps between steps: the bar, running averages, the batch.
struct Loop {
    troughs: Vec<u64>,
    bar: indicatif::ProgressBar,
    recent: VecDeque<(f64, u32)>,
    batch: Batch,
    /// When the speed window began, with the env steps and updates then: a
    /// resumed window's own counts include updates made before the stop.
    window_start: (Instant, u64, u64),
}

impl Loop {
    fn new(run: &Run) -> Loop {
        let bar = progress::bar(run.config.episodes, "train");
        bar.set_position(run.counters.episodes);
        Loop {
            troughs: run.config.epsilon.troughs(),
            bar,
            recent: VecDeque::with_capacity(100),
            batch: Batch::default(),
            window_start: (Instant::now(), run.counters.env_steps, run.dqn.updates()),
        }
    }

    /// Inserts `transitions`, then trains as many samples as the replay
    /// ratio allows, publishing and logging as configured.
    fn ingest(
        &mut self,
        run: &mut Run,
        transitions: &[shared::transition::Transition],
    ) -> anyhow::Result<()> {
        // Copied out: `run` is borrowed mutably below to log.
        let c = Knobs {
            learning_starts: run.config.learning_starts,
            samples_per_insert: run.config.samples_per_insert,
            batch_size: run.config.batch_size,
            publish_every: run.config.publish_every,
            log_every: run.config.log_every,
        };
        run.counters.env_steps += transitions.len() as u64;
        for t in transitions {
            if let Some(p) = t.actor_priority() {
                run.window.priority_sum += f64::from(p);
                run.window.prioritized += 1;
            }
            run.replay.push(*t);
        }
        run.window.inserted += transitions.len() as u64;
        if run.replay.len() < c.learning_starts {
            // The first window's speeds start with training, not before it.
            self.window_start = (Instant::now(), run.counters.env_steps, run.dqn.updates());
            return Ok(());
        }
        run.counters.credit += transitions.len() as f64 * c.samples_per_insert;
        while run.counters.credit >= c.batch_size as f64 {
            run.counters.credit -= c.batch_size as f64;
            run.replay
                .sample(c.batch_size, &run.layout, &mut run.sampler, &mut self.batch);
            let s = run.dqn.update(&self.batch);
            if !(s.loss.is_finite() && s.mean_q.is_finite()) {
                return Err(diverged(run, "the loss"));
            }
            run.replay
                .update_priorities(&self.batch.slots, run.dqn.td_errors());
            run.window.loss += f64::from(s.loss);
            run.window.mean_q += f64::from(s.mean_q);
            run.window.updates += 1;
            let updates = run.dqn.updates();
            if updates.is_multiple_of(c.publish_every.max(1)) {
                run.published = run.dqn.params();
                // A ReLU can hide a non-finite weight from the loss.
                if run.published.first_non_finite().is_some() {
                    return Err(diverged(run, "a weight"));
                }
                run.published_version = updates;
            }
            if updates.is_multiple_of(c.log_every.max(1)) {
                let secs = self.window_start.0.elapsed().as_secs_f64().max(1e-9);
                let w = run.window;
                let n = w.updates as f64;
                let mut line = json!({
                    "kind": "train",
                    "updates": updates,
                    "episode": run.counters.episodes,
                    "loss": w.loss / n,
                    "mean_q": w.mean_q / n,
                    "updates_per_s": (updates - self.window_start.2) as f64 / secs,
                    "env_steps_per_s": (run.counters.env_steps - self.window_start.1) as f64 / secs,
                });
                if run.config.prioritized.is_some() {
                    // What share of new transitions came with the actor's
                    // priority, and how large those were.
                    line["actor_prioritized"] =
                        json!(w.prioritized as f64 / w.inserted.max(1) as f64);
                    line["initial_priority_mean"] =
                        json!(w.priority_sum / w.prioritized.max(1) as f64);
                }
                run.log(&line)?;
                run.window = Window::default();
                self.window_start = (Instant::now(), run.counters.env_steps, updates);
            }
        }
        Ok(())
    }

    /// Records finished episodes (up to the run's total), then saves the
    /// state if one of them was due a periodic save: the transitions and
    /// the rollout taken in are the whole message's, so its episodes must
    /// all be counted in that state, or a resume would never report those
    /// after the one that was due.
    fn finish(&mut self, run: &mut Run, finished: &[EpisodeReport]) -> anyhow::Result<()> {
        let mut save_due = false;
        for report in finished {
            if run.counters.episodes >= run.config.episodes {
                break;
            }
            save_due |= episode_done(run, report, &self.troughs, &mut self.recent)?;
            self.bar.set_position(run.counters.episodes);
            let x = run.counters.episodes;
            if x.is_multiple_of(10) || x == run.config.episodes {
                let n = self.recent.len().max(1) as f64;
                let cov: f64 = self.recent.iter().map(|r| r.0).sum::<f64>() / n;
                let col: f64 = self.recent.iter().map(|r| f64::from(r.1)).sum::<f64>() / n;
                self.bar.set_message(format!(
                    "train (last {}: coverage {:.1} %, collisions {:.1}, ε {:.3})",
                    self.recent.len(),
                    100.0 * cov,
                    col,
                    run.config.epsilon.epsilon(x)
                ));
            }
        }
        if save_due {
            run.save_state()?;
        }
        Ok(())
    }
}

fn stop_wanted(run: &Run, stop: &AtomicBool, stop_after: Option<u64>) -> bool {
    stop.load(Ordering::SeqCst) || stop_after.is_some_and(|s| run.counters.episodes >= s)
}

/// The training loop; returns whether it stopped early.
fn train(
    run: &mut Run,
    stop: &AtomicBool,
    stop_after: Option<u64>,
    remote: &mut remote::Remote,
) -> anyhow::Result<bool> {
    let mut lp = Loop::new(run);
    let stopped = if run.config.uses_actor_processes() {
        remote::with_actor_processes(run, &mut lp, stop, stop_after, remote)?
    } else if run.config.deterministic {
        lock_step(run, &mut lp, stop, stop_after)?
    } else {
        with_actor_thread(run, &mut lp, stop, stop_after)?
    };
    if stopped {
        lp.bar.abandon();
    } else {
        lp.bar.finish_and_clear();
    }
    Ok(stopped)
}

/// One thread: step the environments, then train, in turn. Stops only
/// between episodes, where the whole state can be saved.
fn lock_step(
    run: &mut Run,
    lp: &mut Loop,
    stop: &AtomicBool,
    stop_after: Option<u64>,
) -> anyhow::Result<bool> {
    let mut transitions = Vec::with_capacity(run.config.envs);
    let mut finished = Vec::new();
    while run.counters.episodes < run.config.episodes {
        if stop_wanted(run, stop, stop_after) && run.rollout.at_episode_starts() {
            return Ok(true);
        }
        let epsilon = run.config.epsilon.epsilon(run.counters.episodes);
        transitions.clear();
        finished.clear();
        run.rollout.step(
            &run.published,
            run.published_version,
            epsilon,
            &mut transitions,
            &mut finished,
        );
        lp.ingest(run, &transitions)?;
        lp.finish(run, &finished)?;
    }
    Ok(false)
}

/// What the learner publishes to the actor thread.
struct Published {
    net: Arc<Network>,
    version: u64,
    epsilon: f64,
}

/// Environment steps per message from the actor thread.
const STEPS_PER_MESSAGE: usize = 8;

/// The environments step on their own thread, sending transitions over a
/// bounded channel (so a slower learner holds the actor back and the replay
/// ratio stays exact) and reading the latest weights and ε when they change.
fn with_actor_thread(
    run: &mut Run,
    lp: &mut Loop,
    stop: &AtomicBool,
    stop_after: Option<u64>,
) -> anyhow::Result<bool> {
    type Message = (
        Vec<shared::transition::Transition>,
        Vec<EpisodeReport>,
        (Vec<u8>, Vec<u64>),
    );
    let published = Arc::new(std::sync::Mutex::new(Published {
        net: Arc::new(run.published.clone()),
        version: run.published_version,
        epsilon: run.config.epsilon.epsilon(run.counters.episodes),
    }));
    let quit = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::sync_channel::<Message>(4);
    // The rollout moves to the actor thread and comes back when it ends.
    let placeholder = VecRollout::new(RolloutConfig {
        envs: 1,
        ..*run.rollout.config()
    });
    // Until the first message, the state is the rollout's as it leaves.
    run.rollout_away = Some(run.rollout.save());
    let mut rollout = std::mem::replace(&mut run.rollout, placeholder);
    let actor = {
        let (published, quit) = (published.clone(), quit.clone());
        std::thread::Builder::new()
            .name("actor".into())
            .spawn(move || {
                while !quit.load(Ordering::Relaxed) {
                    let (net, version, epsilon) = {
                        let p = published.lock().unwrap_or_else(|e| e.into_inner());
                        (p.net.clone(), p.version, p.epsilon)
                    };
                    let envs = rollout.config().envs;
                    let mut ts = Vec::with_capacity(envs * STEPS_PER_MESSAGE);
                    let mut done = Vec::new();
                    for _ in 0..STEPS_PER_MESSAGE {
                        rollout.step(&net, version, epsilon, &mut ts, &mut done);
                    }
                    if tx.send((ts, done, rollout.save())).is_err() {
                        break;
                    }
                }
                rollout
            })?
    };
    let mut stopped = false;
    let mut outcome = Ok(());
    while run.counters.episodes < run.config.episodes {
        if stop_wanted(run, stop, stop_after) {
            stopped = true;
            break;
        }
        let Ok((ts, done, saved)) = rx.recv() else {
            outcome = Err(ActorsFailed("the actor thread ended unexpectedly".into()).into());
            break;
        };
        run.rollout_away = Some(saved);
        if let Err(e) = lp.ingest(run, &ts).and_then(|()| lp.finish(run, &done)) {
            outcome = Err(e);
            break;
        }
        let mut p = published.lock().unwrap_or_else(|e| e.into_inner());
        if p.version != run.published_version {
            p.net = Arc::new(run.published.clone());
            p.version = run.published_version;
        }
        p.epsilon = run.config.epsilon.epsilon(run.counters.episodes);
    }
    quit.store(true, Ordering::Relaxed);
    drop(rx);
    match actor.join() {
        Ok(r) => run.rollout = r,
        Err(_) => return Err(ActorsFailed("the actor thread panicked".into()).into()),
    }
    outcome.map(|()| stopped)
}

/// The checkpoint of the `k`th trough (1-based): the paper's epochs.
pub fn epoch_name(k: u32) -> String {
    format!("e{k}")
}

/// The periodic checkpoint after `episodes` episodes.
pub fn periodic_name(episodes: u64) -> String {
    format!("ep-{episodes:07}")
}

/// Logs one finished episode and writes the checkpoints it is due;
/// returns whether it is due a periodic state, which the caller saves.
fn episode_done(
    run: &mut Run,
    report: &EpisodeReport,
    troughs: &[u64],
    recent: &mut VecDeque<(f64, u32)>,
) -> anyhow::Result<bool> {
    let x = run.counters.episodes;
    let line = json!({
        "kind": "episode",
        "episode": x,
        "coverage": report.coverage(),
        "collisions": report.collisions,
        "steps": report.steps,
        "complete": report.complete,
        "epsilon": report.epsilon,
        "weights_version": report.weights_version,
        "reward": report.reward,
    });
    run.log(&line)?;
    if recent.len() == 100 {
        recent.pop_front();
    }
    recent.push_back((report.coverage(), report.collisions));
    run.counters.episodes += 1;
    let done = run.counters.episodes;
    // In a short run two troughs may fall on one episode: each gets its epoch.
    for (k, _) in troughs.iter().enumerate().filter(|&(_, &t)| t + 1 == done) {
        run.checkpoint_validated(&epoch_name(k as u32 + 1))?;
    }
    let every = run.config.checkpoint_every;
    let periodic = every > 0 && done.is_multiple_of(every) && done < run.config.episodes;
    if periodic {
        run.checkpoint_validated(&periodic_name(done))?;
    }
    Ok(periodic)
}

/// Refuses flags that `--resume` cannot honour.
pub fn check_resume_args(args: &TrainArgs) -> anyhow::Result<()> {
    if args.resume {
        let given: Vec<String> = args
            .run_flags()
            .iter()
            .filter(|(_, set)| *set)
            .map(|(field, _)| format!("--{field}"))
            .collect();
        if !given.is_empty() {
            return Err(ConfigError::Value(format!(
                "--resume continues the run's saved config.toml exactly: drop {}",
                given.join(", ")
            ))
            .into());
        }
    }
    if args.resume && args.run_dir.is_none() {
        return Err(ConfigError::Value(
            "--resume needs the --run-dir of the run to continue".into(),
        )
        .into());
    }
    Ok(())
}

#[cfg(test)]
mod run_dir_tests {
    use super::*;

    #[test]
    fn a_locked_run_loses_what_killed_processes_left_half_written() {
        let base = tempfile::tempdir().unwrap();
        let cp = base.path().join("checkpoints");
        for d in [".e1.new45", ".e2.old", "e1"] {
            std::fs::create_dir_all(cp.join(d)).unwrap();
            std::fs::write(cp.join(d).join("weights.sweepnet"), "w").unwrap();
        }
        for f in [".resume.state.tmp123", ".x.tmp", ".hidden", "resume.state"] {
            std::fs::write(cp.join(f), "s").unwrap();
        }
        let _lock = lock_run_dir(base.path()).unwrap();
        remove_stale_temporaries(&cp);
        let mut left: Vec<String> = std::fs::read_dir(&cp)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, [".e2.old", ".hidden", ".x.tmp", "e1", "resume.state"]);
    }

    #[test]
    fn a_run_directory_is_trained_by_one_process_at_a_time() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("runs/a");
        let held = lock_run_dir(&dir).unwrap();
        // A lock is held per open file, so a second open here is refused as
        // another process's would be.
        let e = lock_run_dir(&dir).unwrap_err();
        let busy = e.downcast_ref::<RunBusy>().expect("busy");
        assert_eq!(busy.dir, dir.display().to_string());
        assert!(e.to_string().contains("run.lock is locked"), "{e}");
        drop(held);
        lock_run_dir(&dir).unwrap();
    }

    #[test]
    fn runs_without_a_run_dir_do_not_collide() {
        let base = tempfile::tempdir().unwrap();
        let b = base.path();
        assert_eq!(fresh_run_dir(b, "paper"), b.join("paper"));
        for d in ["paper", "paper-2"] {
            std::fs::create_dir_all(b.join(d)).unwrap();
            std::fs::write(b.join(d).join(CONFIG_FILE), "").unwrap();
        }
        // An empty directory (no run in it) is used as it is.
        std::fs::create_dir_all(b.join("paper-3")).unwrap();
        assert_eq!(fresh_run_dir(b, "paper"), b.join("paper-3"));
    }
}

#[cfg(test)]
mod checkpoint_and_hint_tests {
    use super::*;

    #[test]
    fn a_line_kind_is_read_however_spaced_and_not_from_a_string() {
        assert!(line_is_kind(
            br#"{"episode":1,"kind":"episode"}"#,
            "episode"
        ));
        assert!(line_is_kind(br#"{ "kind" : "train", "loss": 1 }"#, "train"));
        assert!(!line_is_kind(
            br#"{"kind":"validation","episode":3}"#,
            "episode"
        ));
        assert!(!line_is_kind(br#"{"kind":"episodes"}"#, "episode"));
        // An actor named `kind":"episode` is written escaped.
        let fake = json!({"kind": "actors", "name": "kind\":\"episode"}).to_string();
        assert!(!line_is_kind(fake.as_bytes(), "episode"), "{fake}");
    }

    #[test]
    fn the_last_episode_line_is_found_across_chunks_and_past_long_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(METRICS_FILE);
        let ep = |k: u64| format!("{}\n", json!({"kind": "episode", "episode": k}));
        // An episode line straddling the 64 KiB chunk boundary, then a
        // line longer than any episode's (accounting), then a short one.
        let pad = format!(
            "{}\n",
            json!({"kind": "validation", "x": "p".repeat((64 << 10) - 40)})
        );
        let long = format!(
            "{}\n",
            json!({"kind": "actors", "a": "x".repeat(300 << 10)})
        );
        let short = format!("{}\n", json!({"kind": "train"}));
        let text = format!("{}{pad}{}{long}{short}", ep(0), ep(1));
        std::fs::write(&path, &text).unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        let at = |f: &mut std::fs::File, end: usize| last_episode_line(f, end as u64).unwrap();
        let want = |k: u64| MetricsEnd::Episode(ep(k).trim_end().as_bytes().to_vec());
        assert_eq!(at(&mut f, text.len()), want(1));
        let first = ep(0).len();
        assert_eq!(at(&mut f, first), want(0));
        assert_eq!(at(&mut f, first + pad.len()), want(0));
        assert_eq!(at(&mut f, first + 1), MetricsEnd::MidLine);
        assert_eq!(at(&mut f, 0), MetricsEnd::NoEpisode);
        std::fs::write(&path, format!("{pad}{long}")).unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        assert_eq!(at(&mut f, pad.len() + long.len()), MetricsEnd::NoEpisode);
    }

    #[test]
    fn a_periodic_state_counts_every_episode_of_its_message() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("run");
        let config = TrainConfig {
            episodes: 10,
            checkpoint_every: 2,
            replay_capacity: 1_000,
            learning_starts: 100,
            validation_rooms: 1,
            ..TrainConfig::paper()
        };
        let config = TrainConfig {
            epsilon: shared::epsilon::Sinusoidal {
                episodes: 10,
                ..config.epsilon
            },
            ..config
        };
        config.validate().unwrap();
        let mut run = Run::fresh(config, dir.clone()).unwrap();
        let mut lp = Loop::new(&run);
        let report = EpisodeReport {
            free: 10,
            covered: 5,
            collisions: 1,
            steps: 1800,
            complete: false,
            epsilon: 1.0,
            weights_version: 0,
            reward: 4.0,
        };
        // Three episodes in one message, the second due a periodic state.
        lp.finish(&mut run, &[report; 3]).unwrap();
        assert!(dir.join("checkpoints/ep-0000002").is_dir());
        let resumed = Run::resume(dir.clone()).unwrap();
        assert_eq!(resumed.counters.episodes, 3);
        let lines = std::fs::read_to_string(dir.join(METRICS_FILE)).unwrap();
        assert_eq!(
            lines
                .lines()
                .filter(|l| l.contains(r#""kind":"episode""#))
                .count(),
            3
        );
        drop(resumed);
        // Metrics that do not end with the state's episodes at its offset:
        // the state is another run's, and the file is left as it is.
        let path = dir.join(METRICS_FILE);
        let refused = |says: &str| {
            let before = std::fs::read(&path).unwrap();
            let e = format!("{:#}", Run::resume(dir.clone()).err().unwrap());
            assert!(e.contains(says), "{e}");
            assert_eq!(std::fs::read(&path).unwrap(), before);
        };
        let shifted = format!("{{}}\n{lines}");
        std::fs::write(&path, &shifted).unwrap();
        refused("end mid-line there");
        std::fs::write(&path, lines.replace(r#""episode":2"#, r#""episode":7"#)).unwrap();
        refused("end with episode 7 there");
        std::fs::write(&path, &lines).unwrap();
        // Nor does a run go on past fewer episodes than it has trained.
        let config_path = dir.join(CONFIG_FILE);
        let saved = std::fs::read_to_string(&config_path).unwrap();
        std::fs::write(&config_path, saved.replace("episodes = 10", "episodes = 2")).unwrap();
        refused("it has trained 3 episodes, and config.toml says the run has 2");
        std::fs::write(&config_path, &saved).unwrap();
        assert!(Run::resume(dir.clone()).is_ok());
        // An older, shorter copy of the metrics beside the state is refused,
        // not padded with zero bytes up to the state's length.
        let metrics = std::fs::OpenOptions::new()
            .write(true)
            .open(dir.join(METRICS_FILE))
            .unwrap();
        metrics.set_len(10).unwrap();
        let e = Run::resume(dir.clone()).err().unwrap().to_string();
        assert!(e.contains("holds 10 bytes"), "{e}");
        assert_eq!(std::fs::metadata(dir.join(METRICS_FILE)).unwrap().len(), 10);
    }

    #[test]
    fn a_network_that_is_not_finite_is_not_written() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("e1");
        let mut mlp = shared::model::PaperMlp::init(1);
        mlp.w1[7] = f32::NAN;
        let layout = ObsLayout::paper(shared::View::Egocentric);
        let e = write_checkpoint(&dir, &mlp.into(), layout, 1, &json!({})).unwrap_err();
        assert!(
            e.to_string()
                .contains("parameter 7 of the network is not finite"),
            "{e}"
        );
        assert!(!dir.exists());
    }

    #[test]
    fn the_checkpoints_of_an_undone_part_are_found_by_their_notes() {
        let dir = tempfile::tempdir().unwrap();
        for (name, episode) in [
            ("initial", 0),
            ("e1", 500),
            ("e2", 751),
            ("e10", 900),
            ("ep-0001000", 1000),
            ("best", 900),
            (".e2.old", 751),
        ] {
            let d = dir.path().join(name);
            std::fs::create_dir(&d).unwrap();
            std::fs::write(
                d.join("checkpoint.json"),
                format!(r#"{{"episode":{episode}}}"#),
            )
            .unwrap();
        }
        std::fs::write(dir.path().join("resume.state"), "x").unwrap();
        assert_eq!(
            checkpoints_after(dir.path(), 600),
            ["e2", "e10", "ep-0001000"]
        );
        assert!(checkpoints_after(dir.path(), 1000).is_empty());
        assert!(checkpoints_after(&dir.path().join("none"), 0).is_empty());
    }

    #[test]
    fn the_flags_of_a_listening_learner_are_refused_where_nothing_listens() {
        let check = |args: TrainArgs| {
            let config = args.resolve().unwrap();
            check_listening(&args, &config).map_err(|e| e.to_string())
        };
        let listen = || Some("127.0.0.1:52112".to_string());
        let e = check(TrainArgs {
            deterministic: true,
            listen: listen(),
            ..TrainArgs::default()
        })
        .unwrap_err();
        assert!(
            e.starts_with("--listen: this run's actors are threads"),
            "{e}"
        );
        let e = check(TrainArgs {
            transport: Some(Transport::Thread),
            listen: listen(),
            security: crate::serve::security::SecurityArgs {
                token_file: Some("t".into()),
                ..Default::default()
            },
            ..TrainArgs::default()
        })
        .unwrap_err();
        assert!(e.starts_with("--listen, --token-file: "), "{e}");
        assert!(e.contains("leave them out"), "{e}");
        check(TrainArgs {
            listen: listen(),
            ..TrainArgs::default()
        })
        .unwrap();
        check(TrainArgs {
            deterministic: true,
            ..TrainArgs::default()
        })
        .unwrap();
    }

    #[test]
    fn a_stopped_learner_is_told_to_resume_as_it_was_served() {
        let dir = Path::new("runs/a");
        assert_eq!(
            resume_hint(&TrainArgs::default(), dir),
            "sweep train --resume --run-dir runs/a"
        );
        let mut learner = TrainArgs {
            learner_defaults: true,
            listen: Some("0.0.0.0:50051".into()),
            ..TrainArgs::default()
        };
        learner.security.tls_cert = Some("certs/server.pem".into());
        learner.security.token_file = Some("certs/token".into());
        assert_eq!(
            resume_hint(&learner, dir),
            "sweep learner --resume --run-dir runs/a --listen 0.0.0.0:50051 \
             --tls-cert certs/server.pem --token-file certs/token"
        );
        assert_eq!(
            resume_hint(&TrainArgs::default(), Path::new("my runs/it's")),
            r"sweep train --resume --run-dir 'my runs/it'\''s'"
        );
    }
}
