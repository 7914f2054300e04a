//! Rooms unlike the paper's, to test agents out of distribution: rooms joined
//! by doors, L and U shapes, dense clutter and a 28x28 hall (`ood:N@SEED`).
//!
//! The paper's generator makes one rectangle of 10 to 20 cells a side with a
//! few furniture pieces. Each family here breaks one of its habits: walls
//! inside the room, a room that is not a rectangle, many small obstacles, and
//! a room larger than any generated one. Like generated rooms, the base is
//! against a wall (the south one), facing away from it, and every free cell
//! is reachable from it.

use crate::geometry::{Heading, Pos};
use crate::rng::{SweepRng, derive_seed};
use crate::room::Room;

/// The families, in the order `ood` sets cycle through them.
pub const FAMILIES: [&str; 5] = ["doors", "l-shape", "u-shape", "clutter", "hall"];

/// Room `index` of the set seeded `seed`: family `index % 5`.
pub fn ood_room(seed: u64, index: u64) -> Room {
    let mut rng = SweepRng::new(derive_seed(seed, &[0x006f_6f64, index]));
    let mut g = match index % FAMILIES.len() as u64 {
        0 => doors(&mut rng),
        1 => l_shape(&mut rng),
        2 => u_shape(&mut rng),
        3 => clutter(&mut rng),
        _ => hall(&mut rng),
    };
    g.finish(&mut rng)
}

/// The family of room `index`.
pub fn family(index: u64) -> &'static str {
    FAMILIES[(index % FAMILIES.len() as u64) as usize]
}

struct Grid {
    rows: usize,
    cols: usize,
    wall: Vec<bool>,
}

impl Grid {
    /// An empty rectangle inside its border.
    fn open(rows: usize, cols: usize) -> Grid {
        let wall = (0..rows * cols)
            .map(|i| {
                let (r, c) = (i / cols, i % cols);
                r == 0 || c == 0 || r == rows - 1 || c == cols - 1
            })
            .collect();
        Grid { rows, cols, wall }
    }

    fn set(&mut self, r: usize, c: usize, wall: bool) {
        self.wall[r * self.cols + c] = wall;
    }

    fn fill(&mut self, rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        for r in rows {
            for c in cols.clone() {
                self.set(r, c, true);
            }
        }
    }

    /// Base on a free cell against the south wall, facing north; free cells
    /// it cannot reach become walls.
    fn finish(&mut self, rng: &mut SweepRng) -> Room {
        let r = self.rows - 2;
        let free = |c: usize| !self.wall[r * self.cols + c];
        let mut candidates: Vec<usize> = (1..self.cols - 1)
            .filter(|&c| free(c) && !self.wall[(r - 1) * self.cols + c])
            .collect();
        if candidates.is_empty() {
            // Clutter can wall the whole row above (about once in 10^9
            // rooms): then any free cell of the south row, which every
            // layout keeps clear.
            candidates = (1..self.cols - 1).filter(|&c| free(c)).collect();
        }
        let c = candidates[rng.index(candidates.len())];
        let base = Pos::new(r, c);
        let reached = crate::room::flood_fill(self.rows, self.cols, &self.wall, base);
        for (w, &seen) in self.wall.iter_mut().zip(&reached) {
            if !seen {
                *w = true;
            }
        }
        Room::new(self.rows, self.cols, self.wall.clone(), base, Heading::N)
            .expect("ood rooms are enclosed and connected by construction")
    }
}

fn between(rng: &mut SweepRng, lo: usize, hi: usize) -> usize {
    lo + rng.index(hi - lo + 1)
}

/// Four rooms: a wall across and a wall down, a door in each of the four
/// wall segments.
fn doors(rng: &mut SweepRng) -> Grid {
    let (rows, cols) = (between(rng, 18, 26), between(rng, 18, 26));
    let mut g = Grid::open(rows, cols);
    let across = between(rng, 6, rows - 7);
    let down = between(rng, 6, cols - 7);
    g.fill(across..across + 1, 1..cols - 1);
    g.fill(1..rows - 1, down..down + 1);
    let door_a = between(rng, 1, down - 1);
    let door_b = between(rng, down + 1, cols - 2);
    let door_c = between(rng, 1, across - 1);
    let door_d = between(rng, across + 1, rows - 2);
    g.set(across, door_a, false);
    g.set(across, door_b, false);
    g.set(door_c, down, false);
    g.set(door_d, down, false);
    g
}

/// A rectangle with its north-west or north-east quarter (or so) missing.
fn l_shape(rng: &mut SweepRng) -> Grid {
    let (rows, cols) = (between(rng, 14, 24), between(rng, 14, 24));
    let mut g = Grid::open(rows, cols);
    let (cut_r, cut_c) = (
        between(rng, rows * 2 / 5, rows * 3 / 5),
        between(rng, cols * 2 / 5, cols * 3 / 5),
    );
    if rng.index(2) == 0 {
        g.fill(1..cut_r, 1..cut_c);
    } else {
        g.fill(1..cut_r, cols - 1 - cut_c..cols - 1);
    }
    g
}

/// A rectangle with a notch cut from the middle of its north side.
fn u_shape(rng: &mut SweepRng) -> Grid {
    let (rows, cols) = (between(rng, 14, 24), between(rng, 15, 24));
    let mut g = Grid::open(rows, cols);
    let width = between(rng, cols / 4, cols / 2);
    let depth = between(rng, rows / 3, rows * 3 / 5);
    let left = (cols - width) / 2;
    g.fill(1..depth, left..left + width);
    g
}

/// A small room strewn with single-cell obstacles (about 15 % of it).
fn clutter(rng: &mut SweepRng) -> Grid {
    let (rows, cols) = (between(rng, 12, 18), between(rng, 12, 18));
    let mut g = Grid::open(rows, cols);
    // Keep the south row clear so that the base has a wall-side spot.
    for r in 1..rows - 2 {
        for c in 1..cols - 1 {
            if rng.index(100) < 15 {
                g.set(r, c, true);
            }
        }
    }
    g
}

/// A 28x28 hall with a few 2x2 pillars in a grid.
fn hall(rng: &mut SweepRng) -> Grid {
    let mut g = Grid::open(28, 28);
    let spacing = between(rng, 6, 9);
    let offset = between(rng, 4, spacing);
    let mut r = offset;
    while r + 2 < 26 {
        let mut c = offset;
        while c + 2 < 27 {
            g.fill(r..r + 2, c..c + 2);
            c += spacing;
        }
        r += spacing;
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_base_is_found_when_clutter_walls_the_row_above_the_south_one() {
        let mut g = Grid::open(12, 12);
        g.fill(9..10, 1..11);
        let room = g.finish(&mut SweepRng::new(1));
        assert_eq!(room.base().row, 10);
    }

    #[test]
    fn every_family_makes_valid_rooms_reproducibly() {
        let mut sizes = Vec::new();
        for i in 0..100 {
            let room = ood_room(7, i);
            assert_eq!(room, ood_room(7, i), "room {i} is reproducible");
            // Base against the south wall, facing away from it.
            assert_eq!(room.heading(), Heading::N);
            assert_eq!(room.base().row, room.rows() - 2);
            assert!(room.free_cells() >= 60, "room {i}: {}", room.free_cells());
            sizes.push((family(i), room.rows(), room.cols()));
        }
        assert!(
            sizes
                .iter()
                .any(|&(f, r, c)| f == "hall" && (r, c) == (28, 28))
        );
        assert_ne!(ood_room(7, 0), ood_room(8, 0));
    }
}
