//! The run directory: its files' names, its lock, what a killed process left
//! in it, and what a start or a resume reads from it besides the state.

use super::*;

pub const CONFIG_FILE: &str = "config.toml";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const RESUME_FILE: &str = "resume.state";
pub const LOCK_FILE: &str = "run.lock";

/// Another process is training in the run directory.
#[derive(Debug, thiserror::Error)]
#[error(
    "{dir}: another process is training this run ({LOCK_FILE} is locked); wait for it to end, \
     or choose another --run-dir"
)]
pub struct RunBusy {
    pub dir: String,
}

/// What resuming a run that has trained all its episodes and written its
/// final checkpoint says, having changed nothing.
#[derive(Debug, thiserror::Error)]
#[error(
    "the run is already finished: {episodes} episodes ({updates} updates); checkpoints in {}",
    checkpoints.display()
)]
pub struct Finished {
    pub(super) episodes: u64,
    pub(super) updates: u64,
    pub(super) checkpoints: PathBuf,
}

/// Removes what a killed process of this run left half-written in
/// `checkpoints/` (`.NAME.tmpPID` files, `.NAME.newPID` directories; the
/// resume state's can be as large as the replay): with the run locked, no
/// other process is writing them.
pub(super) fn remove_stale_temporaries(checkpoints: &Path) {
    remove_stale(checkpoints, crate::atomic::is_temporary);
}

/// Temporary files of a `config.toml` written in `dir` by a process that
/// died mid-write: only the run's own (the directory may be the user's).
pub(super) fn remove_stale_config_temporaries(dir: &Path) {
    remove_stale(dir, |name| {
        name.starts_with(".config.toml.tmp") && crate::atomic::is_temporary(name)
    });
}

/// Removes the entries of `dir` whose names `stale` picks.
fn remove_stale(dir: &Path, stale: impl Fn(&str) -> bool) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        if !stale(&e.file_name().to_string_lossy()) {
            continue;
        }
        let path = e.path();
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match removed {
            Ok(()) => tracing::info!(path = %path.display(), "removed a half-written file"),
            Err(why) => tracing::warn!(path = %path.display(), %why, "cannot remove"),
        }
    }
}

/// Whether the run in `dir` stopped (was killed) before it saved its first
/// state, as its start leaves it: no resume state, no checkpoint but the
/// untrained network's (`initial`, and `best` from it), and no episode in
/// its metrics. Nothing was trained, so it may start afresh; anything else
/// there (a state deleted by hand, pruned checkpoints) is a run's.
pub(super) fn never_saved(dir: &Path) -> bool {
    let checkpoints = dir.join("checkpoints");
    if checkpoints.join(RESUME_FILE).exists() {
        return false;
    }
    let Ok(entries) = std::fs::read_dir(&checkpoints) else {
        return false;
    };
    let untrained = |name: &str| {
        let note = std::fs::read(checkpoints.join(name).join("checkpoint.json"));
        note.ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|n| n["episode"] == 0 && (name == "initial" || n["from"] == "initial"))
    };
    let only_untrained = entries.flatten().all(|e| {
        let name = e.file_name();
        let name = name.to_string_lossy();
        crate::atomic::is_temporary(&name)
            || ((name == "initial" || name == "best") && untrained(&name))
    });
    if !only_untrained {
        return false;
    }
    // What a start writes there before its first state: the untrained
    // network's validation line (a kill may cut it short). Anything more is
    // a run's; and a run's metrics are not read whole.
    let metrics = match shared::bounded_read::read(&dir.join(METRICS_FILE), 64 << 10) {
        Ok(m) => m,
        Err(e) => return e.kind() == std::io::ErrorKind::NotFound,
    };
    let initial = |line: &[u8]| {
        serde_json::from_slice::<serde_json::Value>(line)
            .is_ok_and(|v| v["kind"] == "validation" && v["checkpoint"] == "initial")
    };
    match metrics.iter().rposition(|&b| b == b'\n') {
        Some(end) => {
            metrics[end + 1..].is_empty() && metrics[..end].split(|&b| b == b'\n').all(initial)
        }
        // Nothing, or the first line cut short.
        None => true,
    }
}

/// Locks `dir` for this process's run, until the file is dropped: two
/// learners in one directory would truncate each other's metrics and
/// overwrite each other's states and checkpoints.
pub fn lock_run_dir(dir: &Path) -> anyhow::Result<std::fs::File> {
    std::fs::create_dir_all(dir).with_context(|| {
        // "File exists" alone does not say which: the path or one above it.
        let file = dir
            .ancestors()
            .find(|a| a.is_file())
            .map(|f| format!(" ({} is a file)", f.display()))
            .unwrap_or_default();
        format!("{}: cannot create the run directory{file}", dir.display())
    })?;
    let path = dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("{}: cannot open", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(RunBusy {
            dir: dir.display().to_string(),
        }
        .into()),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("{}: cannot lock", path.display()))
        }
    }
}

