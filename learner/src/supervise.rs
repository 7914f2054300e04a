//! Actor processes started by `sweep train`: spawned from this executable,
//! restarted when one crashes, stopped when training ends.
//!
//! Each child's stdin is a pipe that the supervisor never writes: when it
//! closes (the supervisor is done, or the learner died), the actor stops on
//! its own, so no actor outlives its learner.

use std::io::{BufRead, Write};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Why the actors could not be kept running.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error("cannot find this program's binary to start actors from: {0}")]
    OwnBinary(std::io::Error),
    #[error("cannot start actor process {name} ({exe}): {source}")]
    Spawn {
        name: String,
        exe: String,
        source: std::io::Error,
    },
    #[error("actor process {name} keeps failing ({status}); giving up")]
    GaveUp {
        name: String,
        status: std::process::ExitStatus,
    },
}

/// How the actors are started.
#[derive(Debug, Clone)]
pub struct ActorCommand {
    pub learner: String,
    pub transport: &'static str,
    pub run_id: String,
    /// The learner's token, handed to each actor in its environment (never
    /// on its command line, where `ps` would show it).
    pub token: Option<Arc<str>>,
}

struct Slot {
    child: Option<Child>,
    /// Reads the child's stdout; ends when the child does.
    reader: Option<std::thread::JoinHandle<()>>,
    /// Restarts since the slot last ran for [`STEADY`].
    restarts: u32,
    started: Instant,
    /// When a check last saw it running: how long it ran at least (checks
    /// can be far apart while a checkpoint is written).
    seen_running: Instant,
}

impl Slot {
    fn join_reader(&mut self) {
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

/// The actor processes of one run.
pub struct Supervisor {
    command: ActorCommand,
    slots: Vec<Slot>,
    /// Session summaries the actors printed on stdout.
    sessions: Arc<Mutex<Vec<serde_json::Value>>>,
    pub restarts: u32,
    policy: Restarts,
}

impl std::fmt::Debug for Supervisor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Supervisor")
            .field("actors", &self.slots.len())
            .field("restarts", &self.restarts)
            .finish_non_exhaustive()
    }
}

/// The name the supervisor's actor `i` registers with (and is logged by).
pub fn actor_name(i: usize) -> String {
    format!("local-{i}")
}

/// How a crash-looping actor is restarted.
#[derive(Debug, Clone, Copy)]
struct Restarts {
    /// Allowed per actor in a row before the run gives up on it.
    max: u32,
    /// The wait before the k-th restart in a row is k of these (at most
    /// 10), so that a crash loop does not spin.
    step: Duration,
}

const RESTARTS: Restarts = Restarts {
    max: 20,
    step: Duration::from_millis(100),
};
/// An actor that ran this long before it exited was not crash-looping: its
/// count of restarts starts again (a days-long run may lose one now and then).
const STEADY: Duration = Duration::from_secs(60);

impl Supervisor {
    pub fn start(command: ActorCommand, n: usize) -> Result<Supervisor, SupervisorError> {
        Supervisor::start_with(command, n, RESTARTS)
    }

    fn start_with(
        command: ActorCommand,
        n: usize,
        policy: Restarts,
    ) -> Result<Supervisor, SupervisorError> {
        let mut s = Supervisor {
            command,
            slots: Vec::new(),
            sessions: Arc::default(),
            restarts: 0,
            policy,
        };
        for i in 0..n {
            let (child, reader) = s.spawn(i)?;
            s.slots.push(Slot {
                child: Some(child),
                reader: Some(reader),
                restarts: 0,
                started: Instant::now(),
                seen_running: Instant::now(),
            });
        }
        Ok(s)
    }

