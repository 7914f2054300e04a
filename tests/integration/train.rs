//! `sweep train` end to end: it learns, and a stopped run resumes exactly.

use crate::{coverage, eval_json, path_str, sweep_ok};
use std::path::Path;

#[test]
fn a_short_run_learns_to_cover() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    sweep_ok(&[
        "train",
        "--preset",
        "paper",
        "--episodes",
        "40",
        "--seed",
        "1",
        // Lock-step: with actor processes what is learnt depends on which
        // weights each acted with, that is on the machine's load, and a
        // learning claim must not (the actor tests cover the processes).
        "--deterministic",
        "--run-dir",
        path_str(&run),
    ]);
    for file in [
        "config.toml",
        "metrics.jsonl",
        "checkpoints/final/weights.sweepnet",
    ] {
        assert!(run.join(file).exists(), "{file}");
    }
    for k in 1..=5 {
        assert!(
            run.join(format!("checkpoints/e{k}/weights.safetensors"))
                .exists()
        );
        // Each epoch is taken at a trough: its last episode ran at ε 0.
        let note: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(run.join(format!("checkpoints/e{k}/checkpoint.json")))
                .unwrap(),
        )
        .unwrap();
        assert!(note["epsilon"].as_f64().unwrap() < 1e-9, "{note}");
    }
    let lines = crate::metrics(&run);
    assert_eq!(crate::of_kind(&lines, "episode").len(), 40);
    assert!(!crate::of_kind(&lines, "train").is_empty());
    // Rooms training never saw; the untrained network barely moves (0.5 %;
    // this run's last network covers 54 %).
    let rooms = "generated:40@4242";
    let before = coverage(&run.join("checkpoints/initial"), rooms);
    let after = coverage(&run.join("checkpoints/final"), rooms);
    assert!(
        after > before + 30.0,
        "greedy coverage {before:.1} % -> {after:.1} %"
    );
    // Every checkpoint was validated; `best` is the one that scored highest,
    // and re-evaluating it on its validation rooms gives its score.
    let validations = crate::of_kind(&lines, "validation");
    let names: Vec<&str> = validations
        .iter()
        .map(|v| v["checkpoint"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["initial", "e1", "e2", "e3", "e4", "e5", "final"]);
    let top = validations
        .iter()
        .map(|v| v["coverage"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    let note: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("checkpoints/best/checkpoint.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(note["validation_coverage"].as_f64(), Some(top), "{note}");
    let rooms = note["validation_rooms"].as_str().unwrap();
    let again = coverage(&run.join("checkpoints/best"), rooms);
    assert!((again - top * 100.0).abs() < 1e-6, "{again} vs {top}");
}

#[test]
fn a_stopped_deterministic_run_resumes_exactly() {
    resumes_exactly("paper", "");
}

#[test]
fn a_hybrid_run_with_priorities_n_steps_and_dueling_resumes_exactly() {
    resumes_exactly(
        "hybrid",
        "n_steps = 3\n[prioritized]\nalpha = 0.6\nbeta = 0.4\n[dqn]\ngamma = 0.9\n\
         learning_rate = 2e-4\nadam_epsilon = 1e-8\nhuber_delta = 1.0\ntarget_sync = 500\n\
         double = true\ndueling = true\n",
    );
}

/// A lock-step run of `preset` (with `extra` configuration) stopped after 10
/// of 24 episodes and resumed ends as the uninterrupted one: weights, the
/// best checkpoint, and every metrics line but the speeds.
fn resumes_exactly(preset: &str, extra: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (whole, parts) = (dir.path().join("whole"), dir.path().join("parts"));
    // A replay ring smaller than the run, so that it has wrapped when the
    // run stops: the resumed ring must keep every transition in its slot.
    let config = dir.path().join("small-replay.toml");
    std::fs::write(
        &config,
        // Metrics windows of 100 updates, so that one spans the stop.
        format!("replay_capacity = 5000\nlearning_starts = 1000\nlog_every = 100\n{extra}"),
    )
    .unwrap();
    let common = [
        "train",
        "--preset",
        preset,
        "--episodes",
        "24",
        "--seed",
        "5",
        "--deterministic",
        "--config",
        path_str(&config),
    ];
    sweep_ok(&[&common[..], &["--run-dir", path_str(&whole)]].concat());
    sweep_ok(
        &[
            &common[..],
            &["--run-dir", path_str(&parts), "--stop-after", "10"],
        ]
        .concat(),
    );
    assert!(!parts.join("checkpoints/final").exists(), "stopped early");
    // A second start without --resume refuses to overwrite the run.
    crate::sweep_fails(
        &[&common[..], &["--run-dir", path_str(&parts)]].concat(),
        64,
    );
    // A crash after a later best than the saved state knew: that best is
    // undone with the rest of what followed the state.
    let best = parts.join("checkpoints/best");
    std::fs::copy(
        parts.join("checkpoints/initial/weights.sweepnet"),
        best.join("weights.sweepnet"),
    )
    .unwrap();
    std::fs::write(
        best.join("checkpoint.json"),
        r#"{"name":"best","from":"e9","validation_coverage":0.99}"#,
    )
    .unwrap();
    sweep_ok(&["train", "--resume", "--run-dir", path_str(&parts)]);
    let file = |d: &Path, f: &str| std::fs::read(d.join("checkpoints").join(f)).unwrap();
    for f in [
        "final/weights.sweepnet",
        "best/weights.sweepnet",
        "best/checkpoint.json",
    ] {
        assert_eq!(file(&whole, f), file(&parts, f), "{f} differs");
    }
    let (a, b) = (crate::metrics(&whole), crate::metrics(&parts));
    let (episodes, resumed) = (crate::of_kind(&a, "episode"), crate::of_kind(&b, "episode"));
    assert_eq!(episodes.len(), 24);
    assert_eq!(episodes, resumed);
    let (checked, resumed) = (
        crate::of_kind(&a, "validation"),
        crate::of_kind(&b, "validation"),
    );
    assert!(checked.len() >= 3, "initial, troughs, final");
    assert_eq!(checked, resumed);
    // Training lines too, but for the speeds, which are the machine's.
    let learned = |lines: &[serde_json::Value]| -> Vec<serde_json::Value> {
        crate::of_kind(lines, "train")
            .into_iter()
            .map(|l| {
                let mut l = l.clone();
                let o = l.as_object_mut().unwrap();
                o.remove("updates_per_s");
                o.remove("env_steps_per_s");
                l
            })
            .collect()
    };
    let (trained, resumed) = (learned(&a), learned(&b));
    assert!(trained.len() >= 2, "a window spans the stop");
    assert_eq!(trained, resumed);
}

#[test]
fn the_hybrid_preset_learns_to_cover_like_the_planner() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("hybrid");
    sweep_ok(&[
        "train",
        "--preset",
        "hybrid",
        "--episodes",
        "300",
        "--seed",
        "1",
        "--run-dir",
        path_str(&run),
    ]);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("hint = \"planner\""), "{config}");
    // Rooms neither training nor validation used, in and out of distribution.
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    for rooms in ["generated:40@4242", "ood:20@4242"] {
        let initial = eval_json(
            &format!("dqn:{}", run.join("checkpoints/initial").display()),
            rooms,
        );
        let best = eval_json(
            &format!("dqn:{}", run.join("checkpoints/best").display()),
            rooms,
        );
        // The hint is in the untrained network's input, but it has not
        // learned to take it.
        assert!(f(&initial, "coverage_mean") < 20.0, "{rooms}: {initial}");
        assert!(f(&best, "coverage_mean") >= 95.0, "{rooms}: {best}");
    }
    // In distribution, this short run already meets the preset's targets.
    let rooms = "generated:40@4242";
    let best = eval_json(
        &format!("dqn:{}", run.join("checkpoints/best").display()),
        rooms,
    );
    let planner = eval_json("frontier", rooms);
    assert!(f(&best, "coverage_mean") >= 99.0, "{best}");
    assert!(f(&best, "complete_fraction") >= 0.95, "{best}");
    assert!(
        f(&best, "steps_mean") <= 1.3 * f(&planner, "steps_mean"),
        "{best} against {planner}"
    );
    assert!(
        f(&best, "collisions_mean") <= 1.1 * f(&planner, "collisions_mean"),
        "{best} against {planner}"
    );
}

#[test]
fn hybrid_actor_processes_take_the_layout_and_reward_from_the_learner() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("hybrid-grpc");
    let per = dir.path().join("per.toml");
    std::fs::write(&per, "[prioritized]\nalpha = 0.6\nbeta = 0.4\n").unwrap();
    // Asking for actors turns the lock-step preset into a multi-process run;
    // the actor learns the observation layout, the hint bonus and that it
    // computes initial priorities when it registers.
    sweep_ok(&[
        "train",
        "--config",
        path_str(&per),
        "--preset",
        "hybrid",
        "--episodes",
        "120",
        "--actors",
        "1",
        "--transport",
        "grpc",
        "--run-dir",
        path_str(&run),
    ]);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("deterministic = false"), "{config}");
    // The ingest checks (the reward's bound with the hint's bonus, the
    // actor's priorities) refuse none of a real actor's transitions.
    crate::actors::every_transition_is_accounted_for(&run, "grpc", 1);
    let lines = crate::metrics(&run);
    let episodes = crate::of_kind(&lines, "episode");
    assert_eq!(episodes.len(), 120);
    let windows = crate::of_kind(&lines, "train");
    assert!(!windows.is_empty());
    for w in &windows {
        assert_eq!(w["actor_prioritized"].as_f64(), Some(1.0), "{w}");
        assert!(w["initial_priority_mean"].as_f64().unwrap() > 0.0, "{w}");
    }
    // Only the bonus makes an episode's return exceed its new cells.
    assert!(
        episodes
            .iter()
            .any(|e| e["reward"].as_f64().unwrap() > e["coverage"].as_f64().unwrap() * 400.0),
        "no episode earned a hint bonus"
    );
    let rooms = "generated:20@4242";
    let before = coverage(&run.join("checkpoints/initial"), rooms);
    let after = coverage(&run.join("checkpoints/best"), rooms);
    assert!(after > before + 50.0, "{before:.1} % -> {after:.1} %");
    // Resuming the finished run says so, starts no actor and changes nothing
    // (it used to cut the metrics back to its last state and write them again).
    let files = [
        "metrics.jsonl",
        "checkpoints/resume.state",
        "checkpoints/final/weights.sweepnet",
    ];
    let read = |f: &str| std::fs::read(run.join(f)).unwrap();
    let before: Vec<Vec<u8>> = files.iter().map(|f| read(f)).collect();
    let out = crate::sweep(&["train", "--resume", "--run-dir", path_str(&run)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("already finished: 120 episodes"), "{err}");
    assert!(!err.contains("listening"), "{err}");
    for (f, was) in files.iter().zip(&before) {
        assert!(read(f) == *was, "{f} changed");
    }
    // Without `final` (written last, after its validation) it is not
    // finished: the resume writes it.
    std::fs::remove_dir_all(run.join("checkpoints/final")).unwrap();
    let out = crate::sweep(&["train", "--resume", "--run-dir", path_str(&run)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("trained 120 episodes"), "{err}");
    assert!(run.join("checkpoints/final/weights.sweepnet").exists());
}

#[test]
fn a_cnn_trained_by_actor_processes_learns_exports_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("cnn");
    // The hybrid preset's observation (four 9x9 planes and the hint) through
    // the CNN, its weights carried to an actor process over shared memory.
    sweep_ok(&[
        "train",
        "--preset",
        "hybrid",
        "--model",
        "cnn",
        "--episodes",
        "40",
        "--actors",
        "1",
        "--transport",
        "shm",
        "--run-dir",
        path_str(&run),
    ]);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("model = \"cnn\""), "{config}");
    let best = run.join("checkpoints/best");
    let st = std::fs::read(best.join("weights.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&st[8..8 + header_len]).unwrap();
    assert!(
        header.contains("\"conv1.weight\":{\"dtype\":\"F32\",\"shape\":[16,4,3,3]"),
        "{header}"
    );
    let rooms = "generated:20@4242";
    let before = coverage(&run.join("checkpoints/initial"), rooms);
    let after = coverage(&best, rooms);
    assert!(after > before + 50.0, "{before:.1} % -> {after:.1} %");
}

#[test]
fn a_resume_whose_configuration_no_longer_fits_the_saved_network_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    sweep_ok(&[
        "train",
        "--preset",
        "hybrid",
        "--episodes",
        "40",
        "--stop-after",
        "5",
        "--run-dir",
        path_str(&run),
    ]);
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    // Another observation, another kind of network, another replay: each
    // refused, saying what the state holds and what the file says.
    for (from, to, says) in [
        (
            "hint = \"planner\"",
            "hint = \"nearest\"",
            ["hint=planner", "hint=nearest"],
        ),
        (
            "model = \"mlp\"",
            "model = \"cnn\"",
            [
                "an MLP of 64 hidden units",
                "a CNN of 16 filters and 64 hidden units",
            ],
        ),
        (
            "dueling = false",
            "dueling = true",
            ["does not fit the configuration", "dqn.dueling"],
        ),
        (
            "replay_capacity = 500000",
            "replay_capacity = 400000",
            [
                "replay holds 500000 transitions",
                "replay_capacity = 400000",
            ],
        ),
    ] {
        assert!(text.contains(from), "{from}");
        std::fs::write(&config, text.replace(from, to)).unwrap();
        let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&run)], 65);
        assert!(
            err.contains("resume.state") && says.iter().all(|s| err.contains(s)),
            "{to}: {err}"
        );
    }
    // Nothing of the run was touched: the real configuration resumes.
    std::fs::write(&config, text).unwrap();
    sweep_ok(&["train", "--resume", "--run-dir", path_str(&run)]);
}