/// The checkpoints in `dir` written after `episodes` episodes (by their
/// notes), in natural order; `best` is the state's own, restored.
pub(super) fn checkpoints_after(dir: &Path, episodes: u64) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut later: Vec<String> = entries
        .flatten()
        .filter_map(|e| {
            // Hidden ones are set aside or half-written, not the run's.
            let name = e
                .file_name()
                .into_string()
                .ok()
                .filter(|n| !n.starts_with('.'))?;
            let note = std::fs::read(e.path().join("checkpoint.json")).ok()?;
            let at =
                serde_json::from_slice::<serde_json::Value>(&note).ok()?["episode"].as_u64()?;
            (name != "best" && at > episodes).then_some(name)
        })
        .collect();
    later.sort_by(|a, b| crate::campaign::spec::natural_cmp(a, b));
    later
}

/// A run's `checkpoints/best` as its files hold it, if they can be read
/// (resuming the state of an earlier build, which kept no copy).
pub(super) fn best_from_dir(dir: &Path) -> Option<Best> {
    let best = dir.join("checkpoints/best");
    let note = std::fs::read_to_string(best.join("checkpoint.json")).ok()?;
    let coverage =
        serde_json::from_str::<serde_json::Value>(&note).ok()?["validation_coverage"].as_f64()?;
    let weights = std::fs::read(best.join(WEIGHTS_FILE)).ok()?;
    // A damaged one would go into the next resume state, and refuse it.
    decode(&weights).ok()?;
    Some(Best {
        coverage,
        weights,
        note,
    })
}

/// Writes `checkpoints/best` back as the resume state at `state` saw it.
pub(super) fn restore_best(dir: &Path, best: &Best, state: &Path) -> anyhow::Result<()> {
    let damaged = |what: &str| StateError::Damaged {
        path: state.display().to_string(),
        what: format!("best checkpoint: {what}"),
    };
    let (header, net) = decode(&best.weights).map_err(|e| damaged(&e.to_string()))?;
    let note: serde_json::Value =
        serde_json::from_str(&best.note).map_err(|e| damaged(&e.to_string()))?;
    write_checkpoint(
        &dir.join("checkpoints/best"),
        &net,
        header.layout,
        header.version,
        &note,
    )
    .map(drop)
}

/// `BASE/PRESET`, or the first of `BASE/PRESET-2`, `-3`, … that holds no run:
/// a run without `--run-dir` never collides with an earlier one.
pub(super) fn fresh_run_dir(base: &Path, preset: &str) -> PathBuf {
    let taken = |d: &Path| d.join(CONFIG_FILE).exists();
    let first = base.join(preset);
    if !taken(&first) {
        return first;
    }
    (2..)
        .map(|n| base.join(format!("{preset}-{n}")))
        .find(|d| !taken(d))
        .expect("some number is free")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_locked_run_loses_what_killed_processes_left_half_written() {
        let base = tempfile::tempdir().unwrap();
        let cp = base.path().join("checkpoints");
        for d in [".e1.new45", ".e2.old", "e1"] {
            std::fs::create_dir_all(cp.join(d)).unwrap();
            std::fs::write(cp.join(d).join("weights.sweepnet"), "w").unwrap();
        }
        for f in [".resume.state.tmp123", ".x.tmp", ".hidden", "resume.state"] {
            std::fs::write(cp.join(f), "s").unwrap();
        }
        let _lock = lock_run_dir(base.path()).unwrap();
        remove_stale_temporaries(&cp);
        let mut left: Vec<String> = std::fs::read_dir(&cp)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, [".e2.old", ".hidden", ".x.tmp", "e1", "resume.state"]);
    }

    #[test]
    fn a_run_directory_is_trained_by_one_process_at_a_time() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("runs/a");
        let held = lock_run_dir(&dir).unwrap();
        // A lock is held per open file, so a second open here is refused as
        // another process's would be.
        let e = lock_run_dir(&dir).unwrap_err();
        let busy = e.downcast_ref::<RunBusy>().expect("busy");
        assert_eq!(busy.dir, dir.display().to_string());
        assert!(e.to_string().contains("run.lock is locked"), "{e}");
        drop(held);
        lock_run_dir(&dir).unwrap();
    }

    #[test]
    fn runs_without_a_run_dir_do_not_collide() {
        let base = tempfile::tempdir().unwrap();
        let b = base.path();
        assert_eq!(fresh_run_dir(b, "paper"), b.join("paper"));
        for d in ["paper", "paper-2"] {
            std::fs::create_dir_all(b.join(d)).unwrap();
            std::fs::write(b.join(d).join(CONFIG_FILE), "").unwrap();
        }
        // An empty directory (no run in it) is used as it is.
        std::fs::create_dir_all(b.join("paper-3")).unwrap();
        assert_eq!(fresh_run_dir(b, "paper"), b.join("paper-3"));
    }
}
