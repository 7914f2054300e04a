//! The furniture catalogue of the room generator: 17 pieces, embedded as project data.

use std::sync::LazyLock;

/// The catalogue text, the same file as the spec's `furniture.txt`.
pub const CATALOGUE_TEXT: &str = include_str!("furniture.txt");

/// One piece of furniture: `#` cells become obstacles, `.` cells stay free.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Piece {
    pub name: String,
    pub rows: usize,
    pub cols: usize,
    /// Row-major: true where the piece occupies the cell.
    pub cells: Vec<bool>,
}

impl Piece {
    pub fn occupies(&self, row: usize, col: usize) -> bool {
        self.cells[row * self.cols + col]
    }

    /// The piece turned 90 degrees clockwise `quarter_turns` times.
    pub fn rotated(&self, quarter_turns: u32) -> Piece {
        let mut p = self.clone();
        for _ in 0..quarter_turns % 4 {
            let (rows, cols) = (p.cols, p.rows);
            let mut cells = vec![false; rows * cols];
            for r in 0..rows {
                for c in 0..cols {
                    // Clockwise: new (r, c) is old (old_rows - 1 - c, r).
                    cells[r * cols + c] = p.occupies(p.rows - 1 - c, r);
                }
            }
            p = Piece {
                name: p.name,
                rows,
                cols,
                cells,
            };
        }
        p
    }
}

/// The 17 pieces, in file order.
pub fn catalogue() -> &'static [Piece] {
    static PIECES: LazyLock<Vec<Piece>> =
        LazyLock::new(|| parse(CATALOGUE_TEXT).expect("the embedded catalogue is valid"));
    &PIECES
}

/// Parses catalogue text: `[name]` blocks of `#`/`.` rows ended by a blank line.
pub(crate) fn parse(text: &str) -> Result<Vec<Piece>, String> {
    let mut pieces = Vec::new();
    let mut current: Option<(String, Vec<Vec<bool>>)> = None;
    let finish = |cur: Option<(String, Vec<Vec<bool>>)>, out: &mut Vec<Piece>| {
        if let Some((name, rows)) = cur {
            if rows.is_empty() {
                return Err(format!("piece {name} has no rows"));
            }
            let cols = rows[0].len();
            if rows.iter().any(|r| r.len() != cols) {
                return Err(format!("piece {name} has rows of different lengths"));
            }
            out.push(Piece {
                name,
                rows: rows.len(),
                cols,
                cells: rows.concat(),
            });
        }
        Ok(())
    };
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end();
        if line.starts_with(';') {
            continue;
        }
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            finish(current.take(), &mut pieces)?;
            current = Some((name.to_string(), Vec::new()));
        } else if line.is_empty() {
            finish(current.take(), &mut pieces)?;
        } else {
            let (_, rows) = current
                .as_mut()
                .ok_or_else(|| format!("line {}: a row outside any piece", i + 1))?;
            let row = line
                .chars()
                .map(|c| match c {
                    '#' => Ok(true),
                    '.' => Ok(false),
                    _ => Err(format!("line {}: unexpected {c:?}", i + 1)),
                })
                .collect::<Result<Vec<bool>, String>>()?;
            rows.push(row);
        }
    }
    finish(current.take(), &mut pieces)?;
    Ok(pieces)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_has_the_seventeen_pieces() {
        let pieces = catalogue();
        assert_eq!(pieces.len(), 17);
        assert_eq!(pieces[0].name, "bed-double");
        assert_eq!((pieces[0].rows, pieces[0].cols), (4, 6));
        let corner = pieces.iter().find(|p| p.name == "corner-desk").unwrap();
        assert_eq!(corner.cells.iter().filter(|&&c| c).count(), 6);
        assert!(pieces.iter().all(|p| p.cells.iter().any(|&c| c)));
    }

    #[test]
    fn rotation_turns_clockwise() {
        let corner = catalogue()
            .iter()
            .find(|p| p.name == "corner-desk")
            .unwrap();
        // ####      ###
        // #...  ->  ..#
        // #...      ..#
        //           ..#
        let r = corner.rotated(1);
        assert_eq!((r.rows, r.cols), (4, 3));
        let text: Vec<String> = (0..r.rows)
            .map(|row| {
                (0..r.cols)
                    .map(|c| if r.occupies(row, c) { '#' } else { '.' })
                    .collect()
            })
            .collect();
        assert_eq!(text, ["###", "..#", "..#", "..#"]);
        assert_eq!(corner.rotated(4), *corner);
        assert_eq!(corner.rotated(1).rotated(3), *corner);
    }
}
