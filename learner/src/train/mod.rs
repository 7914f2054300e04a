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
mod local;
mod metrics_tail;
mod remote;
mod run_dir;
mod state;
mod validate;

pub use config::{TrainArgs, TrainConfig, Transport, default_actors};
pub use metrics_tail::{MAX_EPISODE_LINE, line_is_kind};
pub use run_dir::{
    CONFIG_FILE, Finished, LOCK_FILE, METRICS_FILE, RESUME_FILE, RunBusy, lock_run_dir,
};
pub use state::{Best, Counters, RunState, StateError, StateRef, Window};

use local::{Loop, stop_wanted, train};
use metrics_tail::{MetricsEnd, last_episode_line};
use run_dir::{
    best_from_dir, checkpoints_after, fresh_run_dir, never_saved, remove_stale_config_temporaries,
    remove_stale_temporaries, restore_best,
};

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

/// What a failed save of the run's state costs (the context of its error).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct StateNotSaved(String);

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
            actor::say!(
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
            actor::say!("writing the run to {}", d.display());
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
        actor::say!(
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
                actor::say!("{e}");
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
                    Ok(()) if !args.caller_resumes => actor::say!(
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
            (Err(_), Ok(())) => actor::say!(
                "the trained network is written to {}; the run's state is not:",
                final_dir.display()
            ),
            (Err(_), Err(f)) => actor::say!(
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
        actor::say!("stopped after {} episodes", run.counters.episodes);
    } else if stopped {
        actor::say!(
            "stopped after {} episodes; continue with: {}",
            run.counters.episodes,
            resume_hint(args, &run.dir)
        );
    } else {
        actor::say!(
            "trained {} ({} updates); checkpoints in {}",
            crate::report::counted(run.counters.episodes as usize, "episode"),
            run.dqn.updates(),
            run.dir.join("checkpoints").display()
        );
    }
    Ok(())
}

/// The checkpoint of the `k`th trough (1-based): the paper's epochs.
pub fn epoch_name(k: u32) -> String {
    format!("e{k}")
}

/// The periodic checkpoint after `episodes` episodes.
pub fn periodic_name(episodes: u64) -> String {
    format!("ep-{episodes:07}")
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
mod checkpoint_and_hint_tests {
    use super::*;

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
