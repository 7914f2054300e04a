//! Sets of rooms named on the command line: `generated:N@SEED`, `ood:N@SEED`, a `.room` file, or a directory.

use crate::generator::generate;
use crate::room::Room;
use crate::room_file::{self, RoomFileError};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use thiserror::Error;

/// The most rooms a `generated:` or `ood:` set may name. Every room is held
/// at once (about 1 KB each): a million is a gigabyte, and a misspelt
/// count must not ask for ten.
pub const MAX_ROOMS: usize = 1_000_000;

/// Where rooms come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RoomSpec {
    /// `N` rooms of the paper's generator; room `i` is stream `i` of `seed`.
    Generated { count: usize, seed: u64 },
    /// `N` out-of-distribution rooms (`ood:N@SEED`, see [`crate::ood`]):
    /// rooms joined by doors, L and U shapes, clutter, a 28x28 hall, in turn.
    Ood { count: usize, seed: u64 },
    /// One `.room` file, or every `*.room` file of a directory (sorted by name).
    Path(PathBuf),
}

/// A room with the name reports use for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NamedRoom {
    pub name: String,
    pub room: Room,
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RoomSetError {
    #[error(transparent)]
    File(#[from] RoomFileError),
    /// The path could not be read.
    #[error("{path}: {reason}")]
    Path { path: String, reason: String },
    #[error("{path}: no .room files in this directory")]
    NoRooms { path: String },
    #[error("bad room set {spec:?}: {reason}")]
    Spec { spec: String, reason: String },
}

impl FromStr for RoomSpec {
    type Err = RoomSetError;
    fn from_str(s: &str) -> Result<RoomSpec, RoomSetError> {
        let (kind, rest) = if let Some(rest) = s.strip_prefix("generated:") {
            ("generated", rest)
        } else if let Some(rest) = s.strip_prefix("ood:") {
            ("ood", rest)
        } else {
            return Ok(RoomSpec::Path(PathBuf::from(s)));
        };
        let bad = |reason: String| RoomSetError::Spec {
            spec: s.to_string(),
            reason,
        };
        let (count, seed) = rest
            .split_once('@')
            .ok_or_else(|| bad(format!("expected {kind}:N@SEED, e.g. {kind}:1000@1")))?;
        let count: usize =
            plain_number(count).ok_or_else(|| bad("N must be a whole number of rooms".into()))?;
        if count == 0 {
            return Err(bad("N must be at least 1".into()));
        }
        // Every room of a set is held at once (about 0.5 KB each).
        if count > MAX_ROOMS {
            return Err(bad(format!("N must be at most {MAX_ROOMS}")));
        }
        let seed: u64 = plain_number(seed)
            .ok_or_else(|| bad("SEED must be a whole number (0 to 2^64 - 1)".into()))?;
        Ok(if kind == "ood" {
            RoomSpec::Ood { count, seed }
        } else {
            RoomSpec::Generated { count, seed }
        })
    }
}

/// `s` as a number, if it is written the one way [`RoomSpec`]'s `Display`
/// writes it: decimal digits, no leading zero. Rust's integer parser also
/// takes a `+` and leading zeros, which would give one set several names.
fn plain_number<T: FromStr>(s: &str) -> Option<T> {
    let digits = !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if digits && (s == "0" || !s.starts_with('0')) {
        s.parse().ok()
    } else {
        None
    }
}

impl fmt::Display for RoomSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RoomSpec::Generated { count, seed } => write!(f, "generated:{count}@{seed}"),
            RoomSpec::Ood { count, seed } => write!(f, "ood:{count}@{seed}"),
            RoomSpec::Path(p) => write!(f, "{}", p.display()),
        }
    }
}

impl RoomSpec {
    /// Loads (or generates) every room of the set. Any malformed file fails the
    /// whole set, with its `file:line:col: reason`.
    pub fn load(&self) -> Result<Vec<NamedRoom>, RoomSetError> {
        match self {
            RoomSpec::Generated { count, seed } => Ok((0..*count as u64)
                .map(|i| NamedRoom {
                    name: format!("generated:{seed}/{i}"),
                    room: generate(*seed, i).room,
                })
                .collect()),
            RoomSpec::Ood { count, seed } => Ok((0..*count as u64)
                .map(|i| NamedRoom {
                    name: format!("ood:{seed}/{i}:{}", crate::ood::family(i)),
                    room: crate::ood::ood_room(*seed, i),
                })
                .collect()),
            RoomSpec::Path(path) => load_path(path),
        }
    }
}

