//! The campaign's journal: one JSON line per finished chunk of episodes,
//! appended and synced as it finishes, so that an interrupted campaign
//! (SIGINT, a crash, a full disk) restarts with only the chunks not done.

use crate::capped_line::{self, Line};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use thiserror::Error;

pub const JOURNAL_FILE: &str = "journal.jsonl";

/// The longest journal line read: above the largest chunk a campaign can
/// hold (its curve points are bounded by `MAX_CHUNK_POINTS`), and a bound on
/// what a file that is no journal (one with no newline) can take.
const MAX_LINE: usize = 1 << 30;

/// One episode's result, as the journal keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Episode {
    /// Index of the room in its room set.
    pub room: usize,
    pub episode: u32,
    pub free: u32,
    pub covered: u32,
    pub collisions: u32,
    pub steps: u32,
    pub complete: bool,
}

/// A finished chunk of one (agent, room set) cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Chunk {
    pub agent: String,
    pub rooms: String,
    pub chunk: usize,
    pub episodes: Vec<Episode>,
    /// Sum over the chunk's episodes of the coverage fraction at steps 0,
    /// [`super::spec::Campaign::curve_steps`].
    pub curve: Vec<f64>,
    /// The digest of a `trained:` agent's checkpoint: the campaign's own
    /// training makes it, so the fingerprint cannot hold it before the run.
    /// Chunks of other agents, and of earlier builds, have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
}

/// What a campaign's results depend on: `id` decides, and `inputs` (each
/// input's own hash, by name) say which one changed when it differs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fingerprint {
    pub id: String,
    /// `file`, `rooms SPEC` per room set, and `dqn:PATH` per checkpoint.
    pub inputs: BTreeMap<String, String>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Header {
    kind: String,
    fingerprint: String,
    // Journals of earlier builds have none: only the id can be compared.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    inputs: BTreeMap<String, String>,
}

/// Which inputs differ between the journal's and this run's, in words.
fn what_changed(found: &BTreeMap<String, String>, now: &BTreeMap<String, String>) -> String {
    if found.is_empty() {
        return "or this one on other rooms or dqn: checkpoints".into();
    }
    let mut said = Vec::new();
    for (name, hash) in now {
        match found.get(name) {
            Some(h) if h == hash => {}
            Some(_) if name == "file" => said.push("the campaign file differs".to_string()),
            Some(_) => said.push(format!("{name} changed")),
            None => said.push(format!("{name} is new")),
        }
    }
    for name in found.keys().filter(|k| !now.contains_key(*k)) {
        said.push(format!("{name} is no longer named"));
    }
    if said.is_empty() {
        // Inputs equal but ids not: a build that fingerprints differently.
        said.push("made by a build that fingerprints campaigns differently".into());
    }
    said.join("; ")
}

#[derive(Debug, Error)]
pub enum JournalError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error(
        "{path} holds results of another campaign ({what}; fingerprint {found}, this one \
         {expected}): use another --out, or remove the directory"
    )]
    Foreign {
        path: String,
        what: String,
        found: String,
        expected: String,
    },
    #[error("{path}:{line}: {message}")]
    Corrupt {
        path: String,
        line: usize,
        message: String,
    },
    #[error(
        "{path}: another campaign is running in this directory; wait for it, or use another --out"
    )]
    Busy { path: String },
}

/// Whether `start`, a first line with no newline, is a header this module
/// began to write (and a crash cut short), rather than some other file.
fn torn_header(start: &[u8]) -> bool {
    const BEGIN: &[u8] = br#"{"kind":"campaign""#;
    start.starts_with(BEGIN) || BEGIN.starts_with(start)
}

