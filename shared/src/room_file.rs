//! `.room` files: the plain-text room format, parsed with located errors and written back.

use crate::geometry::{Heading, Pos};
use crate::room::{Room, RoomError};
use std::fmt;
use std::path::Path;
use thiserror::Error;

/// A `.room` file that could not be read or is not a valid room. Its `Display` is
/// `file:line:col: reason`, or `file: reason` where no single line is at fault.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub struct RoomFileError {
    pub file: String,
    /// 1-based line and column of the fault, where one line is at fault.
    pub at: Option<(usize, usize)>,
    pub kind: RoomFileErrorKind,
}

impl fmt::Display for RoomFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.at {
            Some((line, col)) => write!(f, "{}:{line}:{col}: {}", self.file, self.kind),
            None => write!(f, "{}: {}", self.file, self.kind),
        }
    }
}

/// What is wrong with a `.room` file.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RoomFileErrorKind {
    #[error("cannot read the file: {0}")]
    Io(String),
    #[error("not UTF-8 text: a room file is plain text")]
    NotUtf8,
    #[error("larger than {} MiB, the most a room file may hold", MAX_FILE_BYTES >> 20)]
    TooLarge,
    #[error("empty: the file has no grid rows")]
    Empty,
    #[error(
        "unexpected character {0:?}{hint}: a cell is '#', '.' or a base marker '^', '>', 'v', '<'",
        hint = what_it_is(*.0)
    )]
    BadCharacter(char),
    #[error("row length is {got}, expected {expected} (the length of the first row)")]
    RowLength { got: usize, expected: usize },
    #[error("blank line inside the grid")]
    BlankLine,
    #[error("blank line before the grid: only blank lines after it are ignored")]
    LeadingBlankLine,
    #[error("second base marker (the first is at line {line}, column {col}): a room has one base")]
    SecondBase { line: usize, col: usize },
    #[error("no base: mark the start cell with '^', '>', 'v' or '<'")]
    NoBase,
    #[error("free cell on the border: enclose the room in '#'")]
    FreeOnBorder,
    #[error("free cell unreachable from the base: every free cell must be reachable")]
    Unreachable,
    #[error("the grid is {rows}x{cols}: a room needs at least 3x3 cells")]
    TooSmall { rows: usize, cols: usize },
}

/// The largest `.room` file read: a grid of about 8000x8000 cells, far
/// past any room an episode of 1800 steps can cover. Without a bound a
/// device (`/dev/zero`) or a runaway file would be read until memory ran out.
pub const MAX_FILE_BYTES: u64 = 64 << 20;

/// What an invisible character a room file may hold by accident is.
fn what_it_is(c: char) -> &'static str {
    match c {
        '\u{feff}' => " (a byte-order mark: save the file as UTF-8 without one)",
        '\t' => " (a tab)",
        '\u{a0}' => " (a no-break space)",
        _ => "",
    }
}

/// Reads and parses a `.room` file.
pub fn read(path: &Path) -> Result<Room, RoomFileError> {
    let name = path.display().to_string();
    let bytes = crate::bounded_read::read(path, MAX_FILE_BYTES).map_err(|e| RoomFileError {
        file: name.clone(),
        at: None,
        kind: if e.kind() == std::io::ErrorKind::FileTooLarge {
            RoomFileErrorKind::TooLarge
        } else {
            RoomFileErrorKind::Io(e.to_string())
        },
    })?;
    let text = String::from_utf8(bytes).map_err(|e| {
        // The position of the first byte that is not UTF-8: bad data, not a
        // failed read.
        let good = &e.as_bytes()[..e.utf8_error().valid_up_to()];
        let line_start = good.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        let col = String::from_utf8_lossy(&good[line_start..]).chars().count() + 1;
        let line = good.iter().filter(|&&b| b == b'\n').count() + 1;
        RoomFileError {
            file: name.clone(),
            at: Some((line, col)),
            kind: RoomFileErrorKind::NotUtf8,
        }
    })?;
    parse(&text, &name)
}