#[test]
fn a_diverged_run_stops_with_an_error_and_keeps_what_it_had() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("lr.toml");
    std::fs::write(
        &config,
        "learning_starts = 200\n[dqn]\nlearning_rate = 1e30\n",
    )
    .unwrap();
    let err = crate::sweep_fails(
        &[
            "train",
            "--preset",
            "paper",
            "--deterministic",
            "--episodes",
            "20",
            "--config",
            path_str(&config),
            "--run-dir",
            path_str(&run),
        ],
        1,
    );
    assert!(err.contains("training diverged at update"), "{err}");
    // What was written before it diverged still loads (a network that is not
    // finite is refused before it is written: the unit tests of `train`).
    let checkpoints = run.join("checkpoints");
    let mut loaded = 0;
    for entry in std::fs::read_dir(&checkpoints).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            eval_json(&format!("dqn:{}", path_str(&path)), "generated:2@1");
            loaded += 1;
        }
    }
    assert!(loaded >= 1, "the untrained network at least");
}

#[test]
fn resume_and_configuration_errors_exit_as_the_readme_says() {
    let dir = tempfile::tempdir().unwrap();
    // Bad arguments: 64.
    let err = crate::sweep_fails(&["train", "--resume"], 64);
    assert!(err.contains("--run-dir"), "{err}");
    // A file that cannot be read: 74, naming it.
    let missing = dir.path().join("no-such.toml");
    let err = crate::sweep_fails(&["train", "--config", path_str(&missing)], 74);
    assert!(err.contains("no-such.toml"), "{err}");
    // A directory that holds no run: 74, and left as it was (it kept a
    // run.lock before).
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&empty)], 74);
    assert!(err.contains("config.toml"), "{err}");
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0);
    // A run directory with its configuration but no saved state.
    let run = dir.path().join("run");
    std::fs::create_dir_all(run.join("checkpoints")).unwrap();
    sweep_ok(&[
        "train",
        "--episodes",
        "1",
        "--deterministic",
        "--run-dir",
        path_str(&run),
    ]);
    // The flags of a listening learner on a lock-step run, which listens for
    // no actor: refused before anything else is asked of them (a run beyond
    // loopback needs TLS) and before the run is touched.
    let metrics = std::fs::read(run.join("metrics.jsonl")).unwrap();
    let err = crate::sweep_fails(
        &[
            "train",
            "--resume",
            "--run-dir",
            path_str(&run),
            "--listen",
            "127.0.0.1:1",
        ],
        64,
    );
    assert!(
        err.contains("--listen: this run's actors are threads"),
        "{err}"
    );
    assert_eq!(std::fs::read(run.join("metrics.jsonl")).unwrap(), metrics);
    let err = crate::sweep_fails(
        &[
            "train",
            "--deterministic",
            "--dry-run",
            "--listen",
            "0.0.0.0:1",
        ],
        64,
    );
    assert!(
        err.contains("--listen: this run's actors are threads"),
        "{err}"
    );
    std::fs::remove_file(run.join("checkpoints/resume.state")).unwrap();
    let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&run)], 74);
    assert!(err.contains("resume.state"), "{err}");
    // A run directory whose path is a file: 74, naming it.
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"").unwrap();
    let err = crate::sweep_fails(&["train", "--run-dir", path_str(&file)], 74);
    assert!(
        err.contains(&format!(
            "a-file: cannot create the run directory ({} is a file)",
            file.display()
        )),
        "{err}"
    );
    // A busy port fails before the run is made (it used to leave a run that
    // only --resume would take); a run already there is said first.
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = busy.local_addr().unwrap().to_string();
    let on_busy_port = |dir: &Path, code| {
        crate::sweep_fails(
            &[
                "train",
                "--episodes",
                "1",
                "--listen",
                &port,
                "--run-dir",
                path_str(dir),
            ],
            code,
        )
    };
    let err = on_busy_port(&run, 64);
    assert!(err.contains("already holds a run"), "{err}");
    let fresh = dir.path().join("fresh");
    let err = on_busy_port(&fresh, 1);
    assert!(err.contains(&format!("cannot listen on {port}")), "{err}");
    assert!(!fresh.exists(), "the run was made");
}