    fn spawn(&self, i: usize) -> Result<(Child, std::thread::JoinHandle<()>), SupervisorError> {
        let exe = own_binary().map_err(SupervisorError::OwnBinary)?;
        let c = &self.command;
        let mut command = Command::new(&exe);
        // Named as the command it is (in `ps`, and in its own usage lines),
        // not as the link it was started through.
        #[cfg(unix)]
        std::os::unix::process::CommandExt::arg0(&mut command, "sweep");
        let mut child = command
            .args([
                "actor",
                "--learner",
                &c.learner,
                "--transport",
                c.transport,
                "--run-id",
                &c.run_id,
                "--name",
                &actor_name(i),
                "--retry-for",
                "20",
                "--exit-with-stdin",
            ])
            .envs(
                c.token
                    .as_deref()
                    .map(|t| (actor::credentials::TOKEN_ENV, t.to_string())),
            )
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|source| SupervisorError::Spawn {
                name: actor_name(i),
                exe: exe.display().to_string(),
                source,
            })?;
        let stdout = child.stdout.take().expect("piped");
        let sessions = self.sessions.clone();
        let reader = std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                match serde_json::from_str::<serde_json::Value>(&line) {
                    Ok(v) => sessions.lock().unwrap_or_else(|e| e.into_inner()).push(v),
                    // Not print!: a closed stdout must not end the reading
                    // (the actor would block on a full pipe).
                    Err(_) => {
                        let _ = writeln!(std::io::stdout().lock(), "{line}");
                    }
                }
            }
        });
        tracing::info!(actor = %actor_name(i), pid = child.id(), "actor process started");
        Ok((child, reader))
    }

    /// Process ids of the running actors.
    pub fn pids(&self) -> Vec<u32> {
        self.slots
            .iter()
            .filter_map(|s| s.child.as_ref().map(Child::id))
            .collect()
    }

    /// Actors still running; reaps (without restarting) those that exited.
    pub fn running(&mut self) -> usize {
        let mut n = 0;
        for slot in &mut self.slots {
            if let Some(child) = slot.child.as_mut() {
                match child.try_wait() {
                    Ok(None) => n += 1,
                    _ => slot.child = None,
                }
            }
        }
        n
    }

    /// Restarts actors that exited; call it regularly while training.
    pub fn check(&mut self) -> Result<(), SupervisorError> {
        for i in 0..self.slots.len() {
            let exited = match self.slots[i].child.as_mut().map(Child::try_wait) {
                Some(Ok(Some(status))) => Some(status),
                Some(Ok(None)) => {
                    self.slots[i].seen_running = Instant::now();
                    None
                }
                _ => None,
            };
            let Some(status) = exited else { continue };
            let slot = &mut self.slots[i];
            if slot.seen_running.duration_since(slot.started) >= STEADY {
                slot.restarts = 0;
            }
            let name = actor_name(i);
            if slot.restarts >= self.policy.max {
                return Err(SupervisorError::GaveUp { name, status });
            }
            tracing::warn!(actor = %name, %status, "actor process exited; restarting it");
            slot.restarts += 1;
            self.restarts += 1;
            std::thread::sleep(self.policy.step * slot.restarts.min(10));
            slot.join_reader();
            let (child, reader) = self.spawn(i)?;
            self.slots[i].child = Some(child);
            self.slots[i].reader = Some(reader);
            self.slots[i].started = Instant::now();
            self.slots[i].seen_running = self.slots[i].started;
        }
        Ok(())
    }

    /// Waits up to `grace` for the actors to exit on their own (the run is
    /// over), then closes their stdin (they stop), then kills what is left.
    pub fn stop(&mut self, grace: Duration) {
        let deadline = Instant::now() + grace;
        while self.running() > 0 {
            let now = Instant::now();
            if now >= deadline {
                for slot in &mut self.slots {
                    if let Some(mut child) = slot.child.take() {
                        tracing::warn!(pid = child.id(), "actor did not stop; killing it");
                        let _ = child.kill();
                        let _ = child.wait();
                    }
                }
                break;
            }
            if now + grace / 2 >= deadline {
                // Closing an already closed stdin does nothing.
                self.ask_to_stop();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.slots.iter_mut().for_each(Slot::join_reader);
    }

    /// Closes every actor's stdin at once: they flush and stop.
    pub fn ask_to_stop(&mut self) {
        for slot in &mut self.slots {
            if let Some(child) = slot.child.as_mut() {
                drop(child.stdin.take());
            }
        }
    }

    pub fn sessions(&self) -> Vec<serde_json::Value> {
        self.sessions
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
}

/// The binary actors are started from: this very process's. On Linux the
/// kernel's link to its image, which still runs it after the file was
/// rebuilt or removed (the path `current_exe` gives then names nothing, or
/// another build), so a restarted actor is always of the learner's build.
fn own_binary() -> std::io::Result<std::path::PathBuf> {
    let proc = std::path::Path::new("/proc/self/exe");
    if cfg!(target_os = "linux") && proc.exists() {
        return Ok(proc.to_path_buf());
    }
    std::env::current_exe()
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.ask_to_stop();
        self.stop(Duration::from_secs(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_actor_that_keeps_failing_is_restarted_then_given_up_on() {
        // The actor is started from this very binary: a test binary, which
        // refuses the actor's arguments and exits at once, as a crash would.
        let command = ActorCommand {
            learner: "http://127.0.0.1:9".into(),
            transport: "grpc",
            run_id: "run".into(),
            token: None,
        };
        let policy = Restarts {
            max: 3,
            step: Duration::from_millis(1),
        };
        let mut s = Supervisor::start_with(command, 1, policy).unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        let e = loop {
            match s.check() {
                Ok(()) => assert!(Instant::now() < deadline, "never gave up"),
                Err(e) => break e.to_string(),
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(s.restarts, 3);
        assert!(
            e.starts_with("actor process local-0 keeps failing (exit status: "),
            "{e}"
        );
        assert!(e.ends_with("); giving up"), "{e}");
        assert_eq!(s.running(), 0);
    }
}
