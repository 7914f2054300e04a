//! `sweep eval`: an agent on a set of rooms, summarised as the paper's table.

use crate::agent_spec::AgentSpec;
use crate::config::{ConfigError, load_toml};
use crate::progress;
use crate::report::{EpisodeRow, Format, write_summary};
use actor::{EpisodeJob, run_pool};
use anyhow::Context;
use clap::Args;
use serde::{Deserialize, Serialize};
use shared::env::DEFAULT_MAX_STEPS;
use shared::episode::EpisodeStats;
use shared::room_set::RoomSpec;
use shared::stats::Summary;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// The most episodes `--episodes-per-room` may ask for: every job of a set
/// is listed before it runs.
pub const MAX_EPISODES_PER_ROOM: u32 = 1_000_000;
/// Most episodes of one evaluation (rooms × episodes per room): each has a
/// job and a result held in memory.
pub const MAX_EPISODES: u64 = 10_000_000;

/// Refuses an episode grid larger than [`MAX_EPISODES`].
pub fn check_grid(rooms: &str, count: usize, episodes_per_room: u32) -> Result<(), ConfigError> {
    let total = count as u64 * u64::from(episodes_per_room);
    if total > MAX_EPISODES {
        return Err(ConfigError::Value(format!(
            "{rooms}: {count} rooms x {episodes_per_room} episodes per room is {total} episodes, \
             at most {MAX_EPISODES}"
        )));
    }
    Ok(())
}

/// Command-line arguments of `sweep eval`, as typed. Every field is optional
/// here so that a value from `--config` can stand where a flag is absent.
#[derive(Debug, Clone, Default, Args)]
pub struct EvalArgs {
    /// The agent: random, roomba, roomba-wall, frontier, or dqn:PATH (a checkpoint).
    #[arg(long)]
    pub agent: Option<String>,
    /// For dqn agents: act randomly with this probability [default: 0, greedy].
    #[arg(long)]
    pub epsilon: Option<f64>,
    /// Rooms: generated:N@SEED, ood:N@SEED (out-of-distribution), a .room
    /// file, or a directory of them.
    #[arg(long)]
    pub rooms: Option<String>,
    /// Step limit of an episode [default: 1800, one hour].
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Episodes in each room (they differ by their agent seeds) [default: 1].
    #[arg(long)]
    pub episodes_per_room: Option<u32>,
    /// Seed of the agents' randomness [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Output: table, csv or json [default: table].
    #[arg(long)]
    pub format: Option<Format>,
    /// Worker threads [default: all cores]. Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// A TOML file with any of the fields above (flags take precedence).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The resolved configuration of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub agent: String,
    pub rooms: String,
    pub max_steps: u32,
    pub episodes_per_room: u32,
    pub seed: u64,
    /// Exploration of dqn agents (0: greedy).
    pub epsilon: f64,
    pub format: Format,
    /// Absent: one per core.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub threads: Option<usize>,
}

/// The file form: every field optional.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct EvalFile {
    agent: Option<String>,
    rooms: Option<String>,
    max_steps: Option<u32>,
    episodes_per_room: Option<u32>,
    seed: Option<u64>,
    epsilon: Option<f64>,
    format: Option<Format>,
    threads: Option<usize>,
}

impl EvalArgs {
    /// Merges flags over the `--config` file over the defaults.
    pub fn resolve(&self) -> Result<EvalConfig, ConfigError> {
        let file: EvalFile = match &self.config {
            Some(path) => load_toml(path)?,
            None => EvalFile::default(),
        };
        let agent = self.agent.clone().or(file.agent).ok_or_else(|| {
            ConfigError::Value("no agent: give --agent NAME (or `agent` in --config)".into())
        })?;
        let rooms = self.rooms.clone().or(file.rooms).ok_or_else(|| {
            ConfigError::Value("no rooms: give --rooms SPEC (or `rooms` in --config)".into())
        })?;
        let config = EvalConfig {
            agent,
            rooms,
            max_steps: self
                .max_steps
                .or(file.max_steps)
                .unwrap_or(DEFAULT_MAX_STEPS),
            episodes_per_room: self
                .episodes_per_room
                .or(file.episodes_per_room)
                .unwrap_or(1),
            seed: self.seed.or(file.seed).unwrap_or(0),
            epsilon: self.epsilon.or(file.epsilon).unwrap_or(0.0),
            format: self.format.or(file.format).unwrap_or_default(),
            threads: self.threads.or(file.threads),
        };
        // Named as the user wrote it: the flag, or the file's field.
        let origin = |flag_given: bool, flag: &str, field: &str| match &self.config {
            Some(path) if !flag_given => format!("{}: {field}", path.display()),
            _ => flag.to_string(),
        };
        if !(1..=shared::env::MAX_STEPS).contains(&config.max_steps) {
            let what = origin(self.max_steps.is_some(), "--max-steps", "max_steps");
            return Err(ConfigError::Value(format!(
                "{what} must be 1 to {}, not {}",
                shared::env::MAX_STEPS,
                config.max_steps
            )));
        }
        if !(1..=MAX_EPISODES_PER_ROOM).contains(&config.episodes_per_room) {
            let what = origin(
                self.episodes_per_room.is_some(),
                "--episodes-per-room",
                "episodes_per_room",
            );
            return Err(ConfigError::Value(format!(
                "{what} must be in 1..={MAX_EPISODES_PER_ROOM}"
            )));
        }
        if !(0.0..=1.0).contains(&config.epsilon) {
            let what = origin(self.epsilon.is_some(), "--epsilon", "epsilon");
            return Err(ConfigError::Value(format!(
                "{what} {} is outside 0..=1",
                config.epsilon
            )));
        }
        if config.threads == Some(0) {
            let what = origin(self.threads.is_some(), "--threads", "threads");
            return Err(ConfigError::Value(format!("{what} must be at least 1")));
        }
        Ok(config)
    }
}

