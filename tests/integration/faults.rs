//! Faults with real processes: an actor killed mid-stream, a learner killed
//! and resumed, the link between them cut and restored, a run directory that
//! cannot be written or a disk that fills.

use crate::{Reaped, metrics, of_kind, path_str, wait};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_sweep-under-test")
}

/// Episodes logged so far by a running learner (a last line may be half-written).
fn episodes_logged(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains("\"kind\":\"episode\""))
        .count()
}

/// Waits until `ready` holds, or panics saying `what` after `limit`.
fn wait_until(what: &str, limit: Duration, mut ready: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ready() {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Fields of /proc/PID/stat after the command name (field 3 onwards).
fn proc_stat(pid: u32) -> Option<Vec<String>> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &s[s.rfind(')')? + 2..];
    Some(after.split_whitespace().map(String::from).collect())
}

/// The processes whose parent is `pid`.
fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(child) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else {
            continue;
        };
        if proc_stat(child).is_some_and(|f| f[1] == pid.to_string()) {
            out.push(child);
        }
    }
    out
}

/// CPU time (user and system) that `pid` has used, in clock ticks.
fn cpu_ticks(pid: u32) -> u64 {
    let f = proc_stat(pid).expect("the process is alive");
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

fn kill9(pid: u32) {
    crate::signal(pid, "-9");
}

/// Each account's numbers add up, nothing was malformed or counted twice,
/// and sessions that ended normally were received in full.
fn accounts_add_up(lines: &[Value]) -> Vec<Value> {
    let last = of_kind(lines, "actors")
        .pop()
        .expect("an accounting line")
        .clone();
    let accounts = last["actors"].as_array().unwrap().clone();
    for a in &accounts {
        let dropped = a["dropped"].as_object().unwrap();
        let dropped_n: u64 = dropped.values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(
            a["inserted"].as_u64().unwrap() + dropped_n,
            a["received"].as_u64().unwrap(),
            "{a}"
        );
        for bad in ["malformed", "duplicate", "unknown_actor"] {
            assert!(!dropped.contains_key(bad), "{bad}: {a}");
        }
    }
    let received: BTreeMap<u64, u64> = accounts
        .iter()
        .map(|a| {
            (
                a["actor_id"].as_u64().unwrap(),
                a["received"].as_u64().unwrap(),
            )
        })
        .collect();
    for s in of_kind(lines, "actor_session") {
        if s["ended"] == "run_over" {
            let id = s["actor_id"].as_u64().unwrap();
            assert_eq!(
                Some(&s["sent_transitions"].as_u64().unwrap()),
                received.get(&id),
                "{s}"
            );
        }
    }
    accounts
}

/// Every episode index from 0 to `n` - 1 is logged exactly once.
fn episodes_once(lines: &[Value], n: u64) {
    let seen: Vec<u64> = of_kind(lines, "episode")
        .iter()
        .map(|e| e["episode"].as_u64().unwrap())
        .collect();
    let unique: BTreeSet<u64> = seen.iter().copied().collect();
    assert_eq!(seen.len() as u64, n, "episodes logged");
    assert_eq!(unique, (0..n).collect(), "each episode once");
}

/// That a resumed run went on from its saved state rather than from the
/// start: the file's first `at_least` episodes are still the lines written
/// before the kill (`at_kill`), and the update count of its `train` lines
/// only grows, past the kept ones' (a run begun again would count from 0).
fn continued(at_kill: &str, run: &Path, at_least: usize) {
    let after = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let kept = at_kill
        .lines()
        .zip(after.lines())
        .take_while(|(a, b)| a == b)
        .count();
    let lines = metrics(run);
    let kept_episodes = of_kind(&lines[..kept], "episode").len();
    assert!(
        kept_episodes >= at_least,
        "{kept_episodes} episodes kept from before the kill"
    );
    let updates = |ls: &[Value]| -> Vec<u64> {
        of_kind(ls, "train")
            .iter()
            .map(|t| t["updates"].as_u64().unwrap())
            .collect()
    };
    let (before, resumed) = (updates(&lines[..kept]), updates(&lines[kept..]));
    assert!(!before.is_empty(), "no training before the kill");
    let all: Vec<u64> = before.iter().chain(&resumed).copied().collect();
    assert!(
        !resumed.is_empty() && all.windows(2).all(|w| w[0] < w[1]),
        "updates before the kill {before:?}, then from {:?}",
        &resumed[..resumed.len().min(4)]
    );
}

/// The run's iceoryx2 prefix and root, as the learner names them.
fn shm_names(run_id: &str) -> (String, PathBuf) {
    let root = actor::shm::root_for(run_id);
    (
        actor::shm::prefix_for(run_id),
        PathBuf::from(root.trim_end_matches('/')),
    )
}

fn shm_files(prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect()
}

/// While a run is on: its shared memory and its iceoryx2 root are this
/// user's alone (the learner's log names the run).
fn shared_memory_is_private(log: &str) {
    use std::os::unix::fs::PermissionsExt;
    let run_id = log
        .split("(run ")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .expect("the learner names its run");
    let (prefix, root) = shm_names(run_id);
    let files = shm_files(&prefix);
    assert!(!files.is_empty(), "no shared memory under {prefix}");
    let user = root.parent().unwrap().to_path_buf();
    for f in files.iter().chain([&root, &user]) {
        let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        assert_eq!(
            mode & 0o077,
            0,
            "{} is open to others: {mode:o}",
            f.display()
        );
    }
}

fn actor_killed_mid_stream(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let log = dir.path().join("learner.log");
    let mut learner = Reaped::new(
        Command::new(exe())
            .args(["train", "--episodes", "120", "--seed", "6", "--actors", "2"])
            .args(["--transport", transport, "--run-dir", path_str(&run)])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    wait_until("episodes logged", Duration::from_secs(90), || {
        episodes_logged(&run) >= 8
    });
    let actors = children(learner.id());
    assert_eq!(actors.len(), 2, "two actor processes: {actors:?}");
    // Started from /proc/self/exe, they are named as pgrep looks for them.
    for a in &actors {
        let comm = std::fs::read_to_string(format!("/proc/{a}/comm")).unwrap();
        assert_eq!(comm.trim_end(), "sweep", "actor {a}");
    }
    if transport == "shm" {
        shared_memory_is_private(&std::fs::read_to_string(&log).unwrap());
    }
    kill9(actors[0]);
    let status = wait(&mut learner, Duration::from_secs(240));
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "{err}");
    assert!(err.contains("actor process exited; restarting it"), "{err}");
    let lines = metrics(&run);
    episodes_once(&lines, 120);
    let accounts = accounts_add_up(&lines);
    assert_eq!(accounts.len(), 3, "two actors and the restarted one");
    // The killed one too: over shared memory it never sent its last record.
    for a in &accounts {
        assert_eq!(a["connected"], false, "{a}");
    }
    let sessions = of_kind(&lines, "actor_session");
    assert_eq!(
        sessions.len(),
        2,
        "the killed actor said nothing: {sessions:?}"
    );
    if transport == "shm" {
        // What the killed actor left in shared memory is gone with the run.
        let (prefix, root) = shm_names(sessions[0]["run_id"].as_str().unwrap());
        let left = shm_files(&prefix);
        assert!(left.is_empty(), "left in /dev/shm: {left:?}");
        assert!(!root.exists(), "{} is left", root.display());
    }
}

#[test]
fn an_actor_killed_over_shared_memory_is_restarted_and_nothing_is_counted_twice() {
    actor_killed_mid_stream("shm");
}

#[test]
fn an_actor_killed_over_grpc_is_restarted_and_nothing_is_counted_twice() {
    actor_killed_mid_stream("grpc");
}

/// The episodes a resume state was saved after: the u64 after its magic
/// `SWEEPRUN` and version (the state is replaced whole, never seen in part).
fn state_episodes(state: &Path) -> Option<u64> {
    use std::io::Read;
    let mut head = [0u8; 20];
    std::fs::File::open(state)
        .ok()?
        .read_exact(&mut head)
        .ok()?;
    Some(u64::from_le_bytes(head[12..20].try_into().unwrap()))
}

/// Waits for the run's first periodic resume state (a fresh run saves one
/// at episode 0 too), then kills the learner with SIGKILL; returns the
/// state's path.
fn kill_at_the_first_periodic_state(run: &Path, learner: &mut Reaped) -> PathBuf {
    let state = run.join("checkpoints/resume.state");
    wait_until(
        "the first periodic resume state",
        Duration::from_secs(120),
        || state_episodes(&state).is_some_and(|e| e > 0),
    );
    kill9(learner.id());
    let _ = learner.wait();
    state
}

fn actor_sessions(out: &Output) -> Vec<Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == "actor_session")
        .collect()
}

