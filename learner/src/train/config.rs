//! The training configuration: presets, flags and the resolved, saved form.

use crate::config::{ConfigError, load_toml};
use crate::dqn::DqnConfig;
use clap::Args;
use serde::{Deserialize, Serialize};
use shared::View;
use shared::epsilon::Sinusoidal;
use shared::model::ModelKind;
use shared::observation::{Cells, Features, Hint, ObsLayout};
use std::path::PathBuf;

/// How transitions travel from actors to the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory, actors on this host.
    Shm,
    /// gRPC, actors anywhere.
    Grpc,
    /// One actor thread inside the learner process.
    Thread,
}

impl Transport {
    pub fn name(self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Grpc => "grpc",
            Transport::Thread => "thread",
        }
    }
}

/// Actor processes by default: one per core but the learner's, at least one.
pub fn default_actors() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get().saturating_sub(1).clamp(1, MAX_ACTORS))
}

/// `sweep train` flags, as typed; unset ones come from `--config`, then the preset.
#[derive(Debug, Clone, Default, Args)]
pub struct TrainArgs {
    /// Named defaults: `paper` (the paper's DQN) or `hybrid` (the paper's
    /// network with the planner's search hint: the best agent) [default:
    /// the `--config` file's `preset`, else paper].
    #[arg(long)]
    pub preset: Option<String>,
    /// Training episodes X (the ε schedule spans them) [paper: 10000].
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Actor processes to start [default: cores - 1, at least 1; sweep
    /// learner: 0]; 0 waits for actors started elsewhere. Given here, it
    /// also turns off a lock-step preset's or file's `deterministic`.
    #[arg(long)]
    pub actors: Option<usize>,
    /// How actors send transitions: shm (iceoryx2, this host), grpc, or thread
    /// (one actor thread inside this process) [default: shm; sweep learner:
    /// grpc].
    #[arg(long)]
    pub transport: Option<Transport>,
    /// Environments each actor steps together, each running its own episodes [default: 8].
    #[arg(long)]
    pub envs: Option<usize>,
    /// Seed of everything random in the run.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Where the run writes config.toml, metrics.jsonl and checkpoints/ [default:
    /// runs/PRESET, or runs/PRESET-2, -3, … if that holds a run].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Observation orientation: egocentric (the window turned with the
    /// robot) or allocentric (north up: the paper's input taken literally,
    /// with no heading, where a greedy network that turns once turns for
    /// the rest of the episode; BENCHMARKS.md) [paper preset: egocentric].
    #[arg(long)]
    pub view: Option<View>,
    /// The whole observation layout: a view, then options joined by `+`
    /// (split, frontier, bump, hint=nearest, hint=planner, mask, coarse=1,
    /// coarse=2), e.g. `egocentric+split+hint=planner+mask` [paper:
    /// egocentric; hybrid: egocentric+split+frontier+bump+hint=planner+mask].
    #[arg(long, conflicts_with = "view")]
    pub observation: Option<ObsLayout>,
    /// The network: mlp (the paper's) or cnn (two 3x3 convolutions over the
    /// observation's 9x9 planes) [default: mlp].
    #[arg(long)]
    pub model: Option<ModelKind>,
    /// One environment, lock-step: the same seed gives bit-identical results.
    #[arg(long)]
    pub deterministic: bool,
    /// Continue the run in --run-dir from its last saved state.
    #[arg(long)]
    pub resume: bool,
    /// Check the flags and print the resolved configuration (what
    /// config.toml would hold); nothing is written, bound or started.
    #[arg(long, conflicts_with = "resume")]
    pub dry_run: bool,
    /// Stop (as if interrupted) once this many episodes are done: at the
    /// next point where a state can be saved, so with several environments
    /// the episodes under way finish first and a few more are counted.
    #[arg(long)]
    pub stop_after: Option<u64>,
    /// Where the learner serves gRPC for its actors [default: 127.0.0.1 on a
    /// free port; sweep learner: 127.0.0.1:50051].
    #[arg(long)]
    pub listen: Option<String>,
    #[command(flatten)]
    pub security: crate::serve::security::SecurityArgs,
    /// A TOML file with any field of the resolved configuration.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `sweep learner`: no actors of its own, gRPC, never lock-step, unless
    /// the file or the flags say otherwise.
    #[arg(skip)]
    pub learner_defaults: bool,
    /// The caller (a campaign) says how to continue a stopped run: no
    /// `sweep train --resume` hint of its own.
    #[arg(skip)]
    pub caller_resumes: bool,
}

/// Validation rooms a run may ask for: every checkpoint plays them all.
const MAX_VALIDATION_ROOMS: usize = 100_000;

/// The resolved configuration, saved as `config.toml` in the run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub preset: String,
    pub seed: u64,
    pub episodes: u64,
    /// Actor processes the learner starts (0: only actors started elsewhere).
    pub actors: usize,
    pub transport: Transport,
    /// Environments each actor steps together.
    pub envs: usize,
    pub deterministic: bool,
    pub view: View,
    /// The observation's options beyond the paper's window and time.
    #[serde(default)]
    pub observation: Features,
    /// Subtracted from every step's reward (0: the paper's +1 new cell,
    /// -1 collision, 0 else).
    #[serde(default)]
    pub step_penalty: f32,
    /// Added to the reward of a step that takes the search hint's action
    /// (0: none; needs an observation with a hint).
    #[serde(default)]
    pub hint_bonus: f32,
    /// Steps summed into one transition's return (n-step Q-learning; 1: the
    /// paper's one step).
    #[serde(default = "one_step")]
    pub n_steps: usize,
    /// Hidden units of the network (the paper: 64; a larger MLP: a multiple
    /// of 32 up to 256).
    #[serde(default = "paper_hidden")]
    pub hidden_units: usize,
    /// The network: `mlp` (the paper's, any hidden size) or `cnn` (two 3x3
    /// convolutions over the observation's 9x9 planes, then the hidden layer).
    #[serde(default)]
    pub model: ModelKind,
    /// Filters of each of the CNN's convolutions (a multiple of 16, at most 64).
    #[serde(default = "default_filters")]
    pub filters: usize,
    pub max_steps: u32,
    pub replay_capacity: usize,
    /// Prioritized replay (`[prioritized] alpha, beta, initial`); absent:
    /// uniform.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prioritized: Option<crate::replay::Prioritized>,
    pub batch_size: usize,
    /// Trained samples per inserted transition (Reverb's SampleToInsertRatio).
    pub samples_per_insert: f64,
    /// Transitions in the buffer before training starts.
    pub learning_starts: usize,
    /// Publish the weights to the actors every this many updates.
    pub publish_every: u64,
    /// A periodic checkpoint every this many episodes (0: none).
    pub checkpoint_every: u64,
    /// Loss and speed are logged every this many updates.
    pub log_every: u64,
    /// Generated rooms every checkpoint is evaluated on greedily, the best
    /// kept as `checkpoints/best` (0: no validation). Their seed is the
    /// run's own, apart from training's and from `generated:N@SEED` sets.
    #[serde(default = "default_validation_rooms")]
    pub validation_rooms: usize,
    pub epsilon: Sinusoidal,
    pub dqn: DqnConfig,
}

