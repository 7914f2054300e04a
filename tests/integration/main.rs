//! Process-spanning tests: they run the real `sweep` binary.

mod actors;
mod campaign;
mod deploy;
mod eval;
mod faults;
mod learner_rpc;
mod pictures;
mod policy;
mod security;
mod train;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The longest any one process of these tests may run: one that hangs fails
/// its test (and is killed) rather than holding CI until its own limit.
pub const PROCESS_LIMIT: Duration = Duration::from_secs(300);

/// Every file under `dir` with its bytes: to show that a command left a
/// directory as it was.
pub fn walk_bytes(dir: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// Runs `sweep` with `args` and returns its output.
pub fn sweep(args: &[&str]) -> Output {
    let child = Command::new(env!("CARGO_BIN_EXE_sweep-under-test"))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sweep runs");
    Reaped::new(child).output()
}

/// Runs `sweep`, asserts success and returns stdout.
pub fn sweep_ok(args: &[&str]) -> String {
    let out = sweep(args);
    assert!(
        out.status.success(),
        "sweep {args:?} failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 output")
}

/// Runs `sweep`, asserts that it exits with `code` and returns its stderr.
pub fn sweep_fails(args: &[&str], code: i32) -> String {
    let out = sweep(args);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(code), "sweep {args:?}: {err}");
    err
}

/// Skips a test that cannot set itself up here for want of a capability (no
/// root for a network namespace or a tmpfs, no `ip` or openssl), saying so;
/// with `SWEEP_REQUIRE_ALL` set it fails instead, for a CI that has what
/// they need. Any other failure to set up (a broken script, a namespace left
/// behind) fails the test: only a missing capability may skip it.
pub fn skip_unless_required(what: &str, why: &str) {
    assert!(
        std::env::var_os("SWEEP_REQUIRE_ALL").is_none(),
        "SWEEP_REQUIRE_ALL is set, but {what}: {why}"
    );
    // The tools run with LC_ALL=C; their wording still varies in case.
    const MISSING: [&str; 8] = [
        "operation not permitted",
        "permission denied",
        "must be superuser",
        "only root",
        "no such file or directory",
        "is not installed",
        "operation not supported",
        "unknown device type",
    ];
    let lower = why.to_lowercase();
    assert!(
        MISSING.iter().any(|m| lower.contains(m)),
        "{what}, and not for want of a permission or a tool: {why}"
    );
    skipped(&format!("{what}: {why}"));
}

/// Says that a test skipped, on stderr (which the test harness shows only
/// for a failing test) and on a line of the file `SWEEP_SKIPPED` names, if
/// any, which `.ci/run` prints after the tests: a skip is never silent there.
pub fn skipped(why: &str) {
    eprintln!("SKIPPED: {why}");
    if let Some(file) = std::env::var_os("SWEEP_SKIPPED") {
        use std::io::Write;
        let line = format!(
            "{}: {}\n",
            std::thread::current().name().unwrap_or("?"),
            why.replace('\n', " ")
        );
        let appended = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&file)
            .and_then(|mut f| f.write_all(line.as_bytes()));
        if let Err(e) = appended {
            panic!("SWEEP_SKIPPED={}: {e}", Path::new(&file).display());
        }
    }
}

/// The summary `sweep eval --format json` prints for `agent` on `rooms`.
pub fn eval_json(agent: &str, rooms: &str) -> serde_json::Value {
    let out = sweep_ok(&[
        "eval", "--agent", agent, "--rooms", rooms, "--format", "json",
    ]);
    serde_json::from_str(&out).unwrap()
}

/// Greedy mean coverage (%) of the checkpoint in `checkpoint` on `rooms`.
pub fn coverage(checkpoint: &Path, rooms: &str) -> f64 {
    let agent = format!("dqn:{}", checkpoint.display());
    eval_json(&agent, rooms)["coverage_mean"].as_f64().unwrap()
}

pub fn path_str(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temp path")
}

/// The lines of a finished run's `metrics.jsonl`.
pub fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The lines of one kind (`episode`, `actors`, `actor_session`, …).
pub fn of_kind<'a>(lines: &'a [serde_json::Value], k: &str) -> Vec<&'a serde_json::Value> {
    lines.iter().filter(|v| v["kind"] == k).collect()
}

/// Starts `cmd`, a server told to `--listen` on port 0, and returns it with
/// the address it says it bound (an unspecified host as loopback). The
/// kernel picks the port as the server binds it, so no other test can take
/// it in between, as it could one picked beforehand and bound later.
pub fn start_server(cmd: &mut Command) -> (Reaped, std::net::SocketAddr) {
    let (child, addr, _) = start_server_saying(cmd);
    (child, addr)
}

