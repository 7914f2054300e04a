//! The campaign file: agents, room sets, episode settings, an optional
//! training run, and which reports to write; resolved into the exact list
//! of (agent, room set) cells that the campaign evaluates.

use crate::config::{ConfigError, load_toml};
use serde::{Deserialize, Serialize};
use shared::View;
use shared::env::DEFAULT_MAX_STEPS;
use std::path::{Path, PathBuf};

/// Reports a campaign can write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Report {
    /// `results.csv`: one row per episode.
    Csv,
    /// `summary.json`.
    Json,
    /// `report.md`.
    Markdown,
    /// SVG figures in `plots/`.
    Plots,
}

pub const ALL_REPORTS: [Report; 4] = [Report::Csv, Report::Json, Report::Markdown, Report::Plots];

/// "Train this preset first": a run inside the campaign's output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    #[serde(default = "paper")]
    pub preset: String,
    pub episodes: Option<u64>,
    #[serde(default)]
    pub seed: u64,
    pub view: Option<View>,
    /// Lock-step training, so that an interrupted campaign resumes to the
    /// very same checkpoints (and so the same results) [default: true].
    #[serde(default = "yes")]
    pub deterministic: bool,
    /// A `sweep train --config` file: any field of the run's configuration
    /// (the fields above win over it). Relative to where the command runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<PathBuf>,
}

impl TrainSpec {
    /// The `sweep train` arguments of this run, in `run_dir`.
    pub fn args(&self, run_dir: &Path) -> crate::train::TrainArgs {
        crate::train::TrainArgs {
            preset: Some(self.preset.clone()),
            episodes: self.episodes,
            seed: Some(self.seed),
            view: self.view,
            deterministic: self.deterministic,
            config: self.config.clone(),
            run_dir: Some(run_dir.to_path_buf()),
            ..crate::train::TrainArgs::default()
        }
    }
}

fn paper() -> String {
    "paper".into()
}

fn yes() -> bool {
    true
}

/// The campaign file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Campaign {
    #[serde(default)]
    pub name: String,
    /// `random`, `roomba`, `roomba-wall`, `frontier`, `dqn:PATH` (the last
    /// path component may hold `*` and `?`: every match, in natural order),
    /// or `trained:NAME` (a checkpoint of the campaign's `[train]` run,
    /// globs allowed: `trained:e*`); `@ε` after a network makes it ε-greedy.
    pub agents: Vec<String>,
    /// `generated:N@SEED`, `ood:N@SEED`, a `.room` file, or a directory of them.
    pub rooms: Vec<String>,
    #[serde(default = "max_steps")]
    pub max_steps: u32,
    #[serde(default = "one")]
    pub episodes_per_room: u32,
    /// Seed of the agents' randomness (the rooms have their own seeds).
    #[serde(default)]
    pub seed: u64,
    /// Episodes per journal entry: the unit of work an interruption may lose.
    #[serde(default = "chunk")]
    pub chunk: usize,
    /// Steps between the points of the coverage-over-time curves.
    #[serde(default = "curve_every")]
    pub curve_every: u32,
    #[serde(default = "all_reports")]
    pub reports: Vec<Report>,
    pub train: Option<TrainSpec>,
}

impl Campaign {
    /// Points on each coverage-over-time curve (see [`Campaign::curve_steps`]).
    pub fn curve_points(&self) -> usize {
        self.curve_steps().count()
    }

    /// The steps of the coverage-over-time curves: 0, curve_every, …, and
    /// max_steps itself where curve_every does not divide it, so that a
    /// curve ends at the episodes' coverage.
    pub fn curve_steps(&self) -> impl Iterator<Item = u32> {
        let (every, max) = (self.curve_every, self.max_steps);
        (0..=max / every)
            .map(move |k| k * every)
            .chain((!max.is_multiple_of(every)).then_some(max))
    }
}

