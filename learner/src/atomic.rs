//! Atomic file writes: a temporary file, fsync, rename, so readers and crashes
//! never see half a file and an old file survives a failed write.

use std::io::Write;
use std::path::Path;

/// Whether `name` is one of the temporaries this module writes (`.NAME.tmpPID`
/// files, `.NAME.newPID` directories), which a killed process leaves behind.
pub fn is_temporary(name: &str) -> bool {
    name.strip_prefix('.').is_some_and(|rest| {
        [".tmp", ".new"].iter().any(|tag| {
            rest.rsplit_once(tag)
                .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
        })
    })
}

/// The directory `path` is in and its name: where its temporary twin goes.
fn beside(path: &Path) -> (&Path, String) {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map_or_else(|| "out".into(), |n| n.to_string_lossy().into_owned());
    (dir, name)
}

/// Writes `bytes` as the file `path`, whole or not at all; the error names it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// As [`write_atomic`], with the contents written by `write` a part at a
/// time, for a file too large to hold twice (the caller sizes its parts).
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let (dir, name) = beside(path);
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        write(&mut f)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        // The rename itself is durable once the directory is synced.
        sync_dir(dir);
        Ok(())
    })();
    result.map_err(|e: std::io::Error| {
        let _ = std::fs::remove_file(&tmp);
        // Say which file: "No space left on device" alone does not.
        std::io::Error::new(e.kind(), format!("{}: cannot write: {e}", path.display()))
    })
}

/// Replaces the directory `dir` with one holding `files`, so that it is
/// always one whole set: the files go into a fresh directory beside it
/// (`.NAME.new<pid>`), which then takes its place. On Linux the two swap in
/// one step (`renameat2(RENAME_EXCHANGE)`): a reader or a crash sees the old
/// set or the new one. Where that is not supported, the old set is renamed
/// aside ([`set_aside`]) first, and a crash between the two renames leaves
/// it there and no `dir`, still never a mix of the two; the next write puts
/// it back before it starts. A `dir` that is a file is refused.
pub fn write_dir_atomic(dir: &Path, files: &[(&str, &[u8])]) -> std::io::Result<()> {
    let (parent, name) = beside(dir);
    let fresh = parent.join(format!(".{name}.new{}", std::process::id()));
    let old = set_aside(dir);
    let result = (|| {
        if std::fs::symlink_metadata(dir).is_err() && old.is_dir() {
            std::fs::rename(&old, dir)?;
        }
        let exists = match std::fs::symlink_metadata(dir) {
            Ok(m) if m.is_dir() => true,
            Ok(_) => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "a file of that name is in the way",
                ));
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
            Err(e) => return Err(e),
        };
        std::fs::create_dir_all(parent)?;
        let _ = std::fs::remove_dir_all(&fresh);
        std::fs::create_dir(&fresh)?;
        for (file, bytes) in files {
            write_atomic(&fresh.join(file), bytes)?;
        }
        if !exists {
            std::fs::rename(&fresh, dir)?;
        } else if exchange(&fresh, dir)? {
            // `fresh` now holds the old set.
            sync_dir(parent);
            let _ = std::fs::remove_dir_all(&fresh);
            return Ok(());
        } else {
            let _ = std::fs::remove_dir_all(&old);
            std::fs::rename(dir, &old)?;
            std::fs::rename(&fresh, dir)?;
        }
        sync_dir(parent);
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    })();
    result.map_err(|e: std::io::Error| {
        let _ = std::fs::remove_dir_all(&fresh);
        if !dir.exists() && old.exists() {
            let _ = std::fs::rename(&old, dir);
        }
        std::io::Error::new(e.kind(), format!("{}: cannot write: {e}", dir.display()))
    })
}

/// Where [`write_dir_atomic`] keeps the old set of `dir` between its two
/// renames, where the system cannot swap them in one step: a crash there
/// leaves it at this path and no `dir`.
pub fn set_aside(dir: &Path) -> std::path::PathBuf {
    let (parent, name) = beside(dir);
    parent.join(format!(".{name}.old"))
}

/// Makes the renames in `dir` durable.
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Swaps the two paths in one step; `false` where the system or the file
/// system cannot.
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::os::unix::ffi::OsStrExt;
    let a = std::ffi::CString::new(a.as_os_str().as_bytes())?;
    let b = std::ffi::CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both are NUL-terminated strings that live across the call,
    // which only reads them.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL | libc::ENOSYS | libc::EOPNOTSUPP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<bool> {
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_is_replaced_whole() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("best");
        write_dir_atomic(&dir, &[("a", b"1"), ("b", b"1")]).unwrap();
        write_dir_atomic(&dir, &[("a", b"2")]).unwrap();
        assert_eq!(std::fs::read(dir.join("a")).unwrap(), b"2");
        assert!(!dir.join("b").exists(), "nothing of the old set stays");
        let left: Vec<_> = std::fs::read_dir(base.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temporary directory left behind");
        let file = base.path().join("best/a");
        let e = write_dir_atomic(&file.join("x"), &[("a", b"3")]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with(&file.join("x").display().to_string()),
            "{e}"
        );
        assert_eq!(std::fs::read(dir.join("a")).unwrap(), b"2");
    }

    #[test]
    fn a_set_left_aside_by_a_crash_is_put_back_then_replaced() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("best");
        // What the fallback leaves when it dies between its two renames.
        std::fs::create_dir(set_aside(&dir)).unwrap();
        std::fs::write(set_aside(&dir).join("a"), b"1").unwrap();
        write_dir_atomic(&dir, &[("a", b"2")]).unwrap();
        assert_eq!(std::fs::read(dir.join("a")).unwrap(), b"2");
        let left: Vec<_> = std::fs::read_dir(base.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "the old set is gone once replaced");
    }

    #[test]
    fn replaces_whole_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two!").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two!");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary left"
        );
        let missing = dir.path().join("no/such/dir/x");
        let e = write_atomic(&missing, b"z").unwrap_err().to_string();
        // Callers pass this on as it is, so it must name the file, once.
        assert_eq!(e.matches(&*missing.to_string_lossy()).count(), 1, "{e}");
    }
}
