//! `sweep campaign FILE --out DIR`: agents × room sets, optionally after a
//! training run, evaluated on the very same rooms and seeds, journaled so
//! that an interrupted campaign resumes, then reported as tables and plots.

pub mod journal;
pub mod plots;
pub mod report;
pub mod spec;
pub mod stats;

use crate::agent_spec::{AgentSpec, WEIGHTS_FILE};
use crate::atomic::write_atomic;
use crate::config::ConfigError;
use crate::train::{CONFIG_FILE, RESUME_FILE, TrainArgs, TrainConfig};
use actor::{EpisodeJob, Pool};
use anyhow::Context;
use clap::Args;
use journal::{Chunk, Episode, Fingerprint, JOURNAL_FILE, Journal};
use shared::room_file;
use shared::room_set::{NamedRoom, RoomSpec};
use spec::{AgentEntry, Campaign, TrainSpec, check_unique, expand_agent};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use thiserror::Error;

#[derive(Debug, Clone, Args)]
pub struct CampaignArgs {
    /// The campaign file (TOML): agents, rooms, settings, reports, [train].
    pub file: PathBuf,
    /// Where the results go; a second run with the same campaign resumes there.
    #[arg(long)]
    pub out: PathBuf,
    /// Worker threads [default: all cores]. Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// A campaign stopped by SIGINT or SIGTERM before it finished.
#[derive(Debug, Error)]
#[error("interrupted {0}; run the same command again to continue")]
pub struct Interrupted(pub String);

/// A room set, loaded, with the episodes every agent runs on it.
#[derive(Debug)]
pub struct RoomSet {
    pub spec: String,
    pub rooms: Vec<NamedRoom>,
    pub jobs: Vec<EpisodeJob>,
}

/// What `report` needs of a finished campaign.
#[derive(Debug)]
pub struct Finished<'a> {
    pub campaign: &'a Campaign,
    pub agents: &'a [AgentEntry],
    pub sets: &'a [RoomSet],
    pub journal: &'a Journal,
    pub meta: serde_json::Value,
    pub trained: Option<PathBuf>,
}

/// Runs (or finishes) the campaign's training run in `dir`.
fn train_step(t: &TrainSpec, dir: &Path, stop: &AtomicBool) -> anyhow::Result<()> {
    let fresh = t.args(dir);
    if dir.exists() {
        // Only a run of this very [train] is continued, trusted as done or
        // started again: anything else there is refused, and left alone.
        let expected = fresh.resolve()?;
        let saved = crate::config::load_toml::<TrainConfig>(&dir.join(CONFIG_FILE));
        let same = saved.is_ok_and(|s| {
            // The actor count follows the machine's cores; it changes no result
            // a campaign keeps.
            TrainConfig {
                actors: expected.actors,
                ..s
            } == expected
        });
        if !same {
            return Err(ConfigError::Value(format!(
                "{} is in the way: it holds no training run of this campaign's [train]; \
                 choose another --out, or move it aside",
                dir.display()
            ))
            .into());
        }
    }
    if dir.join("checkpoints/final").join(WEIGHTS_FILE).exists() {
        actor::say!("training: done in an earlier run ({})", dir.display());
        return Ok(());
    }
    let resume = dir.join("checkpoints").join(RESUME_FILE).exists();
    if !resume && dir.join(CONFIG_FILE).exists() {
        // Started, but stopped before it saved a state to continue from
        // (killed): it starts again.
        actor::say!(
            "training: {} has no state to continue from; starting it again",
            dir.display()
        );
        // Unless a process is still at it (its lock says so).
        let _held = crate::train::lock_run_dir(dir)?;
        std::fs::remove_dir_all(dir)?;
    }
    let args = if resume {
        TrainArgs {
            resume,
            run_dir: Some(dir.to_path_buf()),
            caller_resumes: true,
            ..TrainArgs::default()
        }
    } else {
        TrainArgs {
            caller_resumes: true,
            ..fresh
        }
    };
    crate::train::check_resume_args(&args)?;
    crate::train::run(&args)?;
    if stop.load(Ordering::SeqCst) {
        return Err(Interrupted(format!(
            "while training (its state is saved in {})",
            dir.display()
        ))
        .into());
    }
    Ok(())
}

pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// The commit this binary was built from (`build.rs`), not that of
/// whatever repository the campaign happens to run in.
const GIT_COMMIT: &str = env!("SWEEP_GIT_COMMIT");

/// The coverage fraction at each of `steps`, from the covered count after
/// each step (an episode that ended early stays
/// where it ended).
fn curve(covered: &[u32], free: u32, steps: impl Iterator<Item = u32>) -> Vec<f64> {
    steps
        .map(|t| {
            let c = covered
                .get(t as usize)
                .or(covered.last())
                .copied()
                .unwrap_or(1);
            f64::from(c) / f64::from(free)
        })
        .collect()
}

/// The campaign's room sets, loaded, with their episode grids.
fn load_sets(campaign: &Campaign) -> anyhow::Result<Vec<RoomSet>> {
    campaign
        .rooms
        .iter()
        .map(|r| {
            // Typed, so that the exit status can tell a misspelt set from an
            // unreadable or malformed room.
            let rooms = r
                .parse::<RoomSpec>()
                .and_then(|spec| spec.load())
                .map_err(|e| anyhow::Error::new(e).context(format!("rooms: {r:?}")))?;
            crate::eval::check_grid(r, rooms.len(), campaign.episodes_per_room)?;
            let jobs = EpisodeJob::grid(rooms.len(), campaign.episodes_per_room, campaign.seed);
            Ok(RoomSet {
                spec: r.clone(),
                rooms,
                jobs,
            })
        })
        .collect()
}

/// What the results depend on: the campaign file, the rooms it names as
/// they are now (a directory that gained or lost a room, or an edited room
/// file, must not reuse chunks run on the old ones), and the bytes of the
/// `dqn:PATH` checkpoints it names (a rewritten one must not either). The
/// campaign's own `trained:` checkpoints are held to its `[train]`, and
/// each chunk keeps the digest of the one it ran ([`trained_digest`]).
fn fingerprint(
    campaign: &Campaign,
    sets: &[RoomSet],
    checkpoints: &std::collections::HashMap<String, AgentSpec>,
) -> Fingerprint {
    let file = campaign.fingerprint();
    let mut inputs = std::collections::BTreeMap::new();
    inputs.insert("file".to_string(), file.clone());
    let mut texts: Vec<String> = Vec::new();
    for s in sets {
        let set: Vec<String> = std::iter::once(format!("{}\n", s.spec))
            .chain(
                s.rooms
                    .iter()
                    .map(|r| format!("{}\n{}", r.name, room_file::to_text(&r.room, &[]))),
            )
            .collect();
        let parts: Vec<&[u8]> = set.iter().map(|t| t.as_bytes()).collect();
        inputs.insert(
            format!("rooms {}", s.spec),
            format!("{:016x}", actor::wire::fnv1a(&parts)),
        );
        texts.extend(set);
    }
    // The fields of [train] make its run, but a `config` file's contents
    // can change under the same campaign file: they count too (as resolved,
    // so that a comment changes nothing; the actor count follows the cores).
    if let Some(t) = campaign.train.as_ref().filter(|t| t.config.is_some())
        && let Ok(c) = t.args(Path::new("train")).resolve()
        && let Ok(text) = toml::to_string(&TrainConfig { actors: 0, ..c })
    {
        let hash = format!("{:016x}", actor::wire::fnv1a(&[text.as_bytes()]));
        inputs.insert("train config".to_string(), hash);
        texts.push(text);
    }
    let mut digests: Vec<String> = Vec::new();
    for (name, spec) in checkpoints {
        if let AgentSpec::Dqn { digest, .. } = spec {
            digests.push(format!("{name}\n{digest:016x}\n"));
            inputs.insert(name.clone(), format!("{digest:016x}"));
        }
    }
    // A HashMap's order is not the same from one run to the next.
    digests.sort();
    texts.extend(digests);
    let parts: Vec<&[u8]> = texts.iter().map(|t| t.as_bytes()).collect();
    Fingerprint {
        id: format!("{file}-{:016x}", actor::wire::fnv1a(&parts)),
        inputs,
    }
}

