//! The container's learner entrypoint (`deploy/docker/learner-entrypoint.sh`),
//! run as the image runs it, with this build's `sweep` first on `PATH`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::{path_str, signal, start_server_saying, wait};

struct Image {
    dir: tempfile::TempDir,
    path: String,
}

impl Image {
    fn new() -> Image {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("bin");
        std::fs::create_dir(&bin).unwrap();
        std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_sweep-under-test"), bin.join("sweep"))
            .unwrap();
        std::fs::write(
            dir.path().join("train.toml"),
            "preset = \"paper\"\nepisodes = 50\n",
        )
        .unwrap();
        let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
        Image { dir, path }
    }

    fn run_dir(&self) -> PathBuf {
        self.dir.path().join("run")
    }

    fn entrypoint(&self, flags: &[&str]) -> Command {
        let script =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/docker/learner-entrypoint.sh");
        let mut cmd = Command::new("sh");
        cmd.arg(script)
            .arg(self.run_dir())
            .arg(self.dir.path().join("train.toml"))
            .args(flags)
            .env("PATH", &self.path)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null());
        cmd
    }

    /// Starts the entrypoint, waits until what it started listens, stops it
    /// as Kubernetes would (SIGTERM), and returns what it said before it
    /// listened.
    fn serves(&self) -> String {
        let (mut child, _, said) =
            start_server_saying(&mut self.entrypoint(&["--listen", "127.0.0.1:0"]));
        // `exec`: the process listening is the entrypoint's own.
        signal(child.id(), "-TERM");
        let status = wait(&mut child, Duration::from_secs(30));
        assert!(status.success(), "{status}: {said}");
        said
    }

    fn asides(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(self.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("run.unresumable-"))
            .collect();
        v.sort();
        v
    }
}

#[test]
fn the_learner_entrypoint_starts_resumes_sets_aside_or_serves() {
    // The image has util-linux's flock, which the entrypoint's lock check needs.
    if let Err(e) = Command::new("flock").arg("--version").output() {
        crate::skip_unless_required("no flock(1) here", &e.to_string());
        return;
    }
    let image = Image::new();
    let run = image.run_dir();
    let state = run.join("checkpoints/resume.state");

    // Nothing there: a new run, which saves its state when it is stopped.
    image.serves();
    assert!(state.exists());

    // A state: the run continues (a fresh start would refuse the directory).
    let said = image.serves();
    assert!(!said.contains("moving it"), "{said}");
    assert!(image.asides().is_empty());

    // A run with no state to resume from, and flags the new run refuses: it
    // stays where it is.
    std::fs::remove_file(&state).unwrap();
    let out = image
        .entrypoint(&["--listen", "0.0.0.0:0"])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{err}");
    assert!(
        err.contains("--listen 0.0.0.0:0 is not a loopback address"),
        "{err}"
    );
    assert!(run.join("config.toml").exists() && image.asides().is_empty());

    // Nor while another learner holds it.
    let lock = std::fs::File::open(run.join("run.lock")).unwrap();
    lock.try_lock().unwrap();
    let out = image
        .entrypoint(&["--listen", "127.0.0.1:0"])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(75), "{err}");
    assert!(err.contains("is in use by another learner"), "{err}");
    drop(lock);
    assert!(run.join("config.toml").exists() && image.asides().is_empty());

    // Then it is moved aside, kept, and the run starts again.
    let said = image.serves();
    let asides = image.asides();
    assert_eq!(asides.len(), 1, "{asides:?}");
    assert!(
        said.contains(&format!(
            "moving it to {}",
            path_str(&image.dir.path().join(&asides[0]))
        )),
        "{said}"
    );
    assert!(
        image
            .dir
            .path()
            .join(&asides[0])
            .join("config.toml")
            .exists()
    );
    assert!(state.exists());

    // A finished run: its final policy is served, on the same flags.
    crate::policy::write_bouncer(&run.join("checkpoints/final"), 1);
    let said = image.serves();
    assert!(
        said.contains("is finished; serving checkpoints/final"),
        "{said}"
    );
    assert_eq!(image.asides().len(), 1);
}