/// Most points on a coverage-over-time curve.
pub const MAX_CURVE_POINTS: u32 = 100_000;

/// Most curve points a chunk's episodes hold together: a chunk is held, and
/// written as one journal line, whole.
pub const MAX_CHUNK_POINTS: u64 = 10_000_000;

fn max_steps() -> u32 {
    DEFAULT_MAX_STEPS
}

fn one() -> u32 {
    1
}

fn chunk() -> usize {
    100
}

fn curve_every() -> u32 {
    10
}

fn all_reports() -> Vec<Report> {
    ALL_REPORTS.to_vec()
}

impl Campaign {
    /// Reads and checks a campaign file.
    pub fn load(path: &Path) -> Result<Campaign, ConfigError> {
        let mut c: Campaign = load_toml(path)?;
        if c.name.is_empty() {
            c.name = path
                .file_stem()
                .map_or("campaign".into(), |s| s.to_string_lossy().into_owned());
        }
        let bad = |message: String| ConfigError::Invalid {
            path: path.display().to_string(),
            message,
        };
        if c.agents.is_empty() {
            return Err(bad("agents: none given".into()));
        }
        if c.rooms.is_empty() {
            return Err(bad("rooms: none given".into()));
        }
        for (field, value) in [
            ("max_steps", u64::from(c.max_steps)),
            ("episodes_per_room", u64::from(c.episodes_per_room)),
            ("chunk", c.chunk as u64),
            ("curve_every", u64::from(c.curve_every)),
        ] {
            if value == 0 {
                return Err(bad(format!("{field}: must be at least 1")));
            }
        }
        if c.max_steps > shared::env::MAX_STEPS {
            return Err(bad(format!(
                "max_steps: {}, at most {}",
                c.max_steps,
                shared::env::MAX_STEPS
            )));
        }
        // Every episode holds its curve, and every journal line a chunk's
        // (max_steps is bounded above, so the count cannot wrap).
        let points = c.curve_points() as u64;
        if points > u64::from(MAX_CURVE_POINTS) {
            return Err(bad(format!(
                "curve_every: {} gives {points} points over max_steps {}, at most \
                 {MAX_CURVE_POINTS}: make it at least {}",
                c.curve_every,
                c.max_steps,
                c.max_steps.div_ceil(MAX_CURVE_POINTS - 1)
            )));
        }
        if (c.chunk as u64).saturating_mul(points) > MAX_CHUNK_POINTS {
            return Err(bad(format!(
                "chunk: {} episodes of {points} curve points each, at most \
                 {MAX_CHUNK_POINTS} points a chunk: make it at most {}",
                c.chunk,
                (MAX_CHUNK_POINTS / points).max(1)
            )));
        }
        if c.episodes_per_room > crate::eval::MAX_EPISODES_PER_ROOM {
            return Err(bad(format!(
                "episodes_per_room: {}, at most {}",
                c.episodes_per_room,
                crate::eval::MAX_EPISODES_PER_ROOM
            )));
        }
        for a in &c.agents {
            // Checked here as well as when expanded: a bad ε on a `trained:`
            // agent must cost no training.
            split_epsilon(a).map_err(bad)?;
            if a.starts_with("trained:") && c.train.is_none() {
                return Err(bad(format!(
                    "agents: {a:?} names the campaign's training run, but there is no [train]"
                )));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for r in &c.rooms {
            if !seen.insert(r) {
                return Err(bad(format!("rooms: {r:?} is listed twice")));
            }
        }
        // Before anything is written or trained: a misspelt preset must not
        // cost an output directory.
        if let Some(t) = &c.train {
            t.args(Path::new("train"))
                .resolve()
                .map_err(|e| bad(format!("[train]: {e}")))?;
        }
        Ok(c)
    }

    /// A fingerprint of what the results depend on: the same campaign
    /// resumes into the same output, a changed one is refused there.
    pub fn fingerprint(&self) -> String {
        let mut c = self.clone();
        // Which files to write changes no result.
        c.reports = Vec::new();
        let text = toml::to_string(&c).expect("a campaign serialises");
        format!(
            "{:016x}",
            shared::rng::derive_seed(0x6361_6d70, &[actor::wire::fnv1a(&[text.as_bytes()])])
        )
    }
}

/// One agent of the campaign, after globs are expanded.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentEntry {
    /// As reports name it: the campaign's spelling (`trained:e1`, `dqn:…/e3`).
    pub label: String,
    /// What `AgentSpec::parse` takes.
    pub spec: String,
    /// A network's chance of a random action (`@ε` after its name); 0 is greedy.
    pub epsilon: f64,
}

/// Splits `dqn:…@0.05` or `trained:…@0.05` into the agent and its ε. In a
/// `dqn:` path, a tail that is not a number is part of the path (a path may
/// hold `@`; `dqn:dir@1/` names a directory `dir@1`). Checkpoint names never
/// hold `@`, so in a `trained:` name the tail must be an ε.
fn split_epsilon(a: &str) -> Result<(&str, f64), String> {
    let Some((head, tail)) = a.rsplit_once('@') else {
        return Ok((a, 0.0));
    };
    let eps = match tail.parse::<f64>() {
        Ok(eps) => eps,
        Err(_) if a.starts_with("trained:") => {
            return Err(format!(
                "agents: {a:?}: after @ comes an ε, a number in (0, 1]; got {tail:?}"
            ));
        }
        Err(_) => return Ok((a, 0.0)),
    };
    if !(head.starts_with("dqn:") || head.starts_with("trained:")) {
        return Err(format!(
            "agents: {a:?}: an ε (@{tail}) applies to dqn: and trained: agents only"
        ));
    }
    // 0 is refused rather than taken as greedy: the same agent under two
    // labels would run twice.
    if !(eps > 0.0 && eps <= 1.0) {
        return Err(format!(
            "agents: {a:?}: ε must be in (0, 1], got {tail}; without @ the network is greedy"
        ));
    }
    Ok((head, eps))
}

/// Whether `name` matches `pattern`, where `*` is any run and `?` one character.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    let (mut i, mut j) = (0, 0);
    // The last `*` and where its run now ends: on a mismatch only that run
    // grows, since what an earlier `*` took can never matter again. Time
    // stays at most the product of the lengths, whatever the pattern.
    let mut star: Option<(usize, usize)> = None;
    while j < n.len() {
        match p.get(i) {
            Some('*') => {
                star = Some((i, j));
                i += 1;
            }
            Some(&c) if c == '?' || c == n[j] => {
                i += 1;
                j += 1;
            }
            _ => match star {
                Some((si, sj)) => {
                    star = Some((si, sj + 1));
                    i = si + 1;
                    j = sj + 1;
                }
                None => return false,
            },
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

/// Orders `e2` before `e10`: digit runs compare as numbers.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    fn parts(s: &str) -> Vec<(bool, String)> {
        let mut out: Vec<(bool, String)> = Vec::new();
        for c in s.chars() {
            let d = c.is_ascii_digit();
            match out.last_mut() {
                Some((kind, run)) if *kind == d => run.push(c),
                _ => out.push((d, c.to_string())),
            }
        }
        out
    }
    let (pa, pb) = (parts(a), parts(b));
    for (x, y) in pa.iter().zip(&pb) {
        let o = match (x, y) {
            ((true, x), (true, y)) => {
                let (x, y) = (x.trim_start_matches('0'), y.trim_start_matches('0'));
                x.len().cmp(&y.len()).then_with(|| x.cmp(y))
            }
            ((_, x), (_, y)) => x.cmp(y),
        };
        if o.is_ne() {
            return o;
        }
    }
    pa.len().cmp(&pb.len())
}

/// Refuses an agent listed twice: under one label, or under two spellings
/// of the same checkpoint and ε (`@0.05`, `@5e-2`).
pub fn check_unique<'a>(agents: impl IntoIterator<Item = &'a AgentEntry>) -> Result<(), String> {
    let mut labels = std::collections::HashSet::new();
    let mut runs = std::collections::HashMap::new();
    for e in agents {
        if !labels.insert(&e.label) {
            return Err(format!("agents: {} is listed twice", e.label));
        }
        if let Some(other) = runs.insert((&e.spec, e.epsilon.to_bits()), &e.label) {
            return Err(format!(
                "agents: {} and {other} are the same agent",
                e.label
            ));
        }
    }
    Ok(())
}

