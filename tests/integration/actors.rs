//! Actor processes feeding one learner over shared memory and gRPC: every
//! transition is accounted for, weights reach the actors, and training works.

use crate::{Reaped, coverage, metrics, of_kind as kind, path_str, start_server, sweep_ok, wait};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// Checks the learner's final accounting against what each actor says it
/// sent, and against what the trainer took in (the final checkpoint's
/// `env_steps`): nothing a correct actor sends is refused or lost.
pub(crate) fn every_transition_is_accounted_for(run: &Path, transport: &str, actors: usize) {
    let lines = metrics(run);
    let lines = &lines[..];
    let sessions = kind(lines, "actor_session");
    assert_eq!(
        sessions.len(),
        actors,
        "one session per actor: {sessions:?}"
    );
    let sent: BTreeMap<u64, u64> = sessions
        .iter()
        .map(|s| {
            assert_eq!(s["transport"], transport);
            assert_eq!(s["ended"], "run_over");
            (
                s["actor_id"].as_u64().unwrap(),
                s["sent_transitions"].as_u64().unwrap(),
            )
        })
        .collect();
    let last = kind(lines, "actors").pop().expect("an accounting line");
    let accounts = last["actors"].as_array().unwrap();
    assert_eq!(accounts.len(), actors);
    let mut inserted_total = 0;
    for a in accounts {
        let id = a["actor_id"].as_u64().unwrap();
        let received = a["received"].as_u64().unwrap();
        let inserted = a["inserted"].as_u64().unwrap();
        let dropped = a["dropped"].as_object().unwrap();
        for bad in ["malformed", "duplicate", "unknown_actor"] {
            assert!(!dropped.contains_key(bad), "actor {id}: {bad}: {a}");
        }
        let dropped: u64 = dropped.values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(received, sent[&id], "actor {id}: received vs sent");
        assert_eq!(inserted + dropped, received, "actor {id}: {a}");
        assert!(inserted > 0, "actor {id} contributed nothing: {a}");
        assert_eq!(a["transport"], transport);
        inserted_total += inserted;
    }
    // The trainer saw exactly the inserted transitions.
    let note: Value = serde_json::from_slice(
        &std::fs::read(run.join("checkpoints/final/checkpoint.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(Some(inserted_total), note["env_steps"].as_u64(), "{note}");
    assert!(note["updates"].as_u64().unwrap() > 0, "training happened");
}

fn three_actors(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    sweep_ok(&[
        "train",
        "--preset",
        "paper",
        "--episodes",
        "150",
        "--seed",
        "3",
        "--actors",
        "3",
        "--transport",
        transport,
        "--run-dir",
        path_str(&run),
    ]);
    every_transition_is_accounted_for(&run, transport, 3);
    let lines = metrics(&run);
    // Weight versions advance at the actors: later episodes ran newer weights.
    let versions: Vec<u64> = kind(&lines, "episode")
        .iter()
        .map(|e| e["weights_version"].as_u64().unwrap())
        .collect();
    assert_eq!(versions.len(), 150);
    assert!(versions[versions.len() - 1] > versions[0], "{versions:?}");
    // The run's best checkpoint on its validation rooms, on other rooms: a
    // 150-episode multi-process run's last network is sometimes a collapsed
    // one (a fresh-clone CI run here got 1 %), its best one is not.
    let rooms = "generated:40@4242";
    let before = coverage(&run.join("checkpoints/initial"), rooms);
    let after = coverage(&run.join("checkpoints/best"), rooms);
    eprintln!("{transport}: greedy coverage {before:.1} % -> {after:.1} %");
    assert!(
        after > before + 10.0,
        "greedy coverage {before:.1} % -> {after:.1} %"
    );
}

#[test]
fn three_actor_processes_over_shared_memory() {
    three_actors("shm");
}

#[test]
fn three_actor_processes_over_grpc() {
    three_actors("grpc");
}

#[test]
fn a_learner_and_an_actor_started_apart_train_together() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let exe = env!("CARGO_BIN_EXE_sweep-under-test");
    let (mut learner, addr) = start_server(
        Command::new(exe)
            .args(["learner", "--listen", "127.0.0.1:0"])
            .args(["--episodes", "16", "--seed", "4"])
            .args(["--run-dir", path_str(&run)])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null()),
    );
    let addr = addr.to_string();
    let url = format!("http://{addr}");
    // `sweep status` reads the learner's books over its Stats RPC.
    let books: Value =
        serde_json::from_str(&sweep_ok(&["status", "--once", "--json", &addr])).unwrap();
    assert_eq!(books["kind"], "actors", "{books}");
    assert_eq!(books["target_episodes"], 16, "{books}");
    assert_eq!(books["episode"], 0, "{books}");
    assert!(
        books["run_id"].as_str().is_some_and(|r| !r.is_empty()),
        "{books}"
    );
    // An actor that insists on settings the learner does not run is refused
    // and told why.
    let refused = Reaped::new(
        Command::new(exe)
            .args([
                "actor",
                "--learner",
                &url,
                "--envs",
                "3",
                "--retry-for",
                "60",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    )
    .output();
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("FailedPrecondition") && err.contains("envs 3 (learner: 8)"),
        "{err}"
    );
    let actor = Reaped::new(
        Command::new(exe)
            .args(["actor", "--learner", &url, "--retry-for", "60"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    // While it trains, the learner answers policy queries with live weights.
    let versions = crate::policy::versions_while(&addr, || learner.try_wait().unwrap().is_none());
    let actor = actor.output();
    eprintln!("served weights versions: {versions:?}");
    assert!(
        versions.windows(2).all(|w| w[0] <= w[1]) && versions.iter().any(|&v| v > 0),
        "weights versions seen: {versions:?}"
    );
    assert!(
        versions.first() < versions.last(),
        "the served weights did not move on: {versions:?}"
    );
    assert!(
        actor.status.success(),
        "{}",
        String::from_utf8_lossy(&actor.stderr)
    );
    let status = wait(&mut learner, Duration::from_secs(120));
    assert!(status.success());
    assert!(run.join("checkpoints/final/weights.sweepnet").exists());
    // Gone, it is said so, with its address.
    let gone = crate::sweep(&["status", "--once", &addr]);
    let err = String::from_utf8_lossy(&gone.stderr);
    assert_eq!(gone.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("cannot reach the learner at {addr}")),
        "{err}"
    );
    let lines = metrics(&run);
    assert_eq!(kind(&lines, "episode").len(), 16);
    // The actor's own summary matches the learner's count.
    let summary: Value = serde_json::from_str(
        String::from_utf8_lossy(&actor.stdout)
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    let last = kind(&lines, "actors").pop().unwrap();
    let account = last["actors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["actor_id"] == summary["actor_id"])
        .unwrap()
        .clone();
    assert_eq!(account["received"], summary["sent_transitions"]);
}