fn load_path(path: &Path) -> Result<Vec<NamedRoom>, RoomSetError> {
    let unreadable = |e: std::io::Error| {
        let name = path.display().to_string();
        // `generatd:5@1` is more likely a mistyped set than a file's name.
        let hint = if e.kind() == std::io::ErrorKind::NotFound && name.contains(':') {
            "; nor is it a room set (generated:N@SEED or ood:N@SEED)"
        } else {
            ""
        };
        RoomSetError::Path {
            reason: format!("{e}{hint}"),
            path: name,
        }
    };
    let meta = std::fs::metadata(path).map_err(unreadable)?;
    let named = |p: &Path| -> Result<NamedRoom, RoomSetError> {
        Ok(NamedRoom {
            name: p.display().to_string(),
            room: room_file::read(p)?,
        })
    };
    if !meta.is_dir() {
        return Ok(vec![named(path)?]);
    }
    let entries = std::fs::read_dir(path).map_err(unreadable)?;
    // An entry that cannot be read is an error, not a room quietly left out.
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(unreadable)?;
        let p = entry.path();
        // Not `is_file`: a dangling link would be left out in silence; read,
        // it is an error that names it.
        if p.extension().is_some_and(|x| x == "room") && !p.is_dir() {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(RoomSetError::NoRooms {
            path: path.display().to_string(),
        });
    }
    files.iter().map(|p| named(p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_specs() {
        assert_eq!(
            "generated:1000@1".parse::<RoomSpec>().unwrap(),
            RoomSpec::Generated {
                count: 1000,
                seed: 1
            }
        );
        assert_eq!(
            "rooms/".parse::<RoomSpec>().unwrap(),
            RoomSpec::Path("rooms/".into())
        );
        for bad in [
            "generated:10",
            "generated:x@1",
            "generated:0@1",
            "generated:1000001@1",
            "generated:5@-1",
            "generated:+3@1",
            "generated:3@+1",
            "ood:+3@1",
            "generated: 3@1",
            "generated:03@1",
            "generated:3@01",
            "ood:7",
        ] {
            let e = bad.parse::<RoomSpec>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        let rooms = "generated:3@9".parse::<RoomSpec>().unwrap().load().unwrap();
        assert_eq!(rooms.len(), 3);
        assert_eq!(rooms[2].room, generate(9, 2).room);
        assert!("generated:3@0".parse::<RoomSpec>().is_ok());
        assert!("generated:1000000@1".parse::<RoomSpec>().is_ok());
        let ood: RoomSpec = "ood:6@2".parse().unwrap();
        assert_eq!(ood, RoomSpec::Ood { count: 6, seed: 2 });
        assert_eq!(ood.to_string(), "ood:6@2");
        let rooms = ood.load().unwrap();
        assert_eq!(rooms[4].name, "ood:2/4:hall");
        assert_eq!(rooms[5].room, crate::ood::ood_room(2, 5));
    }

    #[test]
    fn a_bad_file_in_a_directory_fails_with_its_location() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/fixtures/bad-rooms");
        let err = RoomSpec::Path(dir).load().unwrap_err().to_string();
        // Files load in name order, so bad-char.room is the first refused.
        assert!(
            err.contains("bad-char.room:2:3: unexpected character"),
            "{err}"
        );
    }

    #[test]
    fn a_dangling_room_link_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.room"), "#####\n#^..#\n#####\n").unwrap();
        assert_eq!(RoomSpec::Path(dir.path().into()).load().unwrap().len(), 1);
        std::os::unix::fs::symlink("gone.room", dir.path().join("b.room")).unwrap();
        let err = RoomSpec::Path(dir.path().into())
            .load()
            .unwrap_err()
            .to_string();
        assert!(err.contains("b.room: cannot read the file"), "{err}");
    }

    #[test]
    fn a_missing_path_like_a_set_says_what_sets_are() {
        let err = "generatd:5@1"
            .parse::<RoomSpec>()
            .unwrap()
            .load()
            .unwrap_err();
        let text = err.to_string();
        assert!(
            text.starts_with("generatd:5@1: ")
                && text.ends_with("(generated:N@SEED or ood:N@SEED)"),
            "{text}"
        );
        let plain = RoomSpec::Path("no-such-dir".into())
            .load()
            .unwrap_err()
            .to_string();
        assert!(!plain.contains("room set"), "{plain}");
    }
}