/// The most actor processes a run starts.
pub const MAX_ACTORS: usize = 1024;

/// The largest replay buffer (17.6 GB of transitions when full).
pub const MAX_REPLAY_CAPACITY: usize = 100_000_000;

/// The largest training batch: a sample copies it out of the replay, as
/// floats, twice (s and s′).
pub const MAX_BATCH_SIZE: usize = 65_536;

/// The most samples trained per inserted transition (Reverb's ratios are
/// in the tens).
pub const MAX_SAMPLES_PER_INSERT: f64 = 1024.0;

/// The largest step penalty or hint bonus: rewards are ±1 a step, and an
/// episode's return, summed in f32, must stay finite for the longest one.
pub const MAX_SHAPING: f32 = 100.0;

impl TrainConfig {
    /// The paper's setup: 82 → 64 → 3, Adam 2e-4, the sinusoidal ε over
    /// 10000 episodes. The paper is silent on the rest; these were measured
    /// (BENCHMARKS.md): a 500 k replay, 4 trained samples per inserted
    /// transition and a target synced every 500 updates beat a 100 k replay,
    /// 8 samples and 1000 (best epoch 80 % coverage against 68 %).
    pub fn paper() -> TrainConfig {
        TrainConfig {
            preset: "paper".into(),
            seed: 0,
            episodes: 10_000,
            actors: default_actors(),
            transport: Transport::Shm,
            envs: 8,
            deterministic: false,
            view: View::Egocentric,
            observation: Features::default(),
            step_penalty: 0.0,
            hint_bonus: 0.0,
            n_steps: 1,
            hidden_units: shared::model::HIDDEN,
            model: ModelKind::PaperMlp,
            filters: shared::model::FILTERS,
            max_steps: shared::env::DEFAULT_MAX_STEPS,
            replay_capacity: 500_000,
            prioritized: None,
            batch_size: 64,
            samples_per_insert: 4.0,
            learning_starts: 2_000,
            publish_every: 10,
            checkpoint_every: 1_000,
            log_every: 1_000,
            validation_rooms: default_validation_rooms(),
            epsilon: Sinusoidal::default(),
            dqn: DqnConfig::default(),
        }
    }

    /// The best agent found (BENCHMARKS.md, "Beyond the paper"): the paper's
    /// network shown one-hot channels, the frontier, the bump and the
    /// `frontier` planner's search hint, with `forward` into known obstacles
    /// masked, a bonus of 2 for taking the hint's action and γ = 0.9 (the
    /// coverage reward over a short horizon says when leaving the hint pays;
    /// the planner carries the long one). Lock-step, so that the same seed
    /// gives the same network everywhere: it trains in well under a minute.
    /// `--actors` or `--transport` give it actor processes instead.
    pub fn hybrid() -> TrainConfig {
        let layout: ObsLayout = "egocentric+split+frontier+bump+hint=planner+mask"
            .parse()
            .expect("a valid layout");
        let paper = TrainConfig::paper();
        TrainConfig {
            preset: "hybrid".into(),
            episodes: 2_000,
            deterministic: true,
            observation: layout.features,
            hint_bonus: 2.0,
            dqn: DqnConfig {
                gamma: 0.9,
                ..paper.dqn
            },
            ..paper
        }
    }

    fn preset(name: &str) -> Result<TrainConfig, ConfigError> {
        match name {
            "paper" => Ok(TrainConfig::paper()),
            "hybrid" => Ok(TrainConfig::hybrid()),
            other => Err(ConfigError::Value(format!(
                "unknown preset {other:?}: expected paper or hybrid"
            ))),
        }
    }

    /// Whether actors compute their transitions' initial priorities.
    pub fn actor_priorities(&self) -> bool {
        self.prioritized
            .is_some_and(|p| p.initial == crate::replay::Initial::Actor)
    }

    /// Whether the run's actors are processes (it listens), rather than the
    /// lock-step loop or one actor thread.
    pub fn uses_actor_processes(&self) -> bool {
        !self.deterministic && self.transport != Transport::Thread
    }

    /// Why `sweep learner` refuses this configuration (its actors are
    /// threads of its own process).
    pub fn not_for_a_learner(&self) -> ConfigError {
        let how = if self.deterministic {
            "deterministic = true is lock-step"
        } else {
            "transport = \"thread\" runs its actors"
        };
        ConfigError::Value(format!(
            "sweep learner trains on actors started elsewhere, and {how} inside one process: \
             use sweep train for that"
        ))
    }

