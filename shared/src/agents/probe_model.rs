//! The frontier planner's model of an unknown cell: how likely a probe finds it free.
//!
//! A network with one hidden layer of 48 ReLU units over binary features of
//! what the robot knows near the probed cell: a 9x9 window of the belief map
//! around it, turned so that the probe direction is up; three summaries of the
//! line across the probe (how many bumped cells lie on it, the nearest one, and
//! how long a strip of unknown cells beside visited ones it belongs to); the
//! size of the unknown region it belongs to; and how far the visited cells
//! extend. Straight lines of bumps are walls; cells flanked by visited cells
//! are gaps; the model learns how much each counts from the generator's rooms. The weights in `probe_weights.rs` are fitted by
//! `cargo run --release -p shared --example fit_probe_model` (see there).

use crate::env::Belief;
use crate::geometry::{Heading, Pos};

/// Side of the window around the probed cell.
pub const SIDE: usize = 9;
const HALF: isize = (SIDE / 2) as isize;
const CELLS: usize = SIDE * SIDE;
/// Feature layout: bias, obstacle flags, free flags, line count, nearest, strip.
pub const OBSTACLE_AT: usize = 1;
pub const FREE_AT: usize = OBSTACLE_AT + CELLS;
pub const LINE_AT: usize = FREE_AT + CELLS;
pub const LINE_MAX: usize = 8;
pub const NEAR_AT: usize = LINE_AT + LINE_MAX + 1;
pub const NEAR_MAX: usize = 7;
pub const STRIP_AT: usize = NEAR_AT + NEAR_MAX;
pub const STRIP_MAX: usize = 6;
pub const REGION_AT: usize = STRIP_AT + STRIP_MAX + 1;
/// Unknown regions larger than this count as unbounded.
pub const REGION_MAX: usize = 16;
/// Whether the probe reaches past every visited cell along its direction, by
/// how far the visited cells already extend on that axis (generated rooms are
/// 10 to 20 cells inside: past an extent of 20, there is only wall; a room
/// whose visited cells already span more is not one of them).
pub const EXTENT_AT: usize = REGION_AT + REGION_MAX + 1;
const EXTENT_BUCKETS: usize = 13;
/// The largest interior side of a generated room (the spec's 10..=20).
const GENERATED_SIDE_MAX: usize = 20;
/// The extent bucket of a probe in a room larger than any generated one: an
/// extent of 14, mid-way through the generator's range (measured: buckets 0
/// to 8 all cover a 298-cell corridor; 5 takes the fewest steps on
/// `ood:1000@777`).
const OVERSIZE_BUCKET: usize = 5;
/// Number of features.
pub const FEATURES: usize = EXTENT_AT + 2 * EXTENT_BUCKETS;
/// How far along the line across the probe the model looks.
const LINE_REACH: usize = 20;

/// Read access to a belief map, so the model serves the planner's copy and tests alike.
pub trait BeliefMap {
    fn size(&self) -> (usize, usize);
    fn at(&self, p: Pos) -> Belief;
    /// The bounding box of the known-free cells: rows, then columns, inclusive.
    fn free_bounds(&self) -> (usize, usize, usize, usize);
}

/// The bounding box of the known-free cells of `map`, by scanning it.
pub fn scan_free_bounds(map: &impl BeliefMap) -> (usize, usize, usize, usize) {
    let (rows, cols) = map.size();
    let mut b = (usize::MAX, 0, usize::MAX, 0);
    for r in 0..rows {
        for c in 0..cols {
            if map.at(Pos::new(r, c)).is_free() {
                b = (b.0.min(r), b.1.max(r), b.2.min(c), b.3.max(c));
            }
        }
    }
    b
}

fn offset(p: Pos, dr: isize, dc: isize, (rows, cols): (usize, usize)) -> Option<Pos> {
    let r = p.row.checked_add_signed(dr)?;
    let c = p.col.checked_add_signed(dc)?;
    (r < rows && c < cols).then_some(Pos::new(r, c))
}