/// Parses `.room` text; `file` names it in errors.
pub fn parse(text: &str, file: &str) -> Result<Room, RoomFileError> {
    let fail = |at: Option<(usize, usize)>, kind| RoomFileError {
        file: file.to_string(),
        at,
        kind,
    };
    let mut cells = Vec::new();
    let mut row_lines = Vec::new();
    let mut cols = 0;
    let mut base: Option<(Pos, Heading, usize, usize)> = None;
    let mut blank_at: Option<usize> = None;

    for (index, raw) in text.split('\n').enumerate() {
        let line_no = index + 1;
        let line = raw.strip_suffix('\r').unwrap_or(raw);
        if line.starts_with(';') {
            continue;
        }
        // Blank: nothing but spaces and tabs (other whitespace, such as a
        // no-break space, is a stray character, named where it is).
        if line.chars().all(|c| c == ' ' || c == '\t') {
            blank_at.get_or_insert(line_no);
            continue;
        }
        if let Some(blank) = blank_at {
            let kind = if row_lines.is_empty() {
                RoomFileErrorKind::LeadingBlankLine
            } else {
                RoomFileErrorKind::BlankLine
            };
            return Err(fail(Some((blank, 1)), kind));
        }
        let row = row_lines.len();
        let mut len = 0;
        for (ci, ch) in line.chars().enumerate() {
            let col_no = ci + 1;
            // A stray character (trailing space, tab) is named as such, in
            // any row, before it could count towards the row's length.
            let (obstacle, marker) = match ch {
                '#' => (true, None),
                '.' => (false, None),
                _ => match Heading::from_marker(ch) {
                    Some(h) => (false, Some(h)),
                    None => {
                        return Err(fail(
                            Some((line_no, col_no)),
                            RoomFileErrorKind::BadCharacter(ch),
                        ));
                    }
                },
            };
            if !row_lines.is_empty() && ci >= cols {
                return Err(fail(
                    Some((line_no, cols + 1)),
                    RoomFileErrorKind::RowLength {
                        got: line.chars().count(),
                        expected: cols,
                    },
                ));
            }
            if let Some(h) = marker {
                if let Some((_, _, l, c)) = base {
                    return Err(fail(
                        Some((line_no, col_no)),
                        RoomFileErrorKind::SecondBase { line: l, col: c },
                    ));
                }
                base = Some((Pos::new(row, ci), h, line_no, col_no));
            }
            cells.push(obstacle);
            len += 1;
        }
        if row_lines.is_empty() {
            cols = len;
        } else if len != cols {
            return Err(fail(
                Some((line_no, len + 1)),
                RoomFileErrorKind::RowLength {
                    got: len,
                    expected: cols,
                },
            ));
        }
        row_lines.push(line_no);
    }

    if row_lines.is_empty() {
        return Err(fail(None, RoomFileErrorKind::Empty));
    }
    let Some((base, heading, _, _)) = base else {
        return Err(fail(None, RoomFileErrorKind::NoBase));
    };
    let rows = row_lines.len();
    Room::new(rows, cols, cells, base, heading).map_err(|e| match e {
        RoomError::FreeOnBorder(p) => fail(
            Some((row_lines[p.row], p.col + 1)),
            RoomFileErrorKind::FreeOnBorder,
        ),
        RoomError::Unreachable(p) => fail(
            Some((row_lines[p.row], p.col + 1)),
            RoomFileErrorKind::Unreachable,
        ),
        RoomError::TooSmall { rows, cols } => {
            fail(None, RoomFileErrorKind::TooSmall { rows, cols })
        }
        // The parser builds the cell vector itself and puts the base on a free cell.
        RoomError::WrongCellCount { .. } | RoomError::BaseNotFree(_) => {
            unreachable!("parser invariant broken: {e}")
        }
    })
}