/// As [`start_server`], and what the server wrote on stderr before it said
/// where it listens.
pub fn start_server_saying(cmd: &mut Command) -> (Reaped, std::net::SocketAddr, String) {
    use std::io::BufRead;
    let mut child = Reaped::new(
        cmd.stderr(Stdio::piped())
            .spawn()
            .expect("the server starts"),
    );
    let err = child.stderr.take().expect("stderr is piped");
    let (tx, rx) = std::sync::mpsc::channel();
    // Reads to the end, whatever the bytes: a server that cannot write its
    // stderr would fail.
    std::thread::spawn(move || {
        let mut tx = Some(tx);
        let mut before = Vec::new();
        let mut reader = std::io::BufReader::new(err);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match reader.read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
            let line = String::from_utf8_lossy(&buf);
            let line = line.trim_end();
            let Some(t) = &tx else { continue };
            match bound_addr(line) {
                Some(addr) => {
                    let _ = t.send(Ok((addr, before.join("\n"))));
                    tx = None;
                }
                None if before.len() < 64 => before.push(line.to_string()),
                None => {}
            }
        }
        if let Some(t) = tx {
            let _ = t.send(Err(before.join("\n")));
        }
    });
    match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(Ok((mut addr, said))) => {
            if addr.ip().is_unspecified() {
                addr.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
            }
            (child, addr, said)
        }
        Ok(Err(said)) => panic!("the server exited before it listened:\n{said}"),
        Err(_) => panic!("the server did not say where it listens within 60 s"),
    }
}

/// The address in a server's "learner listening on ADDR (run …)" or
/// "serving … on ADDR" line.
fn bound_addr(line: &str) -> Option<std::net::SocketAddr> {
    let rest = if let Some(r) = line.strip_prefix("learner listening on ") {
        r
    } else if line.starts_with("serving ") {
        line.rsplit_once(" on ")?.1
    } else {
        return None;
    };
    rest.split_whitespace().next()?.parse().ok()
}

/// A free port below the ephemeral range, for a server that is killed and
/// started again on the same port: meanwhile no other test's server on port
/// 0 (the kernel picks from the ephemeral range) can take it.
pub fn stable_port() -> u16 {
    static NEXT: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
    let base = 20_000 + (std::process::id() % 500) as u16 * 16;
    loop {
        let port = base + NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % 8000;
        if std::net::TcpListener::bind(("0.0.0.0", port)).is_ok() {
            return port;
        }
    }
}

/// Sends `signal` (`-INT`, `-TERM`, `-9`) to process `pid`.
pub fn signal(pid: u32, signal: &str) {
    let sent = Command::new("kill")
        .args([signal, &pid.to_string()])
        .status()
        .expect("kill runs");
    assert!(sent.success(), "kill {signal} {pid}");
}

/// Waits until process `pid` catches SIGINT (its handler is installed), so
/// that a signal sent next is the program's to handle.
pub fn catches_sigint(pid: u32) {
    let start = Instant::now();
    loop {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
        let caught = status
            .lines()
            .find_map(|l| l.strip_prefix("SigCgt:"))
            .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
            .unwrap_or(0);
        // SIGINT is signal 2: bit 1.
        if caught & 2 != 0 {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "process {pid} does not catch SIGINT"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits for `child` to exit, killing it (and failing) after `limit`.
pub fn wait(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("process {} did not finish in {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A child process that is killed when the test lets go of it, so a failing
/// assertion does not leave servers running.
#[derive(Debug)]
pub struct Reaped(Option<std::process::Child>);

impl Reaped {
    pub fn new(child: std::process::Child) -> Reaped {
        Reaped(Some(child))
    }

    /// Waits at most [`PROCESS_LIMIT`] for the child to exit on its own
    /// (killing it and failing after that), and collects its output.
    pub fn output(mut self) -> Output {
        use std::io::Read;
        fn drain<R: Read + Send + 'static>(pipe: Option<R>) -> std::thread::JoinHandle<Vec<u8>> {
            std::thread::spawn(move || {
                let mut bytes = Vec::new();
                if let Some(mut p) = pipe {
                    let _ = p.read_to_end(&mut bytes);
                }
                bytes
            })
        }
        let child = self.0.as_mut().expect("the child is held until now");
        // Read as it runs: a child that fills a pipe would never exit.
        let (out, err) = (drain(child.stdout.take()), drain(child.stderr.take()));
        let status = wait(child, PROCESS_LIMIT);
        self.0 = None;
        Output {
            status,
            stdout: out.join().unwrap(),
            stderr: err.join().unwrap(),
        }
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(child) = self.0.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl std::ops::Deref for Reaped {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        self.0.as_ref().expect("the child is held until output()")
    }
}

impl std::ops::DerefMut for Reaped {
    fn deref_mut(&mut self) -> &mut Self::Target {
        self.0.as_mut().expect("the child is held until output()")
    }
}
