//! `sweep campaign` end to end: a campaign that trains, then evaluates;
//! interrupted with SIGINT and started again, it ends with the results of an
//! uninterrupted run (ε-greedy agents included), and a lost journal tail is
//! redone, not more.

use crate::{path_str, wait};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const CAMPAIGN: &str = r#"
name = "resume"
agents = ["roomba", "trained:e?", "trained:e?@0.05", "frontier"]
rooms = ["generated:30@7"]
chunk = 10

[train]
episodes = 100
seed = 3
"#;

fn campaign(file: &Path, out: &Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
        .args(["campaign", path_str(file), "--out", path_str(out)])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(file: &Path, out: &Path) {
    let o = campaign(file, out).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The summary, bytes and all: what differs between runs (wall time, run
/// count) is in `meta.json` only.
fn results(out: &Path) -> String {
    read(&out.join("summary.json"))
}

#[test]
fn an_interrupted_campaign_resumes_to_the_same_results() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("resume.toml");
    std::fs::write(&file, CAMPAIGN).unwrap();
    let (whole, parts) = (dir.path().join("whole"), dir.path().join("parts"));
    finish(&file, &whole);
    let csv = read(&whole.join("results.csv"));
    // roomba, trained:e1 … e5, the same at ε 0.05, frontier: 12 agents on 30 rooms.
    assert_eq!(csv.lines().count(), 1 + 12 * 30);
    let report = read(&whole.join("report.md"));
    for agent in [
        "| roomba |",
        "| trained:e1 |",
        "| trained:e5 |",
        "| trained:e5@0.05 |",
        "| frontier |",
    ] {
        assert!(report.contains(agent), "{agent} missing:\n{report}");
    }
    assert!(report.contains("Paired against `roomba`"));
    for f in [
        "coverage-1.svg",
        "collisions-1.svg",
        "coverage-over-time-1.svg",
        "training/coverage.svg",
    ] {
        assert!(whole.join("plots").join(f).exists(), "{f}");
    }

    // SIGINT while it trains.
    let mut child = campaign(&file, &parts);
    let metrics = parts.join("train/metrics.jsonl");
    let start = Instant::now();
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.matches("\"kind\":\"episode\"").count())
        < 10
    {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "training did not start"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before the signal"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    crate::signal(child.id(), "-INT");
    let status = wait(&mut child, Duration::from_secs(60));
    assert_eq!(status.code(), Some(130), "interrupted, and says so");
    // One way to continue, the campaign's (not `sweep train --resume`).
    let mut said = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut said).unwrap();
    assert!(said.contains("run the same command again"), "{said}");
    assert!(!said.contains("train --resume"), "{said}");
    assert!(!parts.join("results.csv").exists());
    finish(&file, &parts);
    assert_eq!(read(&parts.join("results.csv")), csv);
    assert_eq!(results(&parts), results(&whole));
    let meta: serde_json::Value = serde_json::from_str(&read(&parts.join("meta.json"))).unwrap();
    assert_eq!(meta["runs"], 2);

    // A crash that lost the journal's last two chunks: only those run again.
    let journal = whole.join("journal.jsonl");
    let lines: Vec<String> = read(&journal).lines().map(String::from).collect();
    std::fs::write(&journal, lines[..lines.len() - 2].join("\n") + "\n").unwrap();
    std::fs::remove_file(whole.join("results.csv")).unwrap();
    finish(&file, &whole);
    assert_eq!(read(&whole.join("results.csv")), csv);
    let meta: serde_json::Value = serde_json::from_str(&read(&whole.join("meta.json"))).unwrap();
    assert_eq!(meta["episodes_this_run"], 20);

    // A line that parses but is not what the campaign runs (hand-edited or
    // damaged) is refused by its line, and nothing is rewritten.
    let whole_journal = read(&journal);
    let lines: Vec<String> = whole_journal.lines().map(String::from).collect();
    for (field, value, says) in [
        ("chunk", serde_json::json!(999), "chunk 999 of"),
        ("curve", serde_json::json!([0.5]), "a curve of 1 points"),
    ] {
        let mut damaged = lines.clone();
        let mut chunk: serde_json::Value = serde_json::from_str(&damaged[2]).unwrap();
        chunk[field] = value;
        damaged[2] = chunk.to_string();
        std::fs::write(&journal, damaged.join("\n") + "\n").unwrap();
        let o = campaign(&file, &whole).wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(65), "{err}");
        assert!(
            err.contains("journal.jsonl:3: ") && err.contains(says),
            "{err}"
        );
        assert_eq!(read(&whole.join("results.csv")), csv);
    }
    std::fs::write(&journal, &whole_journal).unwrap();

    // Another campaign into the same directory is refused, and harms nothing.
    std::fs::write(&file, CAMPAIGN.replace("seed = 3", "seed = 4")).unwrap();
    let o = campaign(&file, &whole).wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(65));
    assert!(String::from_utf8_lossy(&o.stderr).contains("another campaign"));
    assert_eq!(read(&whole.join("results.csv")), csv);
}

#[test]
fn the_bench_suite_measures_every_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = crate::sweep_ok(&[
        "bench-suite",
        // Long enough that a loaded machine still finishes calls of 4096
        // observations inside each window.
        "--seconds",
        "0.2",
        "--out",
        path_str(dir.path()),
    ]);
    let v: serde_json::Value = serde_json::from_str(&read(&dir.path().join("perf.json"))).unwrap();
    assert_eq!(v["seconds"].as_f64(), Some(0.2), "{v}");
    let figures = v["figures"].as_array().unwrap();
    assert_eq!(figures.len(), 10, "{out}");
    for f in figures {
        let value = f["value"].as_f64().unwrap();
        assert!(value.is_finite() && value > 0.0, "{f}");
        assert!(out.contains(f["name"].as_str().unwrap()), "{out}");
    }
}

/// The first SIGINT lets the figure being measured finish (and one straight
/// after it, as a script forwarding Ctrl-C to its group sends, counts as the
/// same); a second one later quits at once, for a figure that would take long.
#[test]
fn a_second_signal_quits_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut suite = crate::Reaped::new(
        Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
            .args(["bench-suite", "--seconds", "120", "--out"])
            .arg(dir.path())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    crate::catches_sigint(suite.id());
    crate::signal(suite.id(), "-INT");
    crate::signal(suite.id(), "-TERM");
    // Well past the second (from when the handler ran) within which a
    // repeat counts as the same signal, also on a loaded machine.
    std::thread::sleep(Duration::from_millis(2500));
    assert!(
        suite.try_wait().unwrap().is_none(),
        "the first signal waits for the figure (of 120 s) to end"
    );
    crate::signal(suite.id(), "-INT");
    let status = wait(&mut suite, Duration::from_secs(20));
    assert_eq!(status.code(), Some(130));
}