/// The active features of probing `q` towards `h` (each has value 1), mirrored
/// left-right if `mirror`. Pushes indices into `out` (cleared first).
pub fn active_features(map: &impl BeliefMap, q: Pos, h: Heading, mirror: bool, out: &mut Vec<u16>) {
    out.clear();
    out.push(0);
    let size = map.size();
    let (ar, ac) = h.delta();
    let (rr, rc) = h.right().delta();
    let belief = |du: isize, dv: isize| {
        offset(q, -du * ar + dv * rr, -du * ac + dv * rc, size)
            .map_or(Belief::Unknown, |p| map.at(p))
    };
    for i in 0..SIDE {
        for j in 0..SIDE {
            let (du, dv) = (i as isize - HALF, j as isize - HALF);
            let k = i * SIDE + if mirror { SIDE - 1 - j } else { j };
            match belief(du, dv) {
                Belief::Obstacle => out.push((OBSTACLE_AT + k) as u16),
                Belief::Free | Belief::Base => out.push((FREE_AT + k) as u16),
                Belief::Unknown => {}
            }
        }
    }
    // Along the line across the probe, each way: bumped cells (through
    // unknown and bumped cells, stopping at a visited one), the nearest of
    // them, and the strip of unknown cells whose inner side is visited.
    let (mut count, mut nearest, mut strip) = (0, NEAR_MAX, 0);
    for dir in [-1isize, 1] {
        let mut strip_open = true;
        for k in 1..=LINE_REACH as isize {
            match belief(0, dir * k) {
                Belief::Obstacle => {
                    count += 1;
                    nearest = nearest.min(k as usize);
                    strip_open = false;
                }
                Belief::Unknown => {
                    if strip_open && belief(1, dir * k).is_free() {
                        strip += 1;
                    } else {
                        strip_open = false;
                    }
                }
                _ => break,
            }
        }
    }
    out.push((LINE_AT + count.min(LINE_MAX)) as u16);
    out.push((NEAR_AT + nearest.min(NEAR_MAX) - 1) as u16);
    out.push((STRIP_AT + strip.min(STRIP_MAX)) as u16);
    out.push((REGION_AT + unknown_region(map, q) - 1) as u16);
    let (r0, r1, c0, c1) = map.free_bounds();
    let (beyond, extent) = match h {
        Heading::N => (q.row < r0, r1.saturating_sub(q.row) + 1),
        Heading::S => (q.row > r1, q.row.saturating_sub(r0) + 1),
        Heading::W => (q.col < c0, c1.saturating_sub(q.col) + 1),
        Heading::E => (q.col > c1, q.col.saturating_sub(c0) + 1),
    };
    let span = match h {
        Heading::N | Heading::S => (r1 + 1).saturating_sub(r0),
        Heading::E | Heading::W => (c1 + 1).saturating_sub(c0),
    };
    // The extent says "past 20 there is only wall" because no generated room
    // is larger. Once the visited cells span more than that, the room is not
    // one of them and the prior is refuted: score the probe as in a room of
    // middling size, or the planner bumps both side walls of every cell of a
    // long corridor (BENCHMARKS.md, "The frontier planner in rooms larger than
    // any generated one").
    let bucket = if span > GENERATED_SIDE_MAX {
        OVERSIZE_BUCKET
    } else {
        // Counted with the probed cell: 11 means 10 visited rows plus it.
        extent.saturating_sub(9).min(EXTENT_BUCKETS - 1)
    };
    out.push((EXTENT_AT + usize::from(beyond) * EXTENT_BUCKETS + bucket) as u16);
}

/// Size of the 4-connected region of unknown cells around `q`, up to
/// `REGION_MAX + 1`; a region reaching the edge of the map counts as
/// unbounded (`REGION_MAX + 1`): beyond the map the robot knows nothing either.
fn unknown_region(map: &impl BeliefMap, q: Pos) -> usize {
    let size = map.size();
    let mut seen: [Pos; REGION_MAX + 1] = [q; REGION_MAX + 1];
    let mut len = 1;
    let mut head = 0;
    while head < len {
        let p = seen[head];
        head += 1;
        if p.row == 0 || p.col == 0 || p.row + 1 == size.0 || p.col + 1 == size.1 {
            return REGION_MAX + 1;
        }
        for h in Heading::ALL {
            let Some(n) = p.step(h) else { continue };
            if map.at(n) == Belief::Unknown && !seen[..len].contains(&n) {
                if len == REGION_MAX + 1 {
                    return REGION_MAX + 1;
                }
                seen[len] = n;
                len += 1;
            }
        }
    }
    len
}

/// Hidden units of the network.
pub const HIDDEN: usize = 48;
/// Parameters: input weights (`FEATURES` rows of `HIDDEN`; feature 0, always
/// on, is the hidden bias), output weights, output bias.
pub const PARAMS: usize = FEATURES * HIDDEN + HIDDEN + 1;

/// A one-hidden-layer ReLU network over the (binary, sparse) features,
/// giving the probability that the probed cell is an obstacle.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub params: Vec<f32>,
}

impl Model {
    pub fn new(params: &[f32]) -> Model {
        assert_eq!(
            params.len(),
            PARAMS,
            "a probe model has {PARAMS} parameters"
        );
        Model {
            params: params.to_vec(),
        }
    }

    /// Small random weights, for a first fit.
    pub fn random(rng: &mut crate::SweepRng) -> Model {
        let scale = (2.0 / 50.0f64).sqrt();
        let params = (0..PARAMS)
            .map(|_| ((rng.unit_f64() * 2.0 - 1.0) * scale) as f32)
            .collect();
        Model { params }
    }

    fn hidden(&self, active: &[u16], out: &mut [f32; HIDDEN]) {
        *out = [0.0; HIDDEN];
        for &i in active {
            let row = &self.params[i as usize * HIDDEN..(i as usize + 1) * HIDDEN];
            for (o, w) in out.iter_mut().zip(row) {
                *o += w;
            }
        }
    }