/// Default worker count: every core the process may use.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Runs an evaluation and returns each episode's statistics, in room order.
pub fn evaluate(config: &EvalConfig) -> anyhow::Result<Vec<EpisodeRow>> {
    // SIGINT or SIGTERM stops the workers; nothing is printed or stored.
    let cancel = crate::signals::stop_flag();
    let agent = AgentSpec::parse(&config.agent)?;
    if config.epsilon > 0.0 && matches!(agent, AgentSpec::Classical(_)) {
        return Err(ConfigError::Value(format!(
            "epsilon {} explores with a dqn agent's network; {} has none (drop --epsilon)",
            config.epsilon, config.agent
        ))
        .into());
    }
    let spec: RoomSpec = config.rooms.parse()?;
    let named = spec.load()?;
    check_grid(&config.rooms, named.len(), config.episodes_per_room)?;
    let rooms: Vec<_> = named.iter().map(|n| n.room.clone()).collect();
    let jobs = EpisodeJob::grid(rooms.len(), config.episodes_per_room, config.seed);
    let threads = config.threads.unwrap_or_else(default_threads);
    tracing::info!(agent = %agent.name(), rooms = rooms.len(), episodes = jobs.len(), threads, "evaluating");
    let bar = progress::bar(jobs.len() as u64, &format!("eval {}", agent.name()));
    let results = run_pool(
        &rooms,
        &jobs,
        config.max_steps,
        threads,
        || agent.build(config.epsilon),
        |done| bar.set_position(done as u64),
        &cancel,
    );
    bar.finish_and_clear();
    if cancel.load(Ordering::SeqCst) {
        return Err(crate::signals::Stopped("nothing was printed").into());
    }
    jobs.iter()
        .zip(results)
        .map(|(job, stats)| {
            Ok(EpisodeRow {
                room: named[job.room].name.clone(),
                episode: job.episode,
                stats: stats.context("an episode did not run")?,
            })
        })
        .collect()
}

/// `sweep eval`: evaluate and print the summary.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let config = args.resolve()?;
    let episodes = evaluate(&config)?;
    let stats: Vec<EpisodeStats> = episodes.iter().map(|e| e.stats).collect();
    let summary = Summary::new(&config.agent, &stats);
    let mut out = Vec::new();
    write_summary(&mut out, config.format, &[summary], &[&episodes])?;
    crate::stdout::write(&String::from_utf8(out)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_episode_grid_is_bounded() {
        assert!(check_grid("generated:10@1", 10, MAX_EPISODES_PER_ROOM).is_ok());
        let e = check_grid("generated:11@1", 11, MAX_EPISODES_PER_ROOM).unwrap_err();
        assert!(
            e.to_string()
                .contains("generated:11@1: 11 rooms x 1000000 episodes"),
            "{e}"
        );
    }

    #[test]
    fn flags_override_the_file_which_overrides_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval.toml");
        std::fs::write(
            &path,
            "agent = \"roomba\"\nrooms = \"generated:5@2\"\nseed = 4\n",
        )
        .unwrap();
        let args = EvalArgs {
            config: Some(path.clone()),
            seed: Some(9),
            ..EvalArgs::default()
        };
        let c = args.resolve().unwrap();
        assert_eq!(c.agent, "roomba");
        assert_eq!(c.rooms, "generated:5@2");
        assert_eq!(c.seed, 9);
        assert_eq!(c.max_steps, 1800);
        std::fs::write(&path, "agent = \"roomba\"\nmax_step = 3\n").unwrap();
        let e = args.resolve().unwrap_err().to_string();
        assert!(e.contains("eval.toml:2:1: unknown field `max_step`"), "{e}");
        assert!(EvalArgs::default().resolve().is_err());
        // A bad value is named where it was written: the file's field, or the flag.
        std::fs::write(
            &path,
            "agent = \"roomba\"\nrooms = \"generated:5@2\"\nmax_steps = 0\n",
        )
        .unwrap();
        let e = args.resolve().unwrap_err().to_string();
        assert!(
            e.contains("eval.toml: max_steps must be 1 to 1000000"),
            "{e}"
        );
        let e = EvalArgs {
            max_steps: Some(0),
            ..args.clone()
        }
        .resolve()
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("--max-steps must be"), "{e}");
    }
}
