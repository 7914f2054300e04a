//! The end of `metrics.jsonl` as a resume finds it: the last episode line
//! before the saved length, read backwards in chunks.

/// How the first bytes of a metrics file end.
#[derive(Debug, PartialEq, Eq)]
pub(super) enum MetricsEnd {
    MidLine,
    NoEpisode,
    /// The last episode line.
    Episode(Vec<u8>),
}

/// Whether a metrics line is an object of this `kind`: `"kind"`, a colon
/// and the kind's name, however spaced, without parsing the rest (an
/// accounting line can be megabytes). A string value cannot fake it: its
/// quotes are escaped.
pub fn line_is_kind(line: &[u8], kind: &str) -> bool {
    let key = br#""kind""#;
    let mut rest = line;
    while let Some(at) = rest.windows(key.len()).position(|w| w == key) {
        let after = rest[at + key.len()..].trim_ascii_start();
        if let Some(value) = after.strip_prefix(b":") {
            let value = value.trim_ascii_start();
            if let Some(v) = value.strip_prefix(b"\"")
                && let Some(v) = v.strip_prefix(kind.as_bytes())
                && v.starts_with(b"\"")
            {
                return true;
            }
        }
        rest = &rest[at + key.len()..];
    }
    false
}

/// The longest metrics line read back as a possible episode line (they are
/// about 250 bytes, training lines less); longer ones (accounting) are
/// passed over unread.
pub const MAX_EPISODE_LINE: usize = 64 << 10;

/// How `file`'s first `end` bytes end, read backwards.
pub(super) fn last_episode_line(file: &mut std::fs::File, end: u64) -> std::io::Result<MetricsEnd> {
    use std::io::{Read, Seek, SeekFrom};
    const CHUNK: u64 = 64 << 10;
    if end == 0 {
        return Ok(MetricsEnd::NoEpisode);
    }
    let mut byte = [0u8];
    file.seek(SeekFrom::Start(end - 1))?;
    file.read_exact(&mut byte)?;
    if byte[0] != b'\n' {
        return Ok(MetricsEnd::MidLine);
    }
    // The line being read: its end so far, or none once it is too long to
    // be an episode's.
    let mut line: Option<Vec<u8>> = Some(Vec::new());
    let prepend = |line: &mut Option<Vec<u8>>, part: &[u8]| {
        if let Some(l) = line {
            if l.len() + part.len() > MAX_EPISODE_LINE {
                *line = None;
            } else {
                l.splice(0..0, part.iter().copied());
            }
        }
    };
    let episode = |line: &Option<Vec<u8>>| {
        line.as_ref()
            .filter(|l| line_is_kind(l, "episode"))
            .map(|l| MetricsEnd::Episode(l.clone()))
    };
    // Past the last newline, which ends the last line.
    let mut pos = end - 1;
    let mut chunk = Vec::new();
    while pos > 0 {
        let n = CHUNK.min(pos);
        pos -= n;
        chunk.resize(n as usize, 0);
        file.seek(SeekFrom::Start(pos))?;
        file.read_exact(&mut chunk)?;
        let mut right = chunk.len();
        while let Some(nl) = chunk[..right].iter().rposition(|&b| b == b'\n') {
            prepend(&mut line, &chunk[nl + 1..right]);
            if let Some(found) = episode(&line) {
                return Ok(found);
            }
            line = Some(Vec::new());
            right = nl;
        }
        prepend(&mut line, &chunk[..right]);
    }
    Ok(episode(&line).unwrap_or(MetricsEnd::NoEpisode))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_line_kind_is_read_however_spaced_and_not_from_a_string() {
        assert!(line_is_kind(
            br#"{"episode":1,"kind":"episode"}"#,
            "episode"
        ));
        assert!(line_is_kind(br#"{ "kind" : "train", "loss": 1 }"#, "train"));
        assert!(!line_is_kind(
            br#"{"kind":"validation","episode":3}"#,
            "episode"
        ));
        assert!(!line_is_kind(br#"{"kind":"episodes"}"#, "episode"));
        // An actor named `kind":"episode` is written escaped.
        let fake = json!({"kind": "actors", "name": "kind\":\"episode"}).to_string();
        assert!(!line_is_kind(fake.as_bytes(), "episode"), "{fake}");
    }

    #[test]
    fn the_last_episode_line_is_found_across_chunks_and_past_long_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(crate::train::METRICS_FILE);
        let ep = |k: u64| format!("{}\n", json!({"kind": "episode", "episode": k}));
        // An episode line straddling the 64 KiB chunk boundary, then a
        // line longer than any episode's (accounting), then a short one.
        let pad = format!(
            "{}\n",
            json!({"kind": "validation", "x": "p".repeat((64 << 10) - 40)})
        );
        let long = format!(
            "{}\n",
            json!({"kind": "actors", "a": "x".repeat(300 << 10)})
        );
        let short = format!("{}\n", json!({"kind": "train"}));
        let text = format!("{}{pad}{}{long}{short}", ep(0), ep(1));
        std::fs::write(&path, &text).unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        let at = |f: &mut std::fs::File, end: usize| last_episode_line(f, end as u64).unwrap();
        let want = |k: u64| MetricsEnd::Episode(ep(k).trim_end().as_bytes().to_vec());
        assert_eq!(at(&mut f, text.len()), want(1));
        let first = ep(0).len();
        assert_eq!(at(&mut f, first), want(0));
        assert_eq!(at(&mut f, first + pad.len()), want(0));
        assert_eq!(at(&mut f, first + 1), MetricsEnd::MidLine);
        assert_eq!(at(&mut f, 0), MetricsEnd::NoEpisode);
        std::fs::write(&path, format!("{pad}{long}")).unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        assert_eq!(at(&mut f, pad.len() + long.len()), MetricsEnd::NoEpisode);
    }
}