    fn logit(&self, h: &[f32; HIDDEN]) -> f32 {
        let out = &self.params[FEATURES * HIDDEN..];
        let mut z = out[HIDDEN];
        for (x, w) in h.iter().zip(out) {
            z += x.max(0.0) * w;
        }
        z
    }

    /// P(obstacle) for the active features.
    pub fn p_obstacle(&self, active: &[u16]) -> f32 {
        let mut h = [0.0; HIDDEN];
        self.hidden(active, &mut h);
        // `libm`, not the platform's: the planner's choices, and the hint
        // bytes it gives, are the same on every machine.
        1.0 / (1.0 + libm::expf(-self.logit(&h)))
    }

    /// Adds the log-loss gradient of one sample to `grad`; returns its loss.
    pub fn backward(&self, active: &[u16], obstacle: bool, grad: &mut [f32]) -> f64 {
        let mut h = [0.0; HIDDEN];
        self.hidden(active, &mut h);
        let z = self.logit(&h);
        let p = 1.0 / (1.0 + libm::expf(-z));
        let y = if obstacle { 1.0 } else { 0.0 };
        let dz = p - y;
        let out = FEATURES * HIDDEN;
        grad[out + HIDDEN] += dz;
        for j in 0..HIDDEN {
            if h[j] > 0.0 {
                grad[out + j] += dz * h[j];
                let dh = dz * self.params[out + j];
                for &i in active {
                    grad[i as usize * HIDDEN + j] += dh;
                }
            }
        }
        let p = f64::from(p).clamp(1e-7, 1.0 - 1e-7);
        if obstacle { -p.ln() } else { -(1.0 - p).ln() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Grid(Vec<Vec<Belief>>);

    impl BeliefMap for Grid {
        fn size(&self) -> (usize, usize) {
            (self.0.len(), self.0[0].len())
        }
        fn at(&self, p: Pos) -> Belief {
            self.0[p.row][p.col]
        }
        fn free_bounds(&self) -> (usize, usize, usize, usize) {
            scan_free_bounds(self)
        }
    }

    fn grid(rows: &[&str]) -> Grid {
        Grid(
            rows.iter()
                .map(|r| {
                    r.chars()
                        .map(|c| match c {
                            '#' => Belief::Obstacle,
                            '.' => Belief::Free,
                            _ => Belief::Unknown,
                        })
                        .collect()
                })
                .collect(),
        )
    }

    #[test]
    fn features_see_walls_across_the_probe_and_mirror() {
        // Probing north from (2, 2) into (1, 2): bumps at (1, 0) and (1, 4).
        let g = grid(&["?????", "#???#", ".....", "?????"]);
        let mut f = Vec::new();
        active_features(&g, Pos::new(1, 2), Heading::N, false, &mut f);
        assert!(f.contains(&((LINE_AT + 2) as u16)));
        assert!(f.contains(&((NEAR_AT + 1) as u16)), "nearest bump 2 away");
        assert!(f.contains(&((STRIP_AT + 2) as u16)), "strips of 1 each way");
        // The robot's own row is visited right behind the probed cell.
        let behind = ((HALF as usize + 1) * SIDE + HALF as usize) as u16;
        assert!(f.contains(&(FREE_AT as u16 + behind)));
        let mut m = Vec::new();
        active_features(&g, Pos::new(1, 2), Heading::N, true, &mut m);
        assert_eq!(f.len(), m.len());
        // Probing south from row 1 is the same picture turned round.
        let turned = grid(&["?????", ".....", "#???#", "?????"]);
        let mut s = Vec::new();
        active_features(&turned, Pos::new(2, 2), Heading::S, true, &mut s);
        f.sort_unstable();
        s.sort_unstable();
        assert_eq!(f, s);
    }

    #[test]
    fn a_room_larger_than_any_generated_one_drops_the_size_prior() {
        assert_eq!(
            GENERATED_SIDE_MAX,
            crate::generator::GeneratorConfig::default().max_side
        );
        let extent_bucket = |visited: usize| {
            // A corridor of `visited` known-free cells, probed eastwards.
            let row = format!("{}?", ".".repeat(visited));
            let g = grid(&[&"?".repeat(visited + 1), &row, &"?".repeat(visited + 1)]);
            let mut f = Vec::new();
            active_features(&g, Pos::new(1, visited), Heading::E, false, &mut f);
            let beyond = (EXTENT_AT + EXTENT_BUCKETS) as u16;
            f.iter()
                .find(|&&i| i >= beyond && i < beyond + EXTENT_BUCKETS as u16)
                .map(|&i| usize::from(i - beyond))
        };
        // Inside the generator's range the extent is the prior it learnt.
        assert_eq!(extent_bucket(12), Some(4));
        assert_eq!(extent_bucket(20), Some(EXTENT_BUCKETS - 1));
        // Past it, the room is not a generated one.
        assert_eq!(extent_bucket(21), Some(OVERSIZE_BUCKET));
        assert_eq!(extent_bucket(200), Some(OVERSIZE_BUCKET));
    }
}