/// The agent `spec` names, read once however many agents (ε) share it.
/// `trains`: the campaign has a `[train]` run, whose checkpoints its agents
/// may name.
fn read_once<'a>(
    loaded: &'a mut std::collections::HashMap<String, AgentSpec>,
    spec: &str,
    trains: bool,
) -> Result<&'a AgentSpec, crate::agent_spec::AgentSpecError> {
    if !loaded.contains_key(spec) {
        let parsed = AgentSpec::parse(spec).map_err(|e| match e {
            crate::agent_spec::AgentSpecError::Unknown(why) if trains => {
                crate::agent_spec::AgentSpecError::Unknown(format!(
                    "{why}; or trained:NAME for a checkpoint of this campaign's [train] run"
                ))
            }
            e => e,
        })?;
        loaded.insert(spec.to_string(), parsed);
    }
    Ok(&loaded[spec])
}

/// What a chunk of `label` keeps of its checkpoint: the digest, for the
/// campaign's own `trained:` agents only (the fingerprint holds `dqn:` ones).
fn trained_digest(label: &str, spec: &AgentSpec) -> Option<String> {
    match spec {
        AgentSpec::Dqn { digest, .. } if label.starts_with("trained:") => {
            Some(format!("{digest:016x}"))
        }
        _ => None,
    }
}