/// The `.room` text of `room`, each of `comments` as a leading `;` line.
pub fn to_text(room: &Room, comments: &[String]) -> String {
    let mut out = String::with_capacity((room.cols() + 1) * room.rows() + 64);
    for c in comments {
        for line in c.lines() {
            out.push_str("; ");
            out.push_str(line);
            out.push('\n');
        }
    }
    for row in 0..room.rows() {
        for col in 0..room.cols() {
            let p = Pos::new(row, col);
            out.push(if p == room.base() {
                room.heading().marker()
            } else if room.is_obstacle(p) {
                '#'
            } else {
                '.'
            });
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_skips_comments() {
        let text = "; a comment\n#####\n#>..#\n#.#.#\n#####\n\n\n";
        let room = parse(text, "t.room").unwrap();
        assert_eq!((room.rows(), room.cols()), (4, 5));
        assert_eq!(room.base(), Pos::new(1, 1));
        assert_eq!(room.heading(), Heading::E);
        assert_eq!(room.free_cells(), 5);
        let again = to_text(&room, &["made by a test".into()]);
        assert!(again.starts_with("; made by a test\n"));
        assert_eq!(parse(&again, "u.room").unwrap(), room);
    }

    #[test]
    fn crlf_is_accepted_and_blank_lines_inside_are_not() {
        assert!(parse("###\r\n#^#\r\n###\r\n", "w.room").is_ok());
        let e = parse("###\n#^#\n\n###\n", "b.room").unwrap_err();
        assert_eq!(e.to_string(), "b.room:3:1: blank line inside the grid");
        // Only the trailing ones are ignored (the spec); spaces and tabs
        // alone make a line blank.
        assert!(parse("; a room\n###\n#^#\n###\n\n \t\r\n", "t.room").is_ok());
        let e = parse("; a room\n\n###\n#^#\n###\n", "f.room").unwrap_err();
        assert_eq!(
            (e.at, e.kind),
            (Some((2, 1)), RoomFileErrorKind::LeadingBlankLine)
        );
        let e = parse("###\n#^#\n  \n###\n", "i.room").unwrap_err();
        assert_eq!((e.at, e.kind), (Some((3, 1)), RoomFileErrorKind::BlankLine));
        let e = parse("###\n#^#\n###\n\u{a0}\n", "w.room").unwrap_err();
        assert_eq!(
            (e.at, e.kind),
            (Some((4, 1)), RoomFileErrorKind::BadCharacter('\u{a0}'))
        );
    }

    #[test]
    fn a_grid_too_small_is_located_at_its_open_border() {
        for (text, at) in [("##\n#^\n##\n", (2, 2)), ("#^#\n", (1, 2))] {
            let e = parse(text, "s.room").unwrap_err();
            assert_eq!((e.at, e.kind), (Some(at), RoomFileErrorKind::FreeOnBorder));
        }
    }

    #[test]
    fn long_row_is_located_at_the_first_extra_cell() {
        let e = parse("###\n#^##\n###\n", "l.room").unwrap_err();
        assert_eq!(e.at, Some((2, 4)));
    }

    #[test]
    fn a_stray_character_is_named_in_any_row() {
        for (text, at) in [("### \n#^#\n###\n", (1, 4)), ("###\n#^# \n###\n", (2, 4))] {
            let e = parse(text, "s.room").unwrap_err();
            assert_eq!(
                (e.at, &e.kind),
                (Some(at), &RoomFileErrorKind::BadCharacter(' '))
            );
        }
    }

    #[test]
    fn text_that_is_not_utf8_is_located() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("n.room");
        std::fs::write(&path, b"###\n#^\xff\n###\n").unwrap();
        let e = read(&path).unwrap_err();
        assert_eq!((e.at, &e.kind), (Some((2, 3)), &RoomFileErrorKind::NotUtf8));
    }

    #[test]
    fn an_invisible_character_is_named() {
        let e = parse("\u{feff}###\n#^#\n###\n", "b.room").unwrap_err();
        assert_eq!(e.at, Some((1, 1)));
        assert!(
            e.to_string().contains("'\\u{feff}' (a byte-order mark"),
            "{e}"
        );
        let e = parse("###\n#^\t\n###\n", "t.room").unwrap_err();
        assert!(e.to_string().contains("'\\t' (a tab): a cell is"), "{e}");
    }

    #[test]
    fn files_and_devices_are_read_up_to_a_bound() {
        // Before, /dev/zero was read until memory ran out.
        let e = read(Path::new("/dev/zero")).unwrap_err();
        assert_eq!(e.kind, RoomFileErrorKind::TooLarge);
        assert!(
            e.to_string()
                .ends_with("larger than 64 MiB, the most a room file may hold"),
            "{e}"
        );
        assert_eq!(
            read(Path::new("/dev/null")).unwrap_err().kind,
            RoomFileErrorKind::Empty
        );
        assert!(matches!(
            read(Path::new("/")).unwrap_err().kind,
            RoomFileErrorKind::Io(_)
        ));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.room");
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(MAX_FILE_BYTES + 1).unwrap();
        assert_eq!(read(&path).unwrap_err().kind, RoomFileErrorKind::TooLarge);
    }

    /// Each file of the conformance fixtures' `bad-rooms/` is refused at the line
    /// `EXPECTED.md` gives, with its words in the message.
    #[test]
    fn bad_room_fixtures_are_refused_as_expected() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("testdata/fixtures/bad-rooms");
        let expected = std::fs::read_to_string(dir.join("EXPECTED.md")).unwrap();
        let mut checked = 0;
        for row in expected.lines().filter(|l| l.contains(".room")) {
            let fields: Vec<&str> = row.split('|').map(str::trim).collect();
            let (file, line, about) = (fields[1], fields[2], fields[3]);
            let err = read(&dir.join(file)).expect_err(file);
            let msg = err.to_string();
            assert!(
                msg.starts_with(&dir.join(file).display().to_string()),
                "{msg}"
            );
            match line {
                "-" => assert_eq!(err.at, None, "{msg}"),
                n => {
                    let n: usize = n.parse().unwrap();
                    assert_eq!(err.at.map(|a| a.0), Some(n), "{msg}");
                    assert!(msg.contains(&format!(":{n}:")), "{msg}");
                }
            }
            assert!(msg.contains(about), "{file}: {msg:?} lacks {about:?}");
            checked += 1;
        }
        assert_eq!(checked, 7);
    }

    use proptest::prelude::*;

    proptest! {
        /// Any text is a room or an error that points inside the text.
        #[test]
        fn arbitrary_text_is_a_room_or_a_located_error(text in "[#.^>v<; \\nx\\r]{0,200}|\\PC{0,80}") {
            match parse(&text, "f.room") {
                Ok(room) => {
                    let again = to_text(&room, &[]);
                    prop_assert_eq!(parse(&again, "g.room").unwrap(), room);
                }
                Err(e) => {
                    prop_assert!(e.to_string().starts_with("f.room"));
                    if let Some((line, col)) = e.at {
                        prop_assert!(line >= 1 && col >= 1);
                        prop_assert!(line <= text.split('\n').count() + 1, "{} in {:?}", e, text);
                    }
                }
            }
        }

        /// Every generated room round-trips through the file format.
        #[test]
        fn generated_rooms_round_trip(seed in any::<u64>(), index in 0u64..1000) {
            let room = crate::generator::generate(seed, index).room;
            let text = to_text(&room, &["generated".into()]);
            prop_assert_eq!(parse(&text, "gen.room").unwrap(), room);
        }
    }
}