#[test]
fn a_dry_run_checks_the_flags_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = sweep_ok(&[
        "learner",
        "--dry-run",
        "--episodes",
        "7",
        "--seed",
        "3",
        "--run-dir",
        path_str(&run),
    ]);
    // The configuration `sweep learner` would save, as it would save it.
    for line in [
        "episodes = 7",
        "seed = 3",
        "actors = 0",
        "transport = \"grpc\"",
    ] {
        assert!(out.lines().any(|l| l == line), "{line} in\n{out}");
    }
    assert!(!run.exists());
    let err = crate::sweep_fails(
        &[
            "learner",
            "--dry-run",
            "--episodes",
            "0",
            "--run-dir",
            path_str(&run),
        ],
        64,
    );
    assert!(err.contains("episodes must be at least 1"), "{err}");
    assert!(!run.exists());
}

#[test]
fn a_run_killed_while_it_started_starts_afresh() {
    let dir = tempfile::tempdir().unwrap();
    let train = |run: &Path, extra: &[&str]| {
        let mut args = vec!["train", "--preset", "paper", "--deterministic"];
        args.extend([
            "--episodes",
            "12",
            "--seed",
            "5",
            "--run-dir",
            path_str(run),
        ]);
        args.extend(extra);
        crate::sweep(&args)
    };
    let whole = dir.path().join("whole");
    assert!(train(&whole, &[]).status.success());
    // What a kill before the first saved state leaves: the configuration,
    // the metrics, the untrained network's checkpoints, a temporary file.
    let run = dir.path().join("run");
    assert!(train(&run, &["--stop-after", "0"]).status.success());
    std::fs::remove_file(run.join("checkpoints/resume.state")).unwrap();
    std::fs::write(run.join(".config.toml.tmp4242"), "half").unwrap();
    let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&run)], 74);
    assert!(
        err.contains(
            "no saved state to resume from: the run stopped before it saved its first one, and \
             nothing was trained; start it again without --resume"
        ),
        "{err}"
    );
    let again = train(&run, &[]);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{err}");
    assert!(err.contains("starting it afresh"), "{err}");
    assert!(!run.join(".config.toml.tmp4242").exists());
    let weights = |r: &Path| std::fs::read(r.join("checkpoints/final/weights.sweepnet")).unwrap();
    assert_eq!(
        weights(&run),
        weights(&whole),
        "the same run as one never stopped"
    );
    // One that trained is not started afresh, state or no state, nor with
    // its checkpoints pruned to what an untrained run has.
    std::fs::remove_file(run.join("checkpoints/resume.state")).unwrap();
    let refused = |run: &Path| {
        let before = crate::walk_bytes(run);
        let out = train(run, &[]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(64), "{err}");
        assert!(
            err.contains("already holds a run, which has no saved state to resume from"),
            "{err}"
        );
        assert_eq!(crate::walk_bytes(run), before, "the run was touched");
    };
    // Refused, it leaves even temporary files as they were.
    std::fs::write(run.join(".config.toml.tmp77"), "half").unwrap();
    std::fs::create_dir(run.join("checkpoints/.final.new77")).unwrap();
    refused(&run);
    std::fs::remove_file(run.join(".config.toml.tmp77")).unwrap();
    std::fs::remove_dir(run.join("checkpoints/.final.new77")).unwrap();
    for entry in std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .flatten()
    {
        if !["initial", "best"].contains(&entry.file_name().to_str().unwrap()) {
            std::fs::remove_dir_all(entry.path()).unwrap();
        }
    }
    // The metrics hold its episodes, whatever `best` came from.
    refused(&run);
    std::fs::remove_dir_all(run.join("checkpoints/best")).unwrap();
    refused(&run);
    // Nor with its episodes taken out of the metrics: its training windows
    // and later validations are still there.
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let kept: String = metrics
        .lines()
        .filter(|l| !l.contains("\"kind\":\"episode\""))
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(kept.contains("\"kind\":\"train\""), "{kept}");
    std::fs::write(run.join("metrics.jsonl"), kept).unwrap();
    refused(&run);
    // A state there that cannot be read is not called missing.
    std::fs::create_dir(run.join("checkpoints/resume.state")).unwrap();
    let out = crate::sweep(&["train", "--resume", "--run-dir", path_str(&run)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("resume.state: cannot read: "), "{err}");
    assert!(!out.status.success());
}

/// `sweep train 2>&1 | tee log` and Ctrl-C: the signal stops `tee` too, and
/// what the stopping run says then goes to a closed pipe. It is lost; the
/// run still saves its state and exits 0 (it used to panic, exit 101).
#[test]
fn a_stop_whose_stderr_has_gone_still_saves_and_exits_cleanly() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
        .args([
            "train",
            "--preset",
            "paper",
            "--episodes",
            "2000",
            "--run-dir",
        ])
        .arg(&run)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    while !line.contains("learner listening") {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "no listening line");
    }
    drop(err);
    crate::signal(child.id(), "-INT");
    let status = crate::wait(&mut child, std::time::Duration::from_secs(60));
    assert!(status.success(), "{status}");
    assert!(run.join("checkpoints/resume.state").exists());
}