/// `sweep campaign`.
pub fn run(args: &CampaignArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let campaign = Campaign::load(&args.file)?;
    if args.threads == Some(0) {
        return Err(ConfigError::Value("--threads must be at least 1".into()).into());
    }
    if campaign.reports.is_empty() {
        tracing::warn!(
            "{}: reports = []: no report is written; the results are in journal.jsonl only",
            args.file.display()
        );
    }
    // Everything that does not need the training run is checked before it:
    // a misspelt room set or agent costs no training, and leaves the output
    // directory as it was.
    // The file's own mistakes name it, as its parse errors do.
    let file = args.file.display().to_string();
    let in_file = |e: String| ConfigError::Value(format!("{file}: {e}"));
    let sets = load_sets(&campaign).with_context(|| file.clone())?;
    let out = &args.out;
    let train_dir = out.join("train");
    // The agents that need no training, expanded once: what the fingerprint
    // covers is what runs, even if a glob's directory gains a file meanwhile.
    let early: Vec<Option<Vec<AgentEntry>>> = campaign
        .agents
        .iter()
        .map(|a| {
            (!a.starts_with("trained:"))
                .then(|| expand_agent(a, &train_dir))
                .transpose()
        })
        .collect::<Result<_, _>>()
        .map_err(in_file)?;
    check_unique(early.iter().flatten().flatten()).map_err(in_file)?;
    // A trained checkpoint the run will never write, refused before the
    // training, not after it.
    if let Some(t) = &campaign.train {
        let config = t.args(&train_dir).resolve()?;
        for a in campaign.agents.iter().filter(|a| a.starts_with("trained:")) {
            let name = a["trained:".len()..].split('@').next().unwrap_or_default();
            if !name.contains(['*', '?', '/']) && !spec::trained_writes(&config, name) {
                return Err(ConfigError::Value(format!(
                    "{}: agents: {a}: the [train] run writes no checkpoint {name:?} (it writes \
                     initial, e1 to e{}, final{}{})",
                    args.file.display(),
                    config.epsilon.periods,
                    if config.validation_rooms > 0 {
                        ", best"
                    } else {
                        ""
                    },
                    if config.checkpoint_every > 0 {
                        format!(" and ep-NNNNNNN every {} episodes", config.checkpoint_every)
                    } else {
                        String::new()
                    }
                ))
                .into());
            }
        }
    }
    let mut loaded = std::collections::HashMap::new();
    for a in early.iter().flatten().flatten() {
        read_once(&mut loaded, &a.spec, campaign.train.is_some())
            .with_context(|| format!("{file}: agents"))?;
    }
    if let Ok(mut entries) = std::fs::read_dir(out)
        && entries.next().is_some()
        && !out.join(JOURNAL_FILE).exists()
    {
        // Its results, plots and copy of the campaign would overwrite files
        // that are not a campaign's.
        return Err(ConfigError::Value(format!(
            "--out {}: the directory holds files and no campaign journal; \
             give a new directory, or the one an earlier run of this campaign wrote",
            out.display()
        ))
        .into());
    }
    std::fs::create_dir_all(out)
        .with_context(|| format!("{}: cannot create the output directory", out.display()))?;
    let fingerprint = fingerprint(&campaign, &sets, &loaded);
    let mut journal = Journal::open(out, &fingerprint)?;
    write_atomic(
        &out.join("campaign.toml"),
        toml::to_string(&campaign)?.as_bytes(),
    )?;
    // The wall time adds up over the runs that made the results.
    let meta_path = out.join("meta.json");
    let prev = std::fs::read_to_string(&meta_path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(&t).ok())
        .unwrap_or_default();
    let wall = prev.get("wall_s").and_then(|v| v.as_f64()).unwrap_or(0.0);
    let runs = prev.get("runs").and_then(|v| v.as_u64()).unwrap_or(0);
    // A run that did work and stopped counts its time; what the earlier
    // runs recorded (the machine, the commit) stays. A refusal did nothing,
    // and changes nothing.
    let unfinished = |e: anyhow::Error| -> anyhow::Error {
        let refused = e.chain().any(|c| {
            c.is::<ConfigError>()
                || c.is::<crate::train::RunBusy>()
                || c.is::<crate::train::StateError>()
        });
        if refused {
            return e;
        }
        let mut meta = prev.clone();
        meta.insert(
            "wall_s".into(),
            (wall + started.elapsed().as_secs_f64()).into(),
        );
        meta.insert("runs".into(), (runs + 1).into());
        meta.insert("finished".into(), false.into());
        let meta = serde_json::Value::Object(meta);
        if let Err(w) = write_atomic(&meta_path, meta.to_string().as_bytes()) {
            tracing::warn!("{}: {w}", meta_path.display());
        }
        e
    };
    let stop = crate::signals::stop_flag();
    if let Some(t) = &campaign.train {
        train_step(t, &train_dir, &stop).map_err(unfinished)?;
    }
    let mut agents = Vec::new();
    for (written, early) in campaign.agents.iter().zip(early) {
        match early {
            Some(entries) => agents.extend(entries),
            None => agents.extend(expand_agent(written, &train_dir).map_err(in_file)?),
        }
    }
    check_unique(&agents).map_err(in_file)?;
    let specs = agents
        .iter()
        .map(|a| {
            read_once(&mut loaded, &a.spec, campaign.train.is_some())
                .cloned()
                .with_context(|| format!("{file}: agents"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let points = campaign.curve_points();
    journal.check(|c| {
        let Some(at) = agents.iter().position(|a| a.label == c.agent) else {
            return Err(format!(
                "a chunk of {:?}, an agent this campaign does not run",
                c.agent
            ));
        };
        if let (Some(was), Some(now), AgentSpec::Dqn { path, .. }) = (
            &c.checkpoint,
            trained_digest(&c.agent, &specs[at]),
            &specs[at],
        ) && *was != now
        {
            return Err(format!(
                "chunk {} of {:?} on {:?} ran another checkpoint than {} holds now \
                 (digest {was}, now {now}: was the [train] run trained again?); \
                 give a new --out",
                c.chunk,
                c.agent,
                c.rooms,
                path.display()
            ));
        }
        let Some(set) = sets.iter().find(|s| s.spec == c.rooms) else {
            return Err(format!(
                "a chunk on {:?}, rooms this campaign does not use",
                c.rooms
            ));
        };
        let Some(jobs) = set.jobs.chunks(campaign.chunk).nth(c.chunk) else {
            return Err(format!(
                "chunk {} of {:?}, which has fewer",
                c.chunk, c.rooms
            ));
        };
        let same = c.episodes.len() == jobs.len()
            && c.episodes.iter().zip(jobs).all(|(e, j)| {
                e.room == j.room
                    && e.episode == j.episode
                    && e.free as usize == set.rooms[j.room].room.free_cells()
                    && e.covered <= e.free
            });
        if !same {
            return Err(format!(
                "chunk {} of {:?}: not the episodes it runs",
                c.chunk, c.rooms
            ));
        }
        if c.curve.len() != points || c.curve.iter().any(|v| !v.is_finite()) {
            // Before its curves ended at max_steps, sweep wrote one point
            // fewer where curve_every does not divide it.
            let earlier = !campaign.max_steps.is_multiple_of(campaign.curve_every)
                && c.curve.len() + 1 == points;
            return Err(format!(
                "chunk {}: a curve of {} points, not {points}{}",
                c.chunk,
                c.curve.len(),
                if earlier {
                    " (a journal of an earlier sweep, whose curves stopped before \
                     max_steps: give a new --out)"
                } else {
                    ""
                }
            ));
        }
        Ok(())
    })?;
    let total: usize = sets.iter().map(|s| s.jobs.len()).sum::<usize>() * agents.len();
    let done_before: usize = journal.done.values().map(|c| c.episodes.len()).sum();
    let threads = args.threads.unwrap_or_else(crate::eval::default_threads);
    let bar = crate::progress::bar(total as u64, &campaign.name);
    bar.set_position(done_before as u64);
    tracing::info!(
        agents = agents.len(),
        sets = sets.len(),
        total,
        done_before,
        threads,
        "campaign"
    );
    let mut done = done_before;
    'cells: for set in &sets {
        let rooms: Vec<_> = set.rooms.iter().map(|n| n.room.clone()).collect();
        for (agent, spec) in agents.iter().zip(&specs) {
            for (k, jobs) in set.jobs.chunks(campaign.chunk).enumerate() {
                if journal.has(&agent.label, &set.spec, k) {
                    continue;
                }
                if stop.load(Ordering::SeqCst) {
                    break 'cells;
                }
                bar.set_message(format!("{} on {}", agent.label, set.spec));
                let pool = Pool {
                    rooms: &rooms,
                    jobs,
                    max_steps: campaign.max_steps,
                    threads,
                };
                let at = done;
                let results = pool.run(
                    || spec.build(agent.epsilon),
                    |n| bar.set_position((at + n) as u64),
                    &stop,
                    true,
                    |s, t| {
                        let c = curve(&t.covered, s.free, campaign.curve_steps());
                        (s, c)
                    },
                );
                if results.iter().any(Option::is_none) {
                    break 'cells;
                }
                let mut curve_sum = vec![0.0; campaign.curve_points()];
                let episodes = jobs
                    .iter()
                    .zip(results.into_iter().flatten())
                    .map(|(job, (s, c))| {
                        for (sum, v) in curve_sum.iter_mut().zip(c) {
                            *sum += v;
                        }
                        Episode {
                            room: job.room,
                            episode: job.episode,
                            free: s.free,
                            covered: s.covered,
                            collisions: s.collisions,
                            steps: s.steps,
                            complete: s.complete,
                        }
                    })
                    .collect::<Vec<_>>();
                done += episodes.len();
                journal.record(Chunk {
                    agent: agent.label.clone(),
                    rooms: set.spec.clone(),
                    chunk: k,
                    episodes,
                    curve: curve_sum,
                    checkpoint: trained_digest(&agent.label, spec),
                })?;
            }
        }
    }
    bar.finish_and_clear();
    if done < total {
        return Err(unfinished(
            Interrupted(format!(
                "after {done} of {total} episodes (saved in {})",
                out.join(JOURNAL_FILE).display()
            ))
            .into(),
        ));
    }
    let meta = serde_json::json!({
        "campaign": campaign.name,
        "fingerprint": fingerprint.id,
        "git_commit": GIT_COMMIT,
        "sweep_version": env!("CARGO_PKG_VERSION"),
        "cpu": cpu_model(),
        "cores": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "threads": threads,
        "wall_s": wall + started.elapsed().as_secs_f64(),
        "runs": runs + 1,
        "finished": true,
        "episodes": total,
        "episodes_this_run": total - done_before,
    });
    let finished = Finished {
        campaign: &campaign,
        agents: &agents,
        sets: &sets,
        journal: &journal,
        meta,
        trained: campaign.train.as_ref().map(|_| train_dir.clone()),
    };
    report::write_all(&finished, out)?;
    write_atomic(
        &meta_path,
        serde_json::to_string_pretty(&finished.meta)?.as_bytes(),
    )?;
    actor::say!(
        "campaign {}: {} episodes; results in {}",
        campaign.name,
        total,
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_misspelt_room_set_or_agent_is_refused_before_any_training() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        let out = dir.path().join("out");
        for (agents, rooms, says) in [
            (
                "[\"roomba\", \"trained:e?\"]",
                "[\"generated:0@1\"]",
                "c.toml: rooms: \"generated:0@1\"",
            ),
            (
                "[\"rumba\", \"trained:e?\"]",
                "[\"generated:2@1\"]",
                "c.toml: agents: unknown agent \"rumba\"",
            ),
            (
                "[\"dqn:/nonexistent/e1\"]",
                "[\"generated:2@1\"]",
                "c.toml: agents: /nonexistent/e1",
            ),
            (
                "[\"trained:e6@0.05\"]",
                "[\"generated:2@1\"]",
                "c.toml: agents: trained:e6@0.05: the [train] run writes no checkpoint \"e6\"",
            ),
        ] {
            std::fs::write(
                &file,
                format!(
                    "agents = {agents}\nrooms = {rooms}\n[train]\npreset = \"paper\"\n\
                     episodes = 5\nseed = 0\ndeterministic = true\n"
                ),
            )
            .unwrap();
            let e = run(&CampaignArgs {
                file: file.clone(),
                out: out.clone(),
                threads: Some(1),
            })
            .unwrap_err();
            assert!(format!("{e:#}").contains(says), "{e:#}");
            assert!(
                !out.join("train").exists(),
                "trained before refusing {says}"
            );
        }
    }

    #[test]
    fn a_train_directory_of_something_else_is_refused_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        let out = dir.path().join("out");
        std::fs::write(
            &file,
            "agents = [\"roomba\", \"trained:e?\"]\nrooms = [\"generated:2@1\"]\n\
             [train]\npreset = \"paper\"\nepisodes = 5\n",
        )
        .unwrap();
        let other = TrainArgs {
            preset: Some("hybrid".into()),
            episodes: Some(5),
            ..TrainArgs::default()
        }
        .resolve()
        .unwrap();
        std::fs::create_dir_all(out.join("train/checkpoints")).unwrap();
        let saved = toml::to_string(&other).unwrap();
        std::fs::write(out.join("train").join(CONFIG_FILE), &saved).unwrap();
        let args = CampaignArgs {
            file,
            out: out.clone(),
            threads: Some(1),
        };
        // Not a campaign's directory at all.
        let e = run(&args).unwrap_err();
        assert!(
            format!("{e:#}").contains("holds files and no campaign journal"),
            "{e:#}"
        );
        assert!(!out.join(JOURNAL_FILE).exists() && !out.join("campaign.toml").exists());
        // A campaign's, whose training directory holds another run.
        std::fs::write(
            out.join(JOURNAL_FILE),
            "{\"kind\":\"campaign\",\"fingerprint\":\"x\"}\n",
        )
        .unwrap();
        let meta = r#"{"campaign":"c","git_commit":"abc","finished":true,"runs":1,"wall_s":3.0}"#;
        std::fs::write(out.join("meta.json"), meta).unwrap();
        let e = run(&args).unwrap_err();
        assert!(format!("{e:#}").contains("is in the way"), "{e:#}");
        let kept = std::fs::read_to_string(out.join("train").join(CONFIG_FILE)).unwrap();
        assert_eq!(kept, saved, "the other run was touched");
        // A refusal did no work: before, it rewrote meta.json as an
        // unfinished run's, losing the commit and the machine.
        let after = std::fs::read_to_string(out.join("meta.json")).unwrap();
        assert_eq!(after, meta);
    }

    #[test]
    fn the_fingerprint_follows_the_rooms_as_well_as_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let rooms = dir.path().join("rooms");
        std::fs::create_dir(&rooms).unwrap();
        let generated = "generated:3@1".parse::<RoomSpec>().unwrap().load().unwrap();
        let write = |i: usize| {
            std::fs::write(
                rooms.join(format!("r{i}.room")),
                room_file::to_text(&generated[i].room, &[]),
            )
            .unwrap();
        };
        write(0);
        write(1);
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            format!(
                "agents = [\"roomba\"]\nrooms = [{:?}]\n",
                rooms.display().to_string()
            ),
        )
        .unwrap();
        let campaign = Campaign::load(&file).unwrap();
        let none = std::collections::HashMap::new();
        let of = |c: &Campaign| fingerprint(c, &load_sets(c).unwrap(), &none);
        let before = of(&campaign);
        assert_eq!(of(&campaign), before);
        write(2);
        assert_ne!(of(&campaign), before, "a room was added");
    }

    #[test]
    fn dqn_agents_run_at_their_epsilon_and_a_rewritten_checkpoint_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("net.sweepnet");
        let write = |seed: u64| write_checkpoint(&ckpt, seed);
        write(1);
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            format!(
                "agents = [\"roomba\", \"dqn:{0}\", \"dqn:{0}@0.5\"]\n\
                 rooms = [\"generated:2@1\"]\nmax_steps = 50\n",
                ckpt.display()
            ),
        )
        .unwrap();
        let out = dir.path().join("out");
        let args = CampaignArgs {
            file,
            out: out.clone(),
            threads: Some(1),
        };
        run(&args).unwrap();
        // The ε agent acts on the same checkpoint, but not as the greedy one.
        let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
        let rows = |label: &str| -> Vec<String> {
            csv.lines()
                .filter_map(|l| l.strip_prefix(&format!("{label},")))
                .map(str::to_string)
                .collect()
        };
        let greedy = rows(&format!("dqn:{}", ckpt.display()));
        let random = rows(&format!("dqn:{}@0.5", ckpt.display()));
        assert_eq!((greedy.len(), random.len()), (2, 2), "{csv}");
        assert_ne!(greedy, random, "{csv}");
        let journal = std::fs::read(out.join("journal.jsonl")).unwrap();
        write(2);
        let e = run(&args).unwrap_err();
        assert!(
            format!("{e:#}").contains(&format!("dqn:{} changed", ckpt.display())),
            "{e:#}"
        );
        assert_eq!(
            std::fs::read(out.join("journal.jsonl")).unwrap(),
            journal,
            "the journal was touched"
        );
        write(1);
        run(&args).unwrap();
    }

    #[test]
    fn a_trained_checkpoint_that_changed_under_its_chunks_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            "agents = [\"roomba\", \"trained:final\"]\nrooms = [\"generated:2@1\"]\n\
             max_steps = 50\n[train]\nepisodes = 4\nseed = 3\n",
        )
        .unwrap();
        let out = dir.path().join("out");
        let args = CampaignArgs {
            file,
            out: out.clone(),
            threads: Some(1),
        };
        run(&args).unwrap();
        let journal = std::fs::read(out.join("journal.jsonl")).unwrap();
        // As if the run had been trained again, to other weights.
        let weights = out.join("train/checkpoints/final").join(WEIGHTS_FILE);
        let trained = std::fs::read(&weights).unwrap();
        write_checkpoint(&weights, 9);
        let e = format!("{:#}", run(&args).unwrap_err());
        assert!(
            e.contains("journal.jsonl:3: chunk 0 of \"trained:final\"")
                && e.contains("ran another checkpoint than"),
            "{e}"
        );
        assert_eq!(
            std::fs::read(out.join("journal.jsonl")).unwrap(),
            journal,
            "the journal was touched"
        );
        std::fs::write(&weights, trained).unwrap();
        run(&args).unwrap();
    }

    /// An untrained paper network from `seed`, as a checkpoint file.
    fn write_checkpoint(path: &Path, seed: u64) {
        use shared::model::{Network, ObsLayout, PaperMlp, encode};
        let net = Network::from(PaperMlp::init(seed));
        let layout = ObsLayout::paper(shared::View::Egocentric);
        std::fs::write(path, encode(&net, layout, 1)).unwrap();
    }

    /// The campaign `text`, written to `dir/c.toml`, loaded with its rooms.
    fn loaded_from(dir: &Path, text: &str) -> (Campaign, Vec<RoomSet>) {
        let file = dir.join("c.toml");
        std::fs::write(&file, text).unwrap();
        let c = Campaign::load(&file).unwrap();
        let sets = load_sets(&c).unwrap();
        (c, sets)
    }

    #[test]
    fn journals_of_earlier_builds_keep_their_fingerprint() {
        // The paper campaign as it stood before the checkpoints' digests
        // joined the fingerprint, and the fingerprint its journal holds.
        let dir = tempfile::tempdir().unwrap();
        let (c, sets) = loaded_from(
            dir.path(),
            "name = \"paper\"\n\
             agents = [\"roomba\", \"trained:e?\", \"roomba-wall\", \"frontier\"]\n\
             rooms = [\"generated:1000@4242\"]\nmax_steps = 1800\nepisodes_per_room = 1\n\
             seed = 0\n[train]\npreset = \"paper\"\nepisodes = 10000\nseed = 0\n\
             deterministic = true\n",
        );
        assert_eq!(
            fingerprint(&c, &sets, &std::collections::HashMap::new()).id,
            "8b131bace887475c-239ab8a1f190dff5"
        );
    }

    #[test]
    fn the_checkpoints_digests_do_not_depend_on_their_order() {
        let dir = tempfile::tempdir().unwrap();
        let (c, sets) = loaded_from(
            dir.path(),
            "agents = [\"roomba\"]\nrooms = [\"generated:2@1\"]\n",
        );
        let specs: Vec<(String, AgentSpec)> = (0..6)
            .map(|k| {
                let path = dir.path().join(format!("n{k}.sweepnet"));
                write_checkpoint(&path, k);
                let name = format!("dqn:{}", path.display());
                let spec = AgentSpec::parse(&name).unwrap();
                (name, spec)
            })
            .collect();
        let forward: std::collections::HashMap<_, _> = specs.iter().cloned().collect();
        let first = fingerprint(&c, &sets, &forward);
        // Each map has its own hash seed, so its own order.
        for _ in 0..8 {
            let backward: std::collections::HashMap<_, _> = specs.iter().rev().cloned().collect();
            assert_eq!(fingerprint(&c, &sets, &backward), first);
        }
        let fewer: std::collections::HashMap<_, _> = specs[1..].iter().cloned().collect();
        assert_ne!(fingerprint(&c, &sets, &fewer), first);
    }

    #[test]
    fn a_train_config_file_counts_in_the_fingerprint_by_what_it_sets() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("train.toml");
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            format!(
                "agents = [\"roomba\"]\nrooms = [\"generated:2@1\"]\n[train]\nepisodes = 50\n\
                 config = {:?}\n",
                config.display().to_string()
            ),
        )
        .unwrap();
        let of = || {
            let c = Campaign::load(&file).unwrap();
            fingerprint(
                &c,
                &load_sets(&c).unwrap(),
                &std::collections::HashMap::new(),
            )
        };
        std::fs::write(&config, "n_steps = 3\n").unwrap();
        let three = of();
        assert!(three.inputs.contains_key("train config"));
        // Before, only the campaign file counted: a journal of the old
        // training's checkpoints was taken on.
        std::fs::write(&config, "n_steps = 2\n").unwrap();
        let two = of();
        assert_ne!(two.id, three.id);
        std::fs::write(&config, "# the same run\nn_steps = 2\n").unwrap();
        assert_eq!(of().id, two.id);
    }

    #[test]
    fn curves_hold_their_last_value() {
        // Covered after each step; the episode completed at t = 3.
        let c = curve(&[1, 2, 2, 4], 4, [0, 2, 4, 6, 8].into_iter());
        assert_eq!(c, [0.25, 0.5, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn a_curve_ends_at_the_episodes_end() {
        let campaign = |every: u32| -> Campaign {
            toml::from_str(&format!(
                "agents = [\"roomba\"]\nrooms = [\"generated:1@1\"]\nmax_steps = 100\n\
                 curve_every = {every}\n"
            ))
            .unwrap()
        };
        // Before, the last point was step 90's, short of the episode's end.
        let c = campaign(30);
        assert_eq!(c.curve_steps().collect::<Vec<_>>(), [0, 30, 60, 90, 100]);
        let c = campaign(25);
        assert_eq!(c.curve_steps().collect::<Vec<_>>(), [0, 25, 50, 75, 100]);
        for every in [1, 3, 7, 25, 30, 99, 100, 101, 1000] {
            let c = campaign(every);
            let steps: Vec<u32> = c.curve_steps().collect();
            assert_eq!((steps[0], steps[steps.len() - 1]), (0, 100), "{every}");
            assert!(steps.windows(2).all(|w| w[0] < w[1]), "{every}");
        }
    }
}