/// Whether a training run of `config` writes a checkpoint named `name`.
pub fn trained_writes(config: &crate::train::TrainConfig, name: &str) -> bool {
    if let Some(k) = name.strip_prefix('e').and_then(|k| k.parse::<u32>().ok()) {
        return name == crate::train::epoch_name(k) && (1..=config.epsilon.periods).contains(&k);
    }
    if let Some(n) = name.strip_prefix("ep-").and_then(|n| n.parse::<u64>().ok()) {
        let every = config.checkpoint_every;
        return name == crate::train::periodic_name(n)
            && every > 0
            && n > 0
            && n.is_multiple_of(every)
            && n < config.episodes;
    }
    match name {
        "initial" | "final" => true,
        "best" => config.validation_rooms > 0,
        _ => false,
    }
}

/// One entry of the file's `agents`, expanded: a `trained:` name points
/// into `trained_run`'s checkpoints, and a glob in a path's last component
/// becomes every match.
pub fn expand_agent(written: &str, trained_run: &Path) -> Result<Vec<AgentEntry>, String> {
    let (a, epsilon) = split_epsilon(written)?;
    // The label keeps the file's spelling of ε, so that it reads as written.
    let suffix = written.strip_prefix(a).unwrap_or_default();
    let (path, label_prefix) = if let Some(name) = a.strip_prefix("trained:") {
        (trained_run.join("checkpoints").join(name), Some("trained:"))
    } else if let Some(p) = a.strip_prefix("dqn:") {
        (PathBuf::from(p), None)
    } else {
        return Ok(vec![AgentEntry {
            label: a.to_string(),
            spec: a.to_string(),
            epsilon,
        }]);
    };
    let file = path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    let label = |p: &Path| match label_prefix {
        Some(pre) => format!(
            "{pre}{}{suffix}",
            p.file_name()
                .map(|f| f.to_string_lossy())
                .unwrap_or_default()
        ),
        None => format!("dqn:{}{suffix}", p.display()),
    };
    if !file.contains(['*', '?']) {
        return Ok(vec![AgentEntry {
            label: label(&path),
            spec: format!("dqn:{}", path.display()),
            epsilon,
        }]);
    }
    // `e?` alone has the parent "", which cannot be listed.
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    // Only checkpoints: a run's `resume.state`, and the hidden sets an
    // interrupted write leaves, are not networks to evaluate.
    let is_checkpoint = |n: &str| {
        !n.starts_with('.')
            && (dir.join(n).join(crate::agent_spec::WEIGHTS_FILE).is_file()
                || (n.ends_with(".sweepnet") && dir.join(n).is_file()))
    };
    let mut found: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| format!("agents: {written:?}: cannot list {}: {e}", dir.display()))?
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| glob_match(&file, n) && is_checkpoint(n))
        .collect();
    found.sort_by(|x, y| natural_cmp(x, y));
    if found.is_empty() {
        return Err(format!(
            "agents: {written:?} matches no checkpoint in {}",
            dir.display()
        ));
    }
    Ok(found
        .into_iter()
        .map(|n| {
            let p = dir.join(n);
            AgentEntry {
                label: label(&p),
                spec: format!("dqn:{}", p.display()),
                epsilon,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checkpoints_a_training_run_writes_are_known_before_it() {
        let c = crate::train::TrainConfig {
            episodes: 3000,
            checkpoint_every: 1000,
            ..crate::train::TrainConfig::paper()
        };
        for yes in [
            "initial",
            "final",
            "best",
            "e1",
            "e5",
            "ep-0001000",
            "ep-0002000",
        ] {
            assert!(trained_writes(&c, yes), "{yes}");
        }
        // The last periodic one is `final`; e01 is not how epochs are named.
        for no in [
            "e0",
            "e6",
            "e01",
            "ep-0003000",
            "ep-1000",
            "ep-0001500",
            "latest",
        ] {
            assert!(!trained_writes(&c, no), "{no}");
        }
        let quiet = crate::train::TrainConfig {
            validation_rooms: 0,
            checkpoint_every: 0,
            ..c
        };
        assert!(!trained_writes(&quiet, "best") && !trained_writes(&quiet, "ep-0001000"));
    }

    fn labels(agents: &[AgentEntry]) -> Vec<&str> {
        agents.iter().map(|e| e.label.as_str()).collect()
    }

    /// The file's agents, expanded and checked as a campaign does.
    fn expand_agents(agents: &[String], trained_run: &Path) -> Result<Vec<AgentEntry>, String> {
        let mut out = Vec::new();
        for written in agents {
            out.extend(expand_agent(written, trained_run)?);
        }
        check_unique(&out)?;
        Ok(out)
    }

    #[test]
    fn globs_and_natural_order() {
        assert!(glob_match("e*", "e10") && glob_match("e?", "e1") && !glob_match("e?", "e10"));
        assert!(glob_match("*", "") && !glob_match("e*", "final"));
        for (p, n, m) in [
            ("*a*b", "xaxb", true),
            ("*a*b", "xaxbx", false),
            ("a*b*c", "abbbc", true),
            ("a**?", "ab", true),
            ("a*?", "a", false),
            ("?*e?", "ep-e1", true),
            ("", "", true),
            ("", "x", false),
        ] {
            assert_eq!(glob_match(p, n), m, "{p} against {n}");
        }
        // Many stars against a long name that almost matches: at once,
        // where backtracking over every split would take ages.
        let long = "a".repeat(400);
        assert!(!glob_match(&format!("{}b", "*a".repeat(12)), &long));
        let mut v = vec!["e10", "e2", "e1", "ep-0000100"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["e1", "e2", "e10", "ep-0000100"]);
    }

    #[test]
    fn expands_trained_checkpoints_and_refuses_empty_globs() {
        let dir = tempfile::tempdir().unwrap();
        let checkpoints = dir.path().join("checkpoints");
        for n in ["e1", "e2", "e10", "final", "ep-0001000", ".e3.old", "e4"] {
            std::fs::create_dir_all(checkpoints.join(n)).unwrap();
            if n != "e4" {
                std::fs::write(
                    checkpoints.join(n).join(crate::agent_spec::WEIGHTS_FILE),
                    b"",
                )
                .unwrap();
            }
        }
        std::fs::write(checkpoints.join("resume.state"), b"").unwrap();
        std::fs::write(checkpoints.join("e5.sweepnet"), b"").unwrap();
        // A hidden set, a directory without weights and the resume state
        // are not checkpoints; a weights file is.
        let got = expand_agents(&["trained:*".into()], dir.path()).unwrap();
        assert_eq!(
            labels(&got),
            [
                "trained:e1",
                "trained:e2",
                "trained:e5.sweepnet",
                "trained:e10",
                "trained:ep-0001000",
                "trained:final"
            ]
        );
        std::fs::remove_file(checkpoints.join("e5.sweepnet")).unwrap();
        let agents = ["roomba".into(), "trained:e?".into(), "trained:final".into()];
        let got = expand_agents(&agents, dir.path()).unwrap();
        assert_eq!(
            labels(&got),
            ["roomba", "trained:e1", "trained:e2", "trained:final"]
        );
        assert!(got[1].spec.ends_with("checkpoints/e1") && got[1].spec.starts_with("dqn:"));
        // `*` takes the periodic checkpoints too, in natural order.
        let got = expand_agents(&["trained:e*".into()], dir.path()).unwrap();
        assert_eq!(
            labels(&got),
            [
                "trained:e1",
                "trained:e2",
                "trained:e10",
                "trained:ep-0001000"
            ]
        );
        let e = expand_agents(&["trained:x*".into()], dir.path()).unwrap_err();
        assert!(e.contains("matches no checkpoint"), "{e}");
        let e = expand_agents(&["roomba".into(), "roomba".into()], dir.path()).unwrap_err();
        assert!(e.contains("listed twice"), "{e}");
    }

    #[test]
    fn an_epsilon_after_a_network_is_its_own_agent() {
        let dir = tempfile::tempdir().unwrap();
        for n in ["e1", "e2"] {
            let d = dir.path().join("checkpoints").join(n);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(crate::agent_spec::WEIGHTS_FILE), b"").unwrap();
        }
        let agents = [
            "trained:e?".into(),
            "trained:e?@0.05".into(),
            "dqn:/x@y/e1@0.5".into(),
            "dqn:/x@y/e2".into(),
        ];
        let got = expand_agents(&agents, dir.path()).unwrap();
        let seen: Vec<_> = got
            .iter()
            .map(|e| (e.label.as_str(), e.epsilon, e.spec.starts_with("dqn:")))
            .collect();
        assert_eq!(
            seen,
            [
                ("trained:e1", 0.0, true),
                ("trained:e2", 0.0, true),
                ("trained:e1@0.05", 0.05, true),
                ("trained:e2@0.05", 0.05, true),
                ("dqn:/x@y/e1@0.5", 0.5, true),
                ("dqn:/x@y/e2", 0.0, true),
            ]
        );
        assert_eq!(got[2].spec, got[0].spec, "the same checkpoint");
        assert_eq!(got[4].spec, "dqn:/x@y/e1");
        assert_eq!(got[5].spec, "dqn:/x@y/e2");
        for (bad, says) in [
            ("roomba@0.1", "dqn: and trained: agents only"),
            ("trained:e1@1.5", "must be in (0, 1]"),
            ("trained:e1@NaN", "must be in (0, 1]"),
            ("dqn:/x@y/e1@-0", "must be in (0, 1]"),
            ("trained:e1@0", "without @ the network is greedy"),
            ("trained:e1@", "after @ comes an ε"),
            ("trained:e?@x", "after @ comes an ε"),
        ] {
            let e = expand_agents(&[bad.into()], dir.path()).unwrap_err();
            assert!(e.contains(says) && e.contains(bad), "{e}");
        }
        let e = expand_agents(
            &["trained:e1@0.05".into(), "trained:e?@5e-2".into()],
            dir.path(),
        )
        .unwrap_err();
        assert!(e.contains("are the same agent"), "{e}");
        // Refused when the file is read, before any training.
        let f = dir.path().join("c.toml");
        std::fs::write(
            &f,
            "agents = [\"trained:e?@2\"]\nrooms = [\"generated:3@1\"]\n[train]\npreset = \"paper\"\n",
        )
        .unwrap();
        let e = Campaign::load(&f).unwrap_err().to_string();
        assert!(
            e.contains("c.toml") && e.contains("must be in (0, 1]"),
            "{e}"
        );
    }

    #[test]
    fn a_train_section_takes_a_configuration_file() {
        let nstep = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/train/paper-nstep3.toml");
        let spec: TrainSpec = toml::from_str(&format!(
            "episodes = 200\nconfig = {:?}\n",
            nstep.display().to_string()
        ))
        .unwrap();
        let c = spec.args(Path::new("/nonexistent")).resolve().unwrap();
        assert_eq!((c.n_steps, c.episodes, c.deterministic), (3, 200, true));
        // Without one, the preset as it is.
        let plain: TrainSpec = toml::from_str("episodes = 200\n").unwrap();
        assert_eq!(plain.args(Path::new("/x")).resolve().unwrap().n_steps, 1);
        assert!(!toml::to_string(&plain).unwrap().contains("config"));
    }

    #[test]
    fn the_shipped_campaigns_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/campaigns");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let c = Campaign::load(&path).unwrap_or_else(|e| panic!("{e}"));
                let untrained: Vec<String> = c
                    .agents
                    .iter()
                    .filter(|a| !a.starts_with("trained:"))
                    .cloned()
                    .collect();
                expand_agents(&untrained, Path::new("/nonexistent")).unwrap();
                n += 1;
            }
        }
        assert!(n >= 3, "found {n} campaign files in {}", dir.display());
    }

    #[test]
    fn files_are_checked_and_fingerprinted() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.toml");
        std::fs::write(&f, "agents = [\"roomba\"]\nrooms = [\"generated:3@1\"]\n").unwrap();
        let c = Campaign::load(&f).unwrap();
        assert_eq!((c.name.as_str(), c.max_steps, c.chunk), ("c", 1800, 100));
        let mut d = c.clone();
        d.reports = vec![Report::Csv];
        assert_eq!(c.fingerprint(), d.fingerprint());
        d.seed = 1;
        assert_ne!(c.fingerprint(), d.fingerprint());
        std::fs::write(
            &f,
            "agents = [\"trained:e1\"]\nrooms = [\"generated:3@1\"]\n",
        )
        .unwrap();
        let e = Campaign::load(&f).unwrap_err().to_string();
        assert!(e.contains("there is no [train]"), "{e}");
        std::fs::write(&f, "agents = [\"roomba\"]\nroom = [\"generated:3@1\"]\n").unwrap();
        let e = Campaign::load(&f).unwrap_err().to_string();
        assert!(e.contains("c.toml:2:1: unknown field `room`"), "{e}");
        // The same agents and rooms with `extra`.
        let with = |extra: &str| {
            std::fs::write(
                &f,
                format!("agents = [\"roomba\"]\nrooms = [\"generated:3@1\"]\n{extra}"),
            )
            .unwrap();
            Campaign::load(&f).map_err(|e| e.to_string())
        };
        let e = with("chunk = 0\n").unwrap_err();
        assert!(e.ends_with("chunk: must be at least 1"), "{e}");
        let e = with("max_steps = 1000000\ncurve_every = 1\n").unwrap_err();
        assert!(e.contains("gives 1000001 points"), "{e}");
        assert!(e.contains("make it at least 11"), "{e}");
        with("max_steps = 1000000\ncurve_every = 11\n").unwrap();
        let e = with("max_steps = 1000000\ncurve_every = 20\nchunk = 1000\n").unwrap_err();
        assert!(e.contains("make it at most 199"), "{e}");
        with("max_steps = 1000000\ncurve_every = 20\nchunk = 199\n").unwrap();
        // A bad [train] is named with its file before anything is written.
        let e = with("[train]\nepisodes = 0\n").unwrap_err();
        assert!(
            e.contains("c.toml: [train]: ") && e.contains("episodes"),
            "{e}"
        );
        let e = with("[train]\npreset = \"papr\"\n").unwrap_err();
        assert!(
            e.contains("c.toml: [train]: unknown preset \"papr\""),
            "{e}"
        );
        // The most steps a u32 holds: refused by name, not wrapped.
        let e = with("max_steps = 4294967295\ncurve_every = 1\n").unwrap_err();
        assert!(e.contains("max_steps: 4294967295, at most 1000000"), "{e}");
    }
}
