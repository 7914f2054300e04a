//! A room: which cells are obstacles, where the base is and which way it faces.

use crate::geometry::{Heading, Pos};
use thiserror::Error;

/// An enclosed, connected room with a base. Construct with [`Room::new`], which
/// checks every invariant of the spec, so a `Room` is always a valid one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Room {
    rows: usize,
    cols: usize,
    obstacle: Vec<bool>,
    base: Pos,
    heading: Heading,
    free: usize,
}

/// Why a grid is not a valid room. Positions are 0-based (row, col).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RoomError {
    #[error("the grid is {rows}x{cols}: a room needs at least 3x3 cells")]
    TooSmall { rows: usize, cols: usize },
    #[error("the grid has {got} cells but is {rows}x{cols}")]
    WrongCellCount {
        rows: usize,
        cols: usize,
        got: usize,
    },
    #[error("the base {0} is outside the grid or on an obstacle")]
    BaseNotFree(Pos),
    #[error("free cell on the border at {0}: enclose the room in '#'")]
    FreeOnBorder(Pos),
    #[error("free cell {0} is unreachable from the base")]
    Unreachable(Pos),
}

impl Room {
    /// A room from a row-major obstacle map, checked against the spec: enclosed
    /// by obstacles, base on a free cell, every free cell reachable from it.
    pub fn new(
        rows: usize,
        cols: usize,
        obstacle: Vec<bool>,
        base: Pos,
        heading: Heading,
    ) -> Result<Room, RoomError> {
        if obstacle.len() != rows * cols {
            return Err(RoomError::WrongCellCount {
                rows,
                cols,
                got: obstacle.len(),
            });
        }
        // Before the size: in a grid under 3x3 every cell is on the border,
        // and a free one there is what can be located.
        for row in 0..rows {
            for col in 0..cols {
                let border = row == 0 || col == 0 || row == rows - 1 || col == cols - 1;
                if border && !obstacle[row * cols + col] {
                    return Err(RoomError::FreeOnBorder(Pos::new(row, col)));
                }
            }
        }
        if rows < 3 || cols < 3 {
            return Err(RoomError::TooSmall { rows, cols });
        }
        if base.row >= rows || base.col >= cols || obstacle[base.row * cols + base.col] {
            return Err(RoomError::BaseNotFree(base));
        }
        let reached = flood_fill(rows, cols, &obstacle, base);
        if let Some(i) = (0..rows * cols).find(|&i| !obstacle[i] && !reached[i]) {
            return Err(RoomError::Unreachable(Pos::new(i / cols, i % cols)));
        }
        let free = obstacle.iter().filter(|&&o| !o).count();
        Ok(Room {
            rows,
            cols,
            obstacle,
            base,
            heading,
            free,
        })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    pub fn base(&self) -> Pos {
        self.base
    }

    /// The robot's heading at the start of an episode.
    pub fn heading(&self) -> Heading {
        self.heading
    }

    /// The number of free cells, base included.
    pub fn free_cells(&self) -> usize {
        self.free
    }

    /// Whether `p` is an obstacle; cells outside the grid count as obstacles.
    pub fn is_obstacle(&self, p: Pos) -> bool {
        p.row >= self.rows || p.col >= self.cols || self.obstacle[p.row * self.cols + p.col]
    }

    /// The row-major obstacle map.
    pub fn obstacles(&self) -> &[bool] {
        &self.obstacle
    }
}

/// Marks every cell 4-connected to `start` through non-obstacle cells.
pub(crate) fn flood_fill(rows: usize, cols: usize, obstacle: &[bool], start: Pos) -> Vec<bool> {
    let mut seen = vec![false; rows * cols];
    let mut stack = vec![start.row * cols + start.col];
    seen[start.row * cols + start.col] = true;
    while let Some(i) = stack.pop() {
        let (r, c) = (i / cols, i % cols);
        let mut visit = |j: usize| {
            if !obstacle[j] && !seen[j] {
                seen[j] = true;
                stack.push(j);
            }
        };
        if r > 0 {
            visit(i - cols);
        }
        if r + 1 < rows {
            visit(i + cols);
        }
        if c > 0 {
            visit(i - 1);
        }
        if c + 1 < cols {
            visit(i + 1);
        }
    }
    seen
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(text: &str) -> (usize, usize, Vec<bool>) {
        let lines: Vec<&str> = text.lines().collect();
        let cols = lines[0].len();
        let cells = lines
            .iter()
            .flat_map(|l| l.chars().map(|c| c == '#'))
            .collect();
        (lines.len(), cols, cells)
    }

    #[test]
    fn checks_border_base_and_reachability() {
        let (r, c, g) = grid("#####\n#...#\n#####");
        let room = Room::new(r, c, g.clone(), Pos::new(1, 1), Heading::E).unwrap();
        assert_eq!(room.free_cells(), 3);
        assert!(room.is_obstacle(Pos::new(0, 0)));
        assert!(room.is_obstacle(Pos::new(9, 9)));
        assert_eq!(
            Room::new(r, c, g.clone(), Pos::new(0, 1), Heading::E),
            Err(RoomError::BaseNotFree(Pos::new(0, 1)))
        );
        let (r, c, g) = grid("#####\n#.#.#\n#####");
        assert_eq!(
            Room::new(r, c, g, Pos::new(1, 1), Heading::E),
            Err(RoomError::Unreachable(Pos::new(1, 3)))
        );
        let (r, c, g) = grid("#####\n#....\n#####");
        assert_eq!(
            Room::new(r, c, g, Pos::new(1, 1), Heading::E),
            Err(RoomError::FreeOnBorder(Pos::new(1, 4)))
        );
    }
}