    /// The observation layout the run's network takes.
    pub fn layout(&self) -> ObsLayout {
        ObsLayout {
            view: self.view,
            features: self.observation,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Value(m));
        if self.episodes == 0 {
            return bad("episodes must be at least 1".into());
        }
        if self.envs == 0 {
            return bad("envs must be at least 1".into());
        }
        // What an actor takes (it refuses more), and a bound on processes.
        let max_envs = actor::process::MAX_ENVS as usize;
        if self.envs > max_envs {
            return bad(format!("envs: {}, at most {max_envs}", self.envs));
        }
        if self.actors > MAX_ACTORS {
            return bad(format!(
                "actors: {}, at most {MAX_ACTORS} processes",
                self.actors
            ));
        }
        if !(1..=shared::env::MAX_STEPS).contains(&self.max_steps) {
            return bad(format!(
                "max_steps must be 1 to {}, not {}",
                shared::env::MAX_STEPS,
                self.max_steps
            ));
        }
        if self.validation_rooms > MAX_VALIDATION_ROOMS {
            return bad(format!(
                "validation_rooms: {}, at most {MAX_VALIDATION_ROOMS}",
                self.validation_rooms
            ));
        }
        if self.transport == Transport::Thread && self.actors != 1 {
            return bad("the thread transport runs exactly one actor: --actors 1".into());
        }
        // What resolving a lock-step configuration sets; checked here too,
        // for a hand-edited config.toml that --resume reads as it is.
        if self.deterministic
            && (self.envs != 1 || self.actors != 1 || self.transport != Transport::Thread)
        {
            return bad(format!(
                "deterministic = true is one environment in lock-step: it needs envs = 1, \
                 actors = 1 and transport = \"thread\" (this has {}, {} and {:?})",
                self.envs,
                self.actors,
                self.transport.name()
            ));
        }
        if !(1..=MAX_BATCH_SIZE).contains(&self.batch_size) {
            return bad(format!(
                "batch_size must be 1 to {MAX_BATCH_SIZE}, not {}",
                self.batch_size
            ));
        }
        if self.replay_capacity < self.batch_size {
            return bad(format!(
                "replay_capacity ({}) must hold at least one batch (batch_size {})",
                self.replay_capacity, self.batch_size
            ));
        }
        if self.replay_capacity > MAX_REPLAY_CAPACITY {
            return bad(format!(
                "replay_capacity: {}, at most {MAX_REPLAY_CAPACITY} ({} bytes a transition)",
                self.replay_capacity,
                shared::transition::PACKED_SIZE
            ));
        }
        // An insert trains on its whole credit before anything else runs (a
        // stop included), so the credit of one message must stay in reach.
        if !(self.samples_per_insert > 0.0 && self.samples_per_insert <= MAX_SAMPLES_PER_INSERT) {
            return bad(format!(
                "samples_per_insert must be above 0 and at most {MAX_SAMPLES_PER_INSERT}, not {}",
                self.samples_per_insert
            ));
        }
        if self.learning_starts > self.replay_capacity {
            return bad(format!(
                "learning_starts ({}) must not exceed replay_capacity ({}): training would never start",
                self.learning_starts, self.replay_capacity
            ));
        }
        for (name, v) in [
            ("publish_every", self.publish_every),
            ("log_every", self.log_every),
            ("dqn.target_sync", self.dqn.target_sync),
        ] {
            if v == 0 {
                return bad(format!("{name} must be at least 1"));
            }
        }
        if self.epsilon.episodes != self.episodes {
            return bad(format!(
                "epsilon.episodes ({}) must equal episodes ({}): the schedule spans the run",
                self.epsilon.episodes, self.episodes
            ));
        }
        self.dqn.validate().map_err(ConfigError::Value)?;
        for (name, v) in [
            ("step_penalty", self.step_penalty),
            ("hint_bonus", self.hint_bonus),
        ] {
            // An episode's return is summed in f32: it must stay finite.
            if !(0.0..=MAX_SHAPING).contains(&v) {
                return bad(format!("{name} must be 0 to {MAX_SHAPING}, not {v}"));
            }
        }
        if !(1..=shared::transition::Transition::MAX_STEPS).contains(&self.n_steps) {
            return bad(format!("n_steps must be 1 to 16, not {}", self.n_steps));
        }
        if let Some(p) = &self.prioritized {
            p.validate().map_err(ConfigError::Value)?;
        }
        match self.model {
            ModelKind::PaperMlp if !shared::model::PaperMlp::hidden_ok(self.hidden_units) => {
                return bad(format!(
                    "hidden_units must be a multiple of 32 from 32 to 256, not {}",
                    self.hidden_units
                ));
            }
            ModelKind::Cnn
                if !shared::model::SmallCnn::sizes_ok(self.filters, self.hidden_units) =>
            {
                return bad(format!(
                    "model = \"cnn\" needs filters and hidden_units in multiples of 16, at \
                     most 64 filters and 256 hidden units, not {} and {}",
                    self.filters, self.hidden_units
                ));
            }
            _ => {}
        }
        if self.hint_bonus > 0.0 && self.observation.hint == Hint::None {
            return bad("hint_bonus needs an observation with a search hint".into());
        }
        self.layout()
            .check()
            .map_err(|e| ConfigError::Value(e.to_string()))?;
        self.epsilon
            .validate()
            .map_err(|e| ConfigError::Value(e.to_string()))
    }
}

fn one_step() -> usize {
    1
}

fn paper_hidden() -> usize {
    shared::model::HIDDEN
}

fn default_filters() -> usize {
    shared::model::FILTERS
}

/// Validation rooms of a run unless configured: enough to rank checkpoints
/// (a standard error of about 1.5 points of coverage), cheap beside training.
fn default_validation_rooms() -> usize {
    100
}