/// The journal of one output directory.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
    /// Finished chunks by (agent, rooms, chunk).
    pub done: BTreeMap<(String, String, usize), Chunk>,
    /// The line each chunk read from the file is on.
    lines: BTreeMap<(String, String, usize), usize>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> JournalError {
    JournalError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

impl Journal {
    /// Opens (or starts) the journal in `dir` for a campaign with this
    /// fingerprint. A last line cut short by a crash is dropped; any other
    /// bad line is an error that names it, and nothing is overwritten.
    pub fn open(dir: &Path, fingerprint: &Fingerprint) -> Result<Journal, JournalError> {
        Journal::open_capped(dir, fingerprint, MAX_LINE)
    }

    /// [`Journal::open`], with lines of at most `max_line` bytes.
    fn open_capped(
        dir: &Path,
        fingerprint: &Fingerprint,
        max_line: usize,
    ) -> Result<Journal, JournalError> {
        let path = dir.join(JOURNAL_FILE);
        let mut done = BTreeMap::new();
        let mut lines = BTreeMap::new();
        let mut keep = 0u64;
        let corrupt = |line: usize, message: String| JournalError::Corrupt {
            path: path.display().to_string(),
            line,
            message,
        };
        // Held as long as the journal is: two campaigns in one directory
        // would each write a header, or run every chunk twice.
        let mut file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(JournalError::Busy {
                    path: path.display().to_string(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&path, e)),
        }
        {
            let f = File::open(&path).map_err(|e| io(&path, e))?;
            let mut reader = BufReader::new(f);
            let mut buf = Vec::new();
            for i in 0.. {
                let ended =
                    capped_line::read(&mut reader, &mut buf, max_line).map_err(|e| io(&path, e))?;
                match ended {
                    Line::Eof => break,
                    Line::Whole => {}
                    // A line is whole once its newline is written: one
                    // without it was cut short, even where what was written
                    // parses.
                    Line::Unfinished => {
                        if i == 0 && !torn_header(&buf) {
                            return Err(corrupt(1, "not a campaign journal".into()));
                        }
                        break;
                    }
                    Line::TooLong => {
                        return Err(corrupt(
                            i + 1,
                            format!(
                                "a line of more than {max_line} bytes, longer than any chunk's"
                            ),
                        ));
                    }
                }
                let n = buf.len() + 1;
                let line = buf.as_slice();
                let line = std::str::from_utf8(line).map_err(|e| corrupt(i + 1, e.to_string()))?;
                if i == 0 {
                    let h: Header = serde_json::from_str(line)
                        .map_err(|e| corrupt(1, format!("not a campaign journal: {e}")))?;
                    if h.fingerprint != fingerprint.id
                        && reader.fill_buf().map_err(|e| io(&path, e))?.is_empty()
                    {
                        // No result yet (a campaign that failed before its
                        // first chunk): it belongs to whoever runs now.
                        break;
                    }
                    if h.fingerprint != fingerprint.id {
                        return Err(JournalError::Foreign {
                            path: path.display().to_string(),
                            what: what_changed(&h.inputs, &fingerprint.inputs),
                            found: h.fingerprint,
                            expected: fingerprint.id.clone(),
                        });
                    }
                } else {
                    let c: Chunk =
                        serde_json::from_str(line).map_err(|e| corrupt(i + 1, e.to_string()))?;
                    let key = (c.agent.clone(), c.rooms.clone(), c.chunk);
                    lines.insert(key.clone(), i + 1);
                    done.insert(key, c);
                }
                keep += n as u64;
            }
        }
        let len = file.metadata().map_err(|e| io(&path, e))?.len();
        if keep < len {
            // Only a torn last line goes; whole lines stay as they are.
            file.set_len(keep).map_err(|e| io(&path, e))?;
        }
        if keep == 0 {
            let h = Header {
                kind: "campaign".into(),
                fingerprint: fingerprint.id.clone(),
                inputs: fingerprint.inputs.clone(),
            };
            let line = serde_json::to_string(&h).expect("a header serialises") + "\n";
            file.write_all(line.as_bytes())
                .and_then(|()| file.sync_data())
                .map_err(|e| io(&path, e))?;
        }
        Ok(Journal {
            path,
            file,
            done,
            lines,
        })
    }

    /// Checks every chunk read from the file with `fits` (what the campaign
    /// would have run), naming the line of the first that does not fit: a
    /// hand-edited or damaged line that still parses.
    pub fn check(&self, fits: impl Fn(&Chunk) -> Result<(), String>) -> Result<(), JournalError> {
        for (key, c) in &self.done {
            if let Err(message) = fits(c) {
                return Err(JournalError::Corrupt {
                    path: self.path.display().to_string(),
                    line: self.lines.get(key).copied().unwrap_or(0),
                    message,
                });
            }
        }
        Ok(())
    }

    pub fn has(&self, agent: &str, rooms: &str, chunk: usize) -> bool {
        self.done
            .contains_key(&(agent.to_string(), rooms.to_string(), chunk))
    }

    /// Appends a finished chunk and makes it durable before returning.
    pub fn record(&mut self, c: Chunk) -> Result<(), JournalError> {
        // One write, newline included: `writeln!` would make the newline a
        // write of its own, and a crash between the two would leave a line
        // that parses but that the next append runs into.
        let line = serde_json::to_string(&c).expect("a chunk serialises") + "\n";
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.sync_data())
            .map_err(|e| io(&self.path, e))?;
        self.done
            .insert((c.agent.clone(), c.rooms.clone(), c.chunk), c);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Why the journal in `dir` is refused to `fingerprint`.
    fn refusal(dir: &Path, fingerprint: &Fingerprint) -> String {
        Journal::open(dir, fingerprint).unwrap_err().to_string()
    }

    /// A fingerprint without inputs, as earlier builds wrote them.
    fn fp(id: &str) -> Fingerprint {
        Fingerprint {
            id: id.into(),
            inputs: BTreeMap::new(),
        }
    }

    fn chunk(agent: &str, k: usize) -> Chunk {
        Chunk {
            agent: agent.into(),
            rooms: "generated:2@1".into(),
            chunk: k,
            episodes: vec![Episode {
                room: k,
                episode: 0,
                free: 10,
                covered: 5,
                collisions: 1,
                steps: 9,
                complete: false,
            }],
            curve: vec![0.1, 0.5],
            checkpoint: None,
        }
    }

    #[test]
    fn curve_sums_come_back_bit_for_bit() {
        // A resumed campaign's results are built from what the journal read
        // back: a value 1 ulp off would change its summary.
        let dir = tempfile::tempdir().unwrap();
        let mut c = chunk("roomba", 0);
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        c.curve = (0..2000)
            .map(|_| {
                x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
                (x >> 11) as f64 / (1u64 << 53) as f64 * 997.0
            })
            .collect();
        let mut j = Journal::open(dir.path(), &fp("abc")).unwrap();
        j.record(c.clone()).unwrap();
        drop(j);
        let j = Journal::open(dir.path(), &fp("abc")).unwrap();
        let back = &j.done[&("roomba".into(), "generated:2@1".into(), 0)].curve;
        let bits = |v: &[f64]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(back), bits(&c.curve));
    }

    #[test]
    fn a_line_past_the_bound_is_refused_and_left_as_it_is() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::open(dir.path(), &fp("abc")).unwrap();
        j.record(chunk("roomba", 0)).unwrap();
        j.record(chunk("roomba", 1)).unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let text = std::fs::read(&path).unwrap();
        let longest = text.split(|&b| b == b'\n').map(<[u8]>::len).max().unwrap();
        Journal::open_capped(dir.path(), &fp("abc"), longest).unwrap();
        let e = Journal::open_capped(dir.path(), &fp("abc"), longest - 1).unwrap_err();
        assert!(
            e.to_string().ends_with(&format!(
                "{}:2: a line of more than {} bytes, longer than any chunk's",
                path.display(),
                longest - 1
            )),
            "{e}"
        );
        assert_eq!(std::fs::read(&path).unwrap(), text);
    }

    #[test]
    fn one_campaign_at_a_time_in_a_directory() {
        let dir = tempfile::tempdir().unwrap();
        let j = Journal::open(dir.path(), &fp("abc")).unwrap();
        let e = Journal::open(dir.path(), &fp("abc")).unwrap_err();
        assert!(matches!(e, JournalError::Busy { .. }), "{e}");
        assert!(e.to_string().contains("another campaign is running"), "{e}");
        // The refused one wrote nothing: one header.
        let text = std::fs::read_to_string(dir.path().join(JOURNAL_FILE)).unwrap();
        assert_eq!(text.lines().count(), 1);
        drop(j);
        Journal::open(dir.path(), &fp("abc")).unwrap();
    }

    #[test]
    fn resumes_drops_a_torn_line_and_refuses_other_campaigns() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::open(dir.path(), &fp("abc")).unwrap();
        j.record(chunk("roomba", 0)).unwrap();
        j.record(chunk("roomba", 1)).unwrap();
        drop(j);
        // A crash in the middle of the next line.
        let path = dir.path().join(JOURNAL_FILE);
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("{\"agent\":\"frontier\",\"roo");
        std::fs::write(&path, &text).unwrap();
        let mut j = Journal::open(dir.path(), &fp("abc")).unwrap();
        assert!(j.has("roomba", "generated:2@1", 1) && !j.has("frontier", "generated:2@1", 0));
        j.record(chunk("frontier", 0)).unwrap();
        drop(j);
        let j = Journal::open(dir.path(), &fp("abc")).unwrap();
        assert_eq!(j.done.len(), 3);
        assert_eq!(
            j.done[&("roomba".into(), "generated:2@1".into(), 1)],
            chunk("roomba", 1)
        );
        drop(j);
        let e = refusal(dir.path(), &fp("xyz"));
        assert!(
            e.contains("another campaign") && e.contains("or this one on other rooms"),
            "{e}"
        );
        // A journal with no result yet is taken over by another campaign.
        let empty = tempfile::tempdir().unwrap();
        drop(Journal::open(empty.path(), &fp("abc")).unwrap());
        let j = Journal::open(empty.path(), &fp("xyz")).unwrap();
        assert!(j.done.is_empty());
        drop(j);
        assert!(Journal::open(empty.path(), &fp("xyz")).is_ok());
        assert!(
            Journal::open(empty.path(), &fp("abc")).is_ok(),
            "still empty"
        );
        // A whole chunk written without its newline (a crash between the
        // two) is cut short too: it runs again, and the next line is whole.
        let whole = std::fs::read_to_string(&path).unwrap();
        let unterminated = serde_json::to_string(&chunk("frontier", 1)).unwrap();
        std::fs::write(&path, format!("{whole}{unterminated}")).unwrap();
        let mut j = Journal::open(dir.path(), &fp("abc")).unwrap();
        assert!(!j.has("frontier", "generated:2@1", 1));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), whole);
        j.record(chunk("frontier", 1)).unwrap();
        drop(j);
        assert_eq!(Journal::open(dir.path(), &fp("abc")).unwrap().done.len(), 4);
        // So is a header: the journal starts again. Any other first line
        // is not ours, and is left alone.
        let torn = tempfile::tempdir().unwrap();
        let header = torn.path().join(JOURNAL_FILE);
        std::fs::write(&header, "{\"kind\":\"camp").unwrap();
        assert!(
            Journal::open(torn.path(), &fp("abc"))
                .unwrap()
                .done
                .is_empty()
        );
        assert!(
            Journal::open(torn.path(), &fp("abc")).is_ok(),
            "a whole header now"
        );
        std::fs::write(&header, "my notes").unwrap();
        let e = refusal(torn.path(), &fp("abc"));
        assert!(
            e.contains("journal.jsonl:1:") && e.contains("not a campaign journal"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&header).unwrap(), "my notes");
        // A bad line that is not the last is corruption, named, and kept.
        let mut lines: Vec<String> = std::fs::read_to_string(&path)
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        lines[1] = "garbage".into();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        let e = refusal(dir.path(), &fp("abc"));
        assert!(e.contains("journal.jsonl:2:"), "{e}");
        assert!(std::fs::read_to_string(&path).unwrap().contains("garbage"));
    }

    #[test]
    fn a_refusal_names_the_inputs_that_changed() {
        let of = |pairs: &[(&str, &str)]| Fingerprint {
            id: pairs.iter().map(|(k, v)| format!("{k}={v}")).collect(),
            inputs: pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        };
        let dir = tempfile::tempdir().unwrap();
        let first = of(&[
            ("file", "1"),
            ("rooms generated:2@1", "2"),
            ("dqn:a", "3"),
            ("dqn:b", "4"),
        ]);
        let mut j = Journal::open(dir.path(), &first).unwrap();
        j.record(chunk("roomba", 0)).unwrap();
        drop(j);
        let journal = std::fs::read(dir.path().join(JOURNAL_FILE)).unwrap();
        let now = of(&[
            ("file", "1"),
            ("rooms generated:2@1", "2"),
            ("dqn:a", "5"),
            ("dqn:c", "6"),
        ]);
        let e = refusal(dir.path(), &now);
        assert!(
            e.contains("dqn:a changed; dqn:c is new; dqn:b is no longer named"),
            "{e}"
        );
        assert!(!e.contains("campaign file differs"), "{e}");
        let e = refusal(
            dir.path(),
            &of(&[("file", "9"), ("rooms generated:2@1", "7")]),
        );
        assert!(
            e.contains("the campaign file differs; rooms generated:2@1 changed"),
            "{e}"
        );
        assert_eq!(
            std::fs::read(dir.path().join(JOURNAL_FILE)).unwrap(),
            journal
        );
        assert!(
            Journal::open(dir.path(), &first).is_ok(),
            "the same inputs resume"
        );
    }
}