#[test]
fn a_killed_learner_resumes_from_its_last_checkpoint_and_the_actor_rejoins() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("train.toml");
    std::fs::write(&config, "episodes = 90\nseed = 7\ncheckpoint_every = 15\n").unwrap();
    let addr = format!("127.0.0.1:{}", crate::stable_port());
    let learner = |extra: &[&str]| {
        Reaped::new(
            Command::new(exe())
                .args(["learner", "--listen", &addr, "--run-dir", path_str(&run)])
                .args(extra)
                .env("RUST_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let mut first = learner(&["--config", path_str(&config)]);
    let mut actor = Reaped::new(
        Command::new(exe())
            .args(["actor", "--learner", &format!("http://{addr}")])
            .args(["--retry-for", "120"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    kill_at_the_first_periodic_state(&run, &mut first);
    assert!(episodes_logged(&run) >= 15);
    let at_kill = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();

    // Without a learner the actor waits, backing off: alive, and not spinning.
    std::thread::sleep(Duration::from_millis(500));
    let before = cpu_ticks(actor.id());
    std::thread::sleep(Duration::from_secs(3));
    if actor.try_wait().unwrap().is_some() {
        let out = actor.output();
        panic!(
            "the actor gave up: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let used = cpu_ticks(actor.id()) - before;
    assert!(
        used < 50,
        "the waiting actor used {used} ticks of CPU in 3 s"
    );

    let mut second = learner(&["--resume"]);
    let status = wait(&mut second, Duration::from_secs(240));
    assert!(status.success());
    let out = actor.output();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sessions = actor_sessions(&out);
    let ends: Vec<&str> = sessions
        .iter()
        .map(|s| s["ended"].as_str().unwrap())
        .collect();
    assert_eq!(ends.first(), Some(&"lost"), "{sessions:?}");
    assert_eq!(ends.last(), Some(&"run_over"), "{sessions:?}");
    let lines = metrics(&run);
    // Episodes logged after the checkpoint were dropped, then run again.
    episodes_once(&lines, 90);
    continued(&at_kill, &run, 15);
    assert!(run.join("checkpoints/final/weights.sweepnet").exists());
}

#[test]
fn a_stop_held_up_by_a_frozen_actor_has_saved_its_state_already() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut learner = Reaped::new(
        Command::new(exe())
            .args(["train", "--preset", "paper", "--episodes", "100000"])
            .args(["--actors", "1", "--run-dir", path_str(&run)])
            .env("RUST_LOG", "error")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let err = learner.stderr.take().unwrap();
    let (tx, said) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    wait_until("training", Duration::from_secs(120), || {
        episodes_logged(&run) >= 20
    });
    let actors = children(learner.id());
    assert_eq!(actors.len(), 1, "{actors:?}");
    // Killed however the test ends: a stopped process outlives its learner.
    struct Frozen(u32);
    impl Drop for Frozen {
        fn drop(&mut self) {
            let _ = Command::new("kill")
                .args(["-9", &self.0.to_string()])
                .status();
        }
    }
    let frozen = Frozen(actors[0]);
    crate::signal(actors[0], "-STOP");
    crate::signal(learner.id(), "-INT");
    let waiting = loop {
        match said.recv_timeout(Duration::from_secs(30)) {
            Ok(line) if line.starts_with("waiting for the actors to stop") => break line,
            Ok(_) => {}
            Err(e) => panic!("no word of the wait: {e}"),
        }
    };
    assert!(waiting.contains("the state is saved"), "{waiting}");
    let saved = state_episodes(&run.join("checkpoints/resume.state")).unwrap();
    assert!(saved >= 20, "saved after {saved} episodes");
    // The second signal quits at once, and what the first saved stands.
    crate::signal(learner.id(), "-INT");
    let status = wait(&mut learner, Duration::from_secs(10));
    assert_eq!(status.code(), Some(130));
    drop(frozen);
    let out = crate::sweep(&[
        "train",
        "--resume",
        "--run-dir",
        path_str(&run),
        "--stop-after",
        &(saved + 1).to_string(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("undone part"), "{err}");
    let resumed = state_episodes(&run.join("checkpoints/resume.state")).unwrap();
    assert!(resumed > saved, "{saved} -> {resumed}");
}

#[test]
fn a_killed_run_with_its_actor_thread_resumes_from_its_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("train.toml");
    // Eight environments on the thread; short episodes, so that the test is
    // quick, and far more of them than it waits for; training and its
    // lines from early on, so that the state saved at episode 16 has some.
    std::fs::write(
        &config,
        "episodes = 100000\nseed = 7\nenvs = 8\nmax_steps = 60\ncheckpoint_every = 16\n\
         replay_capacity = 20000\nvalidation_rooms = 0\nlearning_starts = 128\nlog_every = 4\n",
    )
    .unwrap();
    let mut first = Reaped::new(
        Command::new(exe())
            .args(["train", "--transport", "thread", "--actors", "1"])
            .args(["--config", path_str(&config), "--run-dir", path_str(&run)])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // While it trains, a second process on the run is refused and touches
    // nothing (the lines kept at the resume below are checked).
    wait_until("the run's first state", Duration::from_secs(60), || {
        run.join("checkpoints/resume.state").exists()
    });
    let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&run)], 75);
    assert!(
        err.contains("another process is training this run"),
        "{err}"
    );
    let state = kill_at_the_first_periodic_state(&run, &mut first);
    let saved = std::fs::read(&state).unwrap();
    let at_kill = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    // The periodic state held a stand-in for the thread's environments, so
    // the resume was refused ("does not fit the configuration").
    let out = crate::sweep(&[
        "train",
        "--resume",
        "--run-dir",
        path_str(&run),
        "--stop-after",
        "200",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_ne!(
        std::fs::read(&state).unwrap(),
        saved,
        "saved again at the stop"
    );
    let lines = metrics(&run);
    let n = of_kind(&lines, "episode").len() as u64;
    assert!(n >= 200, "{n} episodes");
    // Episodes logged after the checkpoint were dropped, then run again.
    episodes_once(&lines, n);
    continued(&at_kill, &run, 16);
}

/// A network namespace joined to this one by a veth pair; removed on drop.
struct Netns {
    name: String,
    host_if: String,
    host_ip: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .env("LC_ALL", "C")
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Netns {
    fn create() -> Result<Netns, String> {
        let tag = std::process::id() % 10_000;
        let net = std::process::id() % 200 + 20;
        let ns = Netns {
            name: format!("sweep-test-{tag}"),
            host_if: format!("swh{tag}"),
            host_ip: format!("10.231.{net}.1"),
        };
        let peer = format!("swa{tag}");
        let actor_ip = format!("10.231.{net}.2/30");
        // `ns` is dropped on any failure below, removing what was made.
        ip(&["netns", "add", &ns.name])?;
        ip(&[
            "link",
            "add",
            &ns.host_if,
            "type",
            "veth",
            "peer",
            "name",
            &peer,
        ])?;
        ip(&["link", "set", &peer, "netns", &ns.name])?;
        ip(&[
            "addr",
            "add",
            &format!("{}/30", ns.host_ip),
            "dev",
            &ns.host_if,
        ])?;
        ip(&["link", "set", &ns.host_if, "up"])?;
        ip(&[
            "netns", "exec", &ns.name, "ip", "addr", "add", &actor_ip, "dev", &peer,
        ])?;
        ip(&["netns", "exec", &ns.name, "ip", "link", "set", &peer, "up"])?;
        ip(&["netns", "exec", &ns.name, "ip", "link", "set", "lo", "up"])?;
        Ok(ns)
    }

    fn link(&self, up: bool) {
        ip(&["link", "set", &self.host_if, if up { "up" } else { "down" }]).unwrap();
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["link", "del", &self.host_if]);
        let _ = ip(&["netns", "del", &self.name]);
    }
}

#[test]
fn actors_in_their_own_network_namespace_reconnect_after_the_link_comes_back() {
    let ns = match Netns::create() {
        Ok(ns) => ns,
        Err(why) => {
            crate::skip_unless_required("cannot create a network namespace here", &why);
            return;
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let addr = format!("{}:{}", ns.host_ip, crate::stable_port());
    let mut learner = Reaped::new(
        Command::new(exe())
            .args(["learner", "--listen", &addr, "--insecure"])
            .args([
                "--episodes",
                "60",
                "--seed",
                "8",
                "--run-dir",
                path_str(&run),
            ])
            .env("RUST_LOG", "error")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let actor = Reaped::new(
        Command::new("ip")
            .args(["netns", "exec", &ns.name, exe(), "actor"])
            .args(["--learner", &format!("http://{addr}"), "--retry-for", "120"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    wait_until(
        "episodes over the veth link",
        Duration::from_secs(90),
        || episodes_logged(&run) >= 3,
    );
    ns.link(false);
    let cut_at = episodes_logged(&run);
    // Longer than the actor's keepalive (5 s ping, 5 s timeout).
    std::thread::sleep(Duration::from_secs(14));
    assert!(
        episodes_logged(&run) <= cut_at + 8,
        "episodes kept arriving with the link down (only those in flight may)"
    );
    ns.link(true);
    let status = wait(&mut learner, Duration::from_secs(240));
    assert!(status.success());
    let out = actor.output();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ends: Vec<String> = actor_sessions(&out)
        .iter()
        .map(|s| s["ended"].as_str().unwrap().to_string())
        .collect();
    assert!(ends.len() >= 2 && ends[0] == "lost", "{ends:?}");
    assert_eq!(
        ends.last().map(String::as_str),
        Some("run_over"),
        "{ends:?}"
    );
    let lines = metrics(&run);
    episodes_once(&lines, 60);
    accounts_add_up(&lines);
}

#[test]
fn a_run_directory_that_cannot_be_created_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let run = file.join("run");
    let err = crate::sweep_fails(
        &[
            "train",
            "--episodes",
            "4",
            "--transport",
            "thread",
            "--actors",
            "1",
            "--run-dir",
            path_str(&run),
        ],
        74,
    );
    assert!(
        err.contains(&format!(
            "{}: cannot create the run directory",
            run.display()
        )),
        "{err}"
    );
}

/// A small tmpfs mounted for the test; unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: PathBuf, size: &str) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(&at).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .env("LC_ALL", "C")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={size}"),
                "tmpfs",
                path_str(&at),
            ])
            .output()
            .map_err(|e| format!("mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(Tmpfs(at))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_stops_training_with_a_clear_error_and_earlier_checkpoints_intact() {
    let dir = tempfile::tempdir().unwrap();
    // Room for the configuration, the metrics and the small checkpoints, but
    // not for the resume state (the replay buffer) at the periodic checkpoint.
    let disk = match Tmpfs::mount(dir.path().join("disk"), "1m") {
        Ok(d) => d,
        Err(why) => {
            crate::skip_unless_required("cannot mount a small tmpfs here", &why);
            return;
        }
    };
    let config = dir.path().join("train.toml");
    // Trains with `settings` in `run` (with actors as threads: `how`), and
    // returns what it said as it failed.
    let fails = |settings: &str, run: &Path, how: &[&str]| {
        std::fs::write(&config, settings).unwrap();
        let mut args = vec!["train"];
        args.extend(how);
        args.extend(["--config", path_str(&config), "--run-dir", path_str(run)]);
        crate::sweep_fails(&args, 74)
    };
    let threads = ["--transport", "thread", "--actors", "1"];
    let run = disk.0.join("run");
    let err = fails(
        "episodes = 40\nseed = 9\ncheckpoint_every = 10\nreplay_capacity = 50000\n",
        &run,
        &threads,
    );
    assert!(err.contains("No space left on device"), "{err}");
    assert!(
        err.contains(&path_str(&run).to_string()),
        "names the file: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // What the failure costs (the state is due after episode 10, saved
    // where the environments under way have finished theirs).
    assert!(
        err.contains(
            "episodes was not saved: --resume would go on from the last one saved, after 0 \
             episodes"
        ),
        "{err}"
    );
    // The checkpoints written before the disk filled still load and act.
    for name in ["initial", "ep-0000010"] {
        let ckpt = run.join("checkpoints").join(name);
        let table = crate::sweep_ok(&[
            "eval",
            "--agent",
            &format!("dqn:{}", ckpt.display()),
            "--rooms",
            "generated:2@1",
        ]);
        assert!(table.contains("coverage"), "{table}");
    }
    // No half-written temporary files are left behind.
    let stray: Vec<_> = walk(&run)
        .into_iter()
        .filter(|p| p.file_name().unwrap().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
    // A run whose last state does not fit still writes its trained network
    // (the state holds the replay; the network is small).
    let run = disk.0.join("run2");
    let err = fails(
        "episodes = 20\nseed = 9\ncheckpoint_every = 1000\nreplay_capacity = 50000\n",
        &run,
        &threads,
    );
    assert!(
        err.contains("episodes was not saved") && err.contains("No space left on device"),
        "{err}"
    );
    assert!(
        err.contains("the trained network is written to ")
            && err.contains("run2/checkpoints/final; the run's state is not:"),
        "{err}"
    );
    let table = crate::sweep_ok(&[
        "eval",
        "--agent",
        &format!("dqn:{}", run.join("checkpoints/final").display()),
        "--rooms",
        "generated:2@1",
    ]);
    assert!(table.contains("coverage"), "{table}");
    // A checkpoint that does not fit mid-run: the error says what a resume
    // goes back to, as for a state.
    let small = Tmpfs::mount(dir.path().join("small"), "400k").unwrap();
    let run = small.0.join("run");
    let err = fails("episodes = 300\nseed = 9\n", &run, &["--deterministic"]);
    assert!(
        err.contains("--resume would go on from the last") && err.contains("after 0 episodes"),
        "{err}"
    );
    assert!(err.contains("No space left on device"), "{err}");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn a_corrupted_checkpoint_or_resume_state_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    crate::sweep_ok(&[
        "train",
        "--episodes",
        "3",
        "--deterministic",
        "--stop-after",
        "2",
        "--run-dir",
        path_str(&run),
    ]);
    let flip = |p: &Path| {
        let mut b = std::fs::read(p).unwrap();
        let at = b.len() / 2;
        b[at] ^= 0x10;
        std::fs::write(p, b).unwrap();
    };
    let weights = run.join("checkpoints/initial/weights.sweepnet");
    flip(&weights);
    let err = crate::sweep_fails(
        &[
            "eval",
            "--agent",
            &format!("dqn:{}", weights.display()),
            "--rooms",
            "generated:2@1",
        ],
        65,
    );
    assert!(
        err.contains(&format!(
            "{}: corrupted weights: checksum",
            weights.display()
        )),
        "{err}"
    );
    assert_eq!(err.matches("checksum").count(), 1, "said once: {err}");
    let state = run.join("checkpoints/resume.state");
    let before = std::fs::read(run.join("metrics.jsonl")).unwrap();
    flip(&state);
    let err = crate::sweep_fails(&["train", "--resume", "--run-dir", path_str(&run)], 65);
    assert!(
        err.contains(&format!("{}: the run state is damaged", state.display())),
        "{err}"
    );
    assert_eq!(
        std::fs::read(run.join("metrics.jsonl")).unwrap(),
        before,
        "a refused resume changes nothing"
    );
}

#[test]
fn a_learner_stopped_with_actors_from_elsewhere_stops_and_they_wait_to_rejoin() {
    for transport in ["grpc", "shm"] {
        stop_with_an_outside_actor(transport);
    }
}

/// SIGINT to `sweep learner` while an actor it did not start streams over
/// `transport`: the learner saves its state and exits at once (the actor's
/// streams no longer hold its servers open), and the actor, never told that
/// the run is over, waits to rejoin; SIGINT stops it too, even while it waits.
fn stop_with_an_outside_actor(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let quiet = |args: &[&str]| {
        let mut cmd = Command::new(exe());
        cmd.args(args)
            .args(["--transport", transport])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null());
        cmd
    };
    let (mut learner, addr) = crate::start_server(&mut quiet(&[
        "learner",
        "--listen",
        "127.0.0.1:0",
        "--run-dir",
        path_str(&run),
        "--episodes",
        "100000",
    ]));
    let url = format!("http://{addr}");
    let mut actor = Reaped::new(
        quiet(&["actor", "--learner", &url, "--retry-for", "120"])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_until("training", Duration::from_secs(60), || {
        episodes_logged(&run) >= 5
    });
    let int = |pid: u32| crate::signal(pid, "-INT");
    int(learner.id());
    let asked = Instant::now();
    let status = wait(&mut learner, Duration::from_secs(30));
    assert!(
        status.success(),
        "{transport}: stopped, saving its state: {status}"
    );
    // Not after its drain (10 s) for an actor that never says goodbye.
    assert!(
        asked.elapsed() < Duration::from_secs(9),
        "{transport}: stopped {:?} after the signal",
        asked.elapsed()
    );
    assert!(run.join("checkpoints/resume.state").exists(), "{transport}");
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        actor.try_wait().unwrap().is_none(),
        "{transport}: the actor waits to rejoin"
    );
    int(actor.id());
    let status = wait(&mut actor, Duration::from_secs(20));
    assert!(status.success(), "{transport}: {status}");
}