/// Which of these flags were given, by name.
pub(crate) fn given(flags: &[(&'static str, bool)]) -> Vec<&'static str> {
    flags
        .iter()
        .filter_map(|&(flag, set)| set.then_some(flag))
        .collect()
}

/// A patch over a nested table: each field given replaces the preset's,
/// the others stay the preset's (a file that sets `[dqn] gamma` alone keeps
/// the preset's learning rate and target sync, and an `[observation]` that
/// adds coarse maps keeps the preset's hint).
macro_rules! patch {
    ($(#[$doc:meta])* $name:ident for $target:ident { $($field:ident: $ty:ty),* $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Default, Deserialize)]
        #[serde(deny_unknown_fields)]
        struct $name {
            $($field: Option<$ty>,)*
        }

        impl $name {
            fn apply(self, to: &mut $target) {
                // Names every field: one added to the target and not here
                // does not compile.
                let $target { $($field: _),* } = to;
                $(if let Some(v) = self.$field {
                    to.$field = v;
                })*
            }
        }
    };
}

patch!(
    /// `[dqn]` in a `--config` file.
    DqnPatch for DqnConfig {
        gamma: f32,
        learning_rate: f64,
        adam_epsilon: f32,
        huber_delta: f32,
        target_sync: u64,
        double: bool,
        dueling: bool,
    }
);

patch!(
    /// `[epsilon]` in a `--config` file (its `episodes` follows the run's).
    EpsilonPatch for Sinusoidal {
        start: f64,
        decay: f64,
        periods: u32,
        episodes: u64,
    }
);

patch!(
    /// `[observation]` in a `--config` file.
    FeaturesPatch for Features {
        cells: Cells,
        frontier: bool,
        bump: bool,
        hint: Hint,
        mask_blocked: bool,
        coarse_maps: u8,
    }
);

/// A `--config` file: any subset of the fields, nested tables included.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainFile {
    /// What a saved `config.toml` was resolved from.
    preset: Option<String>,
    seed: Option<u64>,
    episodes: Option<u64>,
    actors: Option<usize>,
    transport: Option<Transport>,
    envs: Option<usize>,
    deterministic: Option<bool>,
    view: Option<View>,
    observation: Option<FeaturesPatch>,
    step_penalty: Option<f32>,
    hint_bonus: Option<f32>,
    n_steps: Option<usize>,
    hidden_units: Option<usize>,
    model: Option<ModelKind>,
    filters: Option<usize>,
    max_steps: Option<u32>,
    replay_capacity: Option<usize>,
    prioritized: Option<crate::replay::Prioritized>,
    batch_size: Option<usize>,
    samples_per_insert: Option<f64>,
    learning_starts: Option<usize>,
    publish_every: Option<u64>,
    checkpoint_every: Option<u64>,
    log_every: Option<u64>,
    validation_rooms: Option<usize>,
    epsilon: Option<EpsilonPatch>,
    dqn: Option<DqnPatch>,
}

/// What a `--config` file says of lock-step, by the flags' rule: asking for
/// actors (more than one, or a transport other than the thread) means
/// actors, even where the preset is lock-step. Beside `deterministic = true`
/// in the same file that is a contradiction, refused, as are environments
/// for a run that stays lock-step; resolving would otherwise set them back
/// to one without a word. A file's `actors = 1` alone keeps a lock-step
/// preset lock-step: a saved lock-step configuration says just that.
///
/// `(flag_lock_step, flag_actors)`: whether `--deterministic`, and whether
/// `--actors` or a `--transport` other than the thread, were given; a flag
/// decides over the file.
fn lock_step_from_file(
    c: &mut TrainConfig,
    path: &std::path::Path,
    f: &TrainFile,
    (flag_lock_step, flag_actors): (bool, bool),
) -> Result<(), ConfigError> {
    // What the file asks for beyond one actor thread.
    let actors = f.actors.filter(|&a| a != 1);
    let transport = f.transport.filter(|&t| t != Transport::Thread);
    let wants_actors = actors.is_some() || transport.is_some();
    let envs = f.envs.filter(|&e| e != 1);
    // `--deterministic` overrides the file's actors, as a saved
    // configuration's.
    let lock_step = !flag_lock_step
        && !flag_actors
        && f.deterministic.unwrap_or(c.deterministic && !wants_actors);
    if f.deterministic == Some(false) || wants_actors && f.deterministic.is_none() {
        c.deterministic = false;
    }
    if lock_step && (wants_actors || envs.is_some()) {
        let mut said = Vec::new();
        if let Some(a) = actors {
            said.push(format!("actors = {a}"));
        }
        if let Some(t) = transport {
            said.push(format!("transport = {:?}", t.name()));
        }
        if let Some(e) = envs {
            said.push(format!("envs = {e}"));
        }
        return Err(ConfigError::Value(format!(
            "{}: {} on a lock-step run (one environment, in the learner): to train \
             with actors give --actors N (or deterministic = false in the file), or drop {}",
            path.display(),
            said.join(" and "),
            if said.len() == 1 { "it" } else { "them" }
        )));
    }
    Ok(())
}

impl TrainArgs {
    /// The preset the run starts from: the flag's, else the file's, else
    /// paper's.
    fn preset_name(&self, file: Option<&TrainFile>) -> Result<String, ConfigError> {
        match (&self.preset, file.and_then(|f| f.preset.clone())) {
            (Some(flag), Some(file)) if *flag != file => Err(ConfigError::Value(format!(
                "--preset {flag} but {} was resolved from preset {file:?}: drop one of them",
                self.config
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string())
            ))),
            (Some(flag), _) => Ok(flag.clone()),
            (None, file) => Ok(file.unwrap_or_else(|| "paper".into())),
        }
    }

    /// Preset (with `sweep learner`'s defaults over it), then file, then
    /// flags. A flag that conflicts with another is refused, not dropped.
    /// Whether `--actors`, or a `--transport` other than the thread, was
    /// given: actors, even where a preset or file is lock-step.
    fn asks_for_actors(&self) -> bool {
        self.actors.is_some() || self.transport.is_some_and(|t| t != Transport::Thread)
    }

    /// The flags that set the run's configuration, by the field each sets
    /// (`--config` sets them all), and whether each was given.
    pub(crate) fn run_flags(&self) -> [(&'static str, bool); 11] {
        [
            ("preset", self.preset.is_some()),
            ("config", self.config.is_some()),
            ("episodes", self.episodes.is_some()),
            ("seed", self.seed.is_some()),
            ("actors", self.actors.is_some()),
            ("transport", self.transport.is_some()),
            ("envs", self.envs.is_some()),
            ("view", self.view.is_some()),
            ("observation", self.observation.is_some()),
            ("model", self.model.is_some()),
            ("deterministic", self.deterministic),
        ]
    }

    pub fn resolve(&self) -> Result<TrainConfig, ConfigError> {
        let file = match &self.config {
            Some(path) => Some((path, load_toml::<TrainFile>(path)?)),
            None => None,
        };
        let mut c = TrainConfig::preset(&self.preset_name(file.as_ref().map(|(_, f)| f))?)?;
        if self.learner_defaults {
            c.actors = 0;
            c.transport = Transport::Grpc;
            c.deterministic = false;
        }
        let mut schedule_x = None;
        if let Some((path, f)) = file {
            let flags = (self.deterministic, self.asks_for_actors());
            lock_step_from_file(&mut c, path, &f, flags)?;
            macro_rules! take {
                ($($field:ident),*) => { $( if let Some(v) = f.$field { c.$field = v; } )* };
            }
            take!(
                seed,
                episodes,
                actors,
                transport,
                envs,
                deterministic,
                view,
                step_penalty,
                hint_bonus,
                n_steps,
                hidden_units,
                model,
                filters,
                max_steps,
                replay_capacity,
                batch_size,
                samples_per_insert,
                learning_starts,
                publish_every,
                checkpoint_every,
                log_every,
                validation_rooms
            );
            if let Some(p) = f.observation {
                p.apply(&mut c.observation);
            }
            if let Some(p) = f.epsilon {
                if let Some(x) = p.episodes {
                    schedule_x = Some((x, f.episodes, path.display().to_string()));
                }
                p.apply(&mut c.epsilon);
            }
            if let Some(p) = f.dqn {
                p.apply(&mut c.dqn);
            }
            if let Some(p) = f.prioritized {
                c.prioritized = Some(p);
            }
        }
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = self.episodes {
            c.episodes = v;
        }
        // X of the schedule is the run's episode count, by definition: the
        // file's own where it gives one (a saved config.toml gives both, and
        // --episodes then changes both), else the run's.
        if let Some((x, file_episodes, path)) = schedule_x {
            let episodes = file_episodes.unwrap_or(c.episodes);
            if x != episodes {
                return Err(ConfigError::Value(format!(
                    "{path}: epsilon.episodes = {x} but the run has {episodes} episodes: the \
                     schedule spans the run, so set episodes alone"
                )));
            }
        }
        if let Some(v) = self.actors {
            c.actors = v;
        }
        if let Some(v) = self.transport {
            c.transport = v;
        }
        if let Some(v) = self.envs {
            c.envs = v;
        }
        if let Some(v) = self.view {
            c.view = v;
        }
        if let Some(l) = self.observation {
            c.view = l.view;
            c.observation = l.features;
        }
        if let Some(m) = self.model {
            c.model = m;
        }
        if self.deterministic {
            let given = given(&[
                ("--actors", self.actors.is_some()),
                ("--transport", self.transport.is_some()),
                ("--envs", self.envs.is_some()),
            ]);
            if !given.is_empty() {
                return Err(ConfigError::Value(format!(
                    "--deterministic is one environment in lock-step: drop {}",
                    given.join(" and ")
                )));
            }
            c.deterministic = true;
        } else if self.asks_for_actors() {
            // Asking for actors means actors, even where a preset is lock-step.
            c.deterministic = false;
        }
        if c.deterministic {
            if self.envs.is_some() {
                return Err(ConfigError::Value(
                    "--envs sets each actor's environments, and this configuration is \
                     lock-step (one environment): add --actors N or --transport, or drop --envs"
                        .into(),
                ));
            }
            // Lock-step needs the environment inside the learner's loop.
            c.envs = 1;
            c.actors = 1;
            c.transport = Transport::Thread;
        } else if c.transport == Transport::Thread && self.actors.is_none() {
            c.actors = 1;
        }
        if self.learner_defaults && !c.uses_actor_processes() {
            return Err(c.not_for_a_learner());
        }
        // The schedule spans the run: X is the episode count.
        c.epsilon.episodes = c.episodes;
        // Named with the line of the file that set it, where one did (a
        // flag wins over the file: its value is not the file's).
        let flagged = self.run_flags();
        c.validate().map_err(|e| match (&self.config, e) {
            (Some(_), ConfigError::Value(why))
                if flagged
                    .iter()
                    .any(|(f, given)| *given && why.split([' ', ':', '.']).next() == Some(f)) =>
            {
                ConfigError::Value(why)
            }
            (Some(path), ConfigError::Value(why)) => locate_in_file(path, why),
            (_, e) => e,
        })?;
        Ok(c)
    }
}

/// A refused value, at the line of `path` that sets it. Messages start with
/// the field (`dqn.learning_rate must be …`); where the file does not set
/// it, the file and the flags are named as before.
fn locate_in_file(path: &std::path::Path, why: String) -> ConfigError {
    let field: String = why
        .chars()
        .take_while(|c| c.is_ascii_lowercase() || *c == '_' || *c == '.')
        .collect();
    let text = shared::bounded_read::read(path, crate::config::MAX_TOML_BYTES)
        .ok()
        .and_then(|b| String::from_utf8(b).ok())
        .unwrap_or_default();
    match (is_field(&field), key_position(&text, &field)) {
        (true, Some((line, col))) => ConfigError::Parse {
            path: path.display().to_string(),
            line,
            col,
            message: why,
        },
        // A check of two fields, or a key written in a way not found here
        // (quoted, inline): the file as before.
        _ => ConfigError::Value(format!("{} (or a flag): {why}", path.display())),
    }
}

/// Whether `dotted` names a field of the saved configuration.
fn is_field(dotted: &str) -> bool {
    let Ok(toml::Value::Table(mut at)) = toml::Value::try_from(TrainConfig::paper()) else {
        return false;
    };
    let mut parts = dotted.split('.').peekable();
    while let Some(p) = parts.next() {
        match at.remove(p) {
            Some(toml::Value::Table(t)) if parts.peek().is_some() => at = t,
            Some(toml::Value::Table(_)) => return false,
            Some(_) => return parts.peek().is_none(),
            None => return false,
        }
    }
    false
}

/// The 1-based line and column of the key `dotted` (`dqn.learning_rate`)
/// in TOML text: under its table's header, or dotted at the top.
fn key_position(text: &str, dotted: &str) -> Option<(usize, usize)> {
    let (table, key) = dotted.rsplit_once('.').unwrap_or(("", dotted));
    let mut current = "";
    for (i, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if let Some(header) = t.strip_prefix('[') {
            current = header.split(']').next().unwrap_or("").trim();
            continue;
        }
        let Some((k, _)) = t.split_once('=') else {
            continue;
        };
        let k = k.trim();
        if (current == table && k == key) || (current.is_empty() && k == dotted) {
            return Some((i + 1, line.len() - t.len() + 1));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The run configuration shipped in the Kubernetes ConfigMap loads.
    #[test]
    fn the_kubernetes_run_configuration_resolves() {
        let manifest = include_str!("../../../deploy/k8s/configmap.yaml");
        let (_, block) = manifest
            .split_once("train.toml: |\n")
            .expect("the ConfigMap holds train.toml");
        let toml: String = block
            .lines()
            .take_while(|l| l.starts_with("    ") || l.is_empty())
            .map(|l| format!("{}\n", l.trim_start()))
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("train.toml");
        std::fs::write(&path, &toml).unwrap();
        let c = TrainArgs {
            preset: Some("paper".into()),
            config: Some(path),
            ..TrainArgs::default()
        }
        .resolve()
        .unwrap_or_else(|e| panic!("{e}:\n{toml}"));
        assert_eq!((c.actors, c.transport), (0, Transport::Grpc), "{toml}");
        assert!(
            c.checkpoint_every > 0,
            "a killed pod must have a state to resume"
        );
    }

    /// `preset` resolved with `deploy/train/FILE` (none: the preset alone).
    fn shipped(preset: &str, file: Option<&str>) -> TrainConfig {
        TrainArgs {
            preset: Some(preset.into()),
            config: file.map(|f| {
                std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../deploy/train")
                    .join(f)
            }),
            ..TrainArgs::default()
        }
        .resolve()
        .unwrap()
    }

    /// The shipped learn-alone configuration loads onto the hybrid preset
    /// and keeps what it says: no hint, coarse maps, the preset's γ.
    #[test]
    fn the_shipped_learned_configuration_resolves() {
        let c = shipped("hybrid", Some("learned.toml"));
        let f = c.observation;
        assert_eq!((f.hint, f.coarse_maps, c.hint_bonus), (Hint::None, 2, 0.0));
        assert!(c.deterministic && c.dqn.gamma == 0.9);
        assert_eq!(
            c.layout().name(),
            "egocentric+split+frontier+bump+mask+coarse=2"
        );
    }

    /// The shipped 3-step paper configuration changes the paper preset in
    /// that one field.
    #[test]
    fn the_shipped_three_step_paper_configuration_resolves() {
        let c = shipped("paper", Some("paper-nstep3.toml"));
        let paper = shipped("paper", None);
        assert_eq!(c.n_steps, 3);
        assert_eq!(TrainConfig { n_steps: 1, ..c }, paper);
    }

    /// What `--resume` reads is checked as a start would be: a lock-step
    /// configuration edited to eight environments, or a replay too large to
    /// hold, is refused rather than run.
    #[test]
    fn validation_refuses_what_resolving_would_not_give() {
        let lock_step = shipped("hybrid", None);
        assert!(lock_step.validate().is_ok());
        let e = TrainConfig {
            envs: 8,
            ..lock_step.clone()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("envs = 1") && e.contains("this has 8"), "{e}");
        let e = TrainConfig {
            replay_capacity: 1_000_000_000_000,
            ..shipped("paper", None)
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("replay_capacity") && e.contains("at most"),
            "{e}"
        );
        for (envs, actors, what) in [(100_000, 2, "envs"), (8, 5000, "actors")] {
            let e = TrainConfig {
                envs,
                actors,
                ..shipped("paper", None)
            }
            .validate()
            .unwrap_err()
            .to_string();
            assert!(e.starts_with(what) && e.contains("at most"), "{e}");
        }
    }

    #[test]
    fn the_hybrid_preset_is_lock_step_unless_actors_are_asked_for() {
        let hybrid = |actors, transport| {
            TrainArgs {
                preset: Some("hybrid".into()),
                actors,
                transport,
                ..TrainArgs::default()
            }
            .resolve()
            .unwrap()
        };
        let c = hybrid(None, None);
        assert!(c.deterministic && c.hint_bonus > 0.0);
        assert_eq!((c.actors, c.envs, c.transport), (1, 1, Transport::Thread));
        assert_eq!(
            c.layout().name(),
            "egocentric+split+frontier+bump+hint=planner+mask"
        );
        let c = hybrid(Some(3), None);
        assert!(!c.deterministic);
        assert_eq!((c.actors, c.envs, c.transport), (3, 8, Transport::Shm));
        assert!(!hybrid(None, Some(Transport::Grpc)).deterministic);
        // A bonus for a hint the observation does not carry is refused.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.toml");
        std::fs::write(&path, "hint_bonus = 1.0\n").unwrap();
        let e = TrainArgs {
            preset: Some("paper".into()),
            config: Some(path),
            ..TrainArgs::default()
        }
        .resolve()
        .unwrap_err();
        assert!(e.to_string().contains("hint_bonus needs"), "{e}");
    }

    #[test]
    fn a_nested_table_patches_the_preset_field_by_field() {
        let resolve = |preset: &str, text: &str| {
            let args = TrainArgs {
                preset: Some(preset.into()),
                ..TrainArgs::default()
            };
            with_file(text, args)
        };
        let c = resolve(
            "hybrid",
            "[dqn]\ngamma = 0.95\n[observation]\ncoarse_maps = 1\n",
        )
        .unwrap();
        let hybrid = TrainConfig::hybrid();
        assert_eq!(c.dqn.gamma, 0.95);
        assert_eq!(
            DqnConfig {
                gamma: hybrid.dqn.gamma,
                ..c.dqn
            },
            hybrid.dqn
        );
        assert_eq!(c.observation.coarse_maps, 1);
        assert_eq!(
            Features {
                coarse_maps: 0,
                ..c.observation
            },
            hybrid.observation
        );
        let c = resolve("paper", "[epsilon]\nperiods = 3\n").unwrap();
        assert_eq!(c.epsilon.periods, 3);
        assert_eq!(c.epsilon.decay, Sinusoidal::default().decay);
        // A misspelt nested field is refused where it is written.
        let e = resolve("paper", "episodes = 10\n[dqn]\ngama = 0.9\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.toml:3:1") && e.contains("gama"), "{e}");
    }

    #[test]
    fn a_file_asking_for_actors_on_a_lock_step_preset_gets_them_or_is_refused() {
        let hybrid = || TrainArgs {
            preset: Some("hybrid".into()),
            ..TrainArgs::default()
        };
        // Asking for actors means actors, in a file as on the command line.
        let c = with_file("actors = 3\ntransport = \"shm\"\n", hybrid()).unwrap();
        assert!(!c.deterministic);
        assert_eq!((c.actors, c.transport), (3, Transport::Shm));
        // With deterministic = true beside them: refused, where they used to
        // be set back to one actor without a word.
        let e = with_file("deterministic = true\nactors = 3\n", hybrid())
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.toml") && e.contains("actors = 3"), "{e}");
        // The flag decides over the file: lock-step, as over a saved
        // configuration of actor processes.
        let c = with_file(
            "actors = 3\ntransport = \"shm\"\nenvs = 8\n",
            TrainArgs {
                deterministic: true,
                ..hybrid()
            },
        )
        .unwrap();
        assert!(c.deterministic);
        assert_eq!((c.actors, c.envs, c.transport), (1, 1, Transport::Thread));
        // Environments alone keep the preset lock-step: refused, unless the
        // command line asks for actors.
        let e = with_file("envs = 8\n", hybrid()).unwrap_err().to_string();
        assert!(e.contains("envs = 8"), "{e}");
        let c = with_file(
            "envs = 8\n",
            TrainArgs {
                actors: Some(2),
                ..hybrid()
            },
        )
        .unwrap();
        assert_eq!((c.envs, c.actors, c.deterministic), (8, 2, false));
    }

    #[test]
    fn the_schedule_length_is_checked_against_the_episodes_flag() {
        let args = |episodes| TrainArgs {
            episodes,
            ..TrainArgs::default()
        };
        let c = with_file("[epsilon]\nepisodes = 300\n", args(Some(300))).unwrap();
        assert_eq!((c.episodes, c.epsilon.episodes), (300, 300));
        // A saved configuration gives both; --episodes changes both.
        let saved = "episodes = 300\n[epsilon]\nepisodes = 300\n";
        let c = with_file(saved, args(Some(500))).unwrap();
        assert_eq!((c.episodes, c.epsilon.episodes), (500, 500));
        let e = with_file("episodes = 300\n[epsilon]\nepisodes = 200\n", args(None))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("epsilon.episodes = 200") && e.contains("has 300"),
            "{e}"
        );
        let e = with_file("[epsilon]\nepisodes = 300\n", args(None))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("epsilon.episodes = 300") && e.contains("10000"),
            "{e}"
        );
    }

    /// Resolves `text` as a `--config` file under `args`.
    fn with_file(text: &str, args: TrainArgs) -> Result<TrainConfig, ConfigError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.toml");
        std::fs::write(&path, text).unwrap();
        TrainArgs {
            config: Some(path),
            ..args
        }
        .resolve()
    }

    #[test]
    fn a_saved_configuration_resolves_to_itself() {
        for preset in ["paper", "hybrid"] {
            let saved = TrainArgs {
                preset: Some(preset.into()),
                episodes: Some(300),
                ..TrainArgs::default()
            }
            .resolve()
            .unwrap();
            let text = toml::to_string(&saved).unwrap();
            // Without --preset the file's own preset is the base.
            assert_eq!(with_file(&text, TrainArgs::default()).unwrap(), saved);
        }
        let hybrid = toml::to_string(&TrainConfig::hybrid()).unwrap();
        let e = with_file(
            &hybrid,
            TrainArgs {
                preset: Some("paper".into()),
                ..TrainArgs::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("--preset paper") && e.contains("\"hybrid\""),
            "{e}"
        );
    }

    #[test]
    fn conflicting_flags_are_refused_not_dropped() {
        let refused = |args: TrainArgs, says: &str| {
            let e = args.resolve().unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        };
        refused(
            TrainArgs {
                deterministic: true,
                envs: Some(4),
                actors: Some(2),
                ..TrainArgs::default()
            },
            "drop --actors and --envs",
        );
        refused(
            TrainArgs {
                preset: Some("hybrid".into()),
                envs: Some(4),
                ..TrainArgs::default()
            },
            "add --actors N",
        );
        refused(
            TrainArgs {
                transport: Some(Transport::Thread),
                actors: Some(3),
                ..TrainArgs::default()
            },
            "exactly one actor",
        );
        let c = TrainArgs {
            preset: Some("hybrid".into()),
            envs: Some(4),
            actors: Some(1),
            ..TrainArgs::default()
        }
        .resolve()
        .unwrap();
        assert_eq!((c.envs, c.actors, c.deterministic), (4, 1, false));
    }

    #[test]
    fn the_learner_defaults_lie_under_the_file() {
        let learner = |preset: &str| TrainArgs {
            preset: Some(preset.into()),
            learner_defaults: true,
            ..TrainArgs::default()
        };
        let c = learner("hybrid").resolve().unwrap();
        assert_eq!(
            (c.actors, c.transport, c.deterministic),
            (0, Transport::Grpc, false)
        );
        let c = with_file("actors = 2\ntransport = \"shm\"\n", learner("paper")).unwrap();
        assert_eq!((c.actors, c.transport), (2, Transport::Shm));
        let e = with_file("deterministic = true\n", learner("paper"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("deterministic = true is lock-step"), "{e}");
        let e = with_file("transport = \"thread\"\n", learner("paper"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("transport = \"thread\" runs its actors inside one process"),
            "{e}"
        );
    }

    #[test]
    fn values_that_would_train_nothing_are_refused() {
        for (text, says) in [
            ("learning_starts = 600000\n", "learning_starts (600000)"),
            ("[dqn]\ngamma = 1.5\n", "dqn.gamma"),
            ("[dqn]\nhuber_delta = 0.0\n", "dqn.huber_delta"),
            ("[dqn]\nlearning_rate = -1e-3\n", "dqn.learning_rate"),
            ("[dqn]\ntarget_sync = 0\n", "dqn.target_sync"),
            ("publish_every = 0\n", "publish_every"),
            ("max_steps = 0\n", "max_steps must be 1 to 1000000, not 0"),
            ("max_steps = 1000001\n", "max_steps must be 1 to 1000000"),
            ("batch_size = 65537\n", "batch_size must be 1 to 65536"),
            (
                "batch_size = 512\nreplay_capacity = 500\n",
                "replay_capacity (500) must hold at least one batch (batch_size 512)",
            ),
            ("samples_per_insert = 2e18\n", "samples_per_insert must be"),
            ("step_penalty = 1e37\n", "step_penalty must be 0 to 100"),
            ("validation_rooms = 100001\n", "validation_rooms: 100001"),
            (
                "episodes = 50\n[epsilon]\nepisodes = 60\n",
                "set episodes alone",
            ),
        ] {
            let e = with_file(text, TrainArgs::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(says), "{text}: {e}");
        }
        // A value refused once resolved names the line that set it.
        let e = with_file("seed = 1\nbatch_size = 65537\n", TrainArgs::default()).unwrap_err();
        assert!(e.to_string().contains("t.toml:2:1: batch_size"), "{e}");
        let e = with_file("[dqn]\n  learning_rate = -1e-3\n", TrainArgs::default()).unwrap_err();
        assert!(
            e.to_string().contains("t.toml:2:3: dqn.learning_rate"),
            "{e}"
        );
        // A value from a flag does not blame the file.
        let flag = TrainArgs {
            envs: Some(0),
            ..TrainArgs::default()
        };
        let e = with_file("seed = 1\n", flag).unwrap_err().to_string();
        assert!(e.starts_with("envs must be at least 1"), "{e}");
        // Not even where the file sets it too: the flag's value is refused.
        let flag = TrainArgs {
            episodes: Some(0),
            ..TrainArgs::default()
        };
        let e = with_file("episodes = 5\n", flag).unwrap_err().to_string();
        assert!(e.starts_with("episodes must be at least 1"), "{e}");
        assert!(is_field("dqn.learning_rate") && is_field("episodes"));
        assert!(!is_field("the") && !is_field("dqn") && !is_field("dqn.nothing"));
        // The schedule's X may be written when it agrees.
        let c = with_file(
            "episodes = 50\n[epsilon]\nepisodes = 50\n",
            TrainArgs::default(),
        );
        assert_eq!(c.unwrap().epsilon.episodes, 50);
    }

    #[test]
    fn resume_refuses_every_flag_that_would_change_the_run() {
        let resume = |args: TrainArgs| {
            crate::train::check_resume_args(&TrainArgs {
                resume: true,
                run_dir: Some("r".into()),
                ..args
            })
        };
        let e = resume(TrainArgs {
            actors: Some(2),
            model: Some(ModelKind::Cnn),
            ..TrainArgs::default()
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("drop --actors, --model"), "{e}");
        // `sweep learner --resume`: its defaults are no flags.
        assert!(
            resume(TrainArgs {
                learner_defaults: true,
                listen: Some("127.0.0.1:1".into()),
                ..TrainArgs::default()
            })
            .is_ok()
        );
    }

    #[test]
    fn flags_over_file_over_preset() {
        let args = TrainArgs {
            preset: Some("paper".into()),
            episodes: Some(70),
            deterministic: true,
            ..TrainArgs::default()
        };
        let c = with_file(
            "episodes = 50\nbatch_size = 32\n[dqn]\ndouble = true\n",
            args,
        )
        .unwrap();
        assert_eq!(c.episodes, 70);
        assert_eq!(c.epsilon.episodes, 70);
        assert_eq!(c.batch_size, 32);
        assert!(c.dqn.double);
        assert_eq!((c.actors, c.envs, c.transport), (1, 1, Transport::Thread));
        let text = toml::to_string(&c).unwrap();
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, c);
        assert!(
            TrainArgs {
                preset: Some("best".into()),
                ..TrainArgs::default()
            }
            .resolve()
            .is_err()
        );
    }
}
