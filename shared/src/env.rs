//! The coverage environment: one robot, one room, bump sensing, the paper's reward.
//!
//! The hot loop of everything in sweep, so it allocates nothing per step. The
//! belief map is kept four times, once per heading, each copy rotated so that
//! the robot's egocentric 9x9 window is nine contiguous 9-cell runs: building
//! an observation is a copy, never a gather. A belief change (one cell per
//! move or bump) writes all four copies.

use crate::geometry::{Action, Heading, Pos};
use crate::room::Room;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The paper's step limit: one hour.
pub const DEFAULT_MAX_STEPS: u32 = 1800;
/// The longest episode any command runs: over 500 hours of robot time. A
/// traced episode holds about 30 bytes a step, and nothing checks for a stop
/// inside an episode, so the bound keeps both in reach.
pub const MAX_STEPS: u32 = 1_000_000;
/// The observation window's side.
pub const WINDOW: usize = 9;
/// Cells in the window.
pub const WINDOW_CELLS: usize = WINDOW * WINDOW;
/// The flat observation: window, row by row, then `t / max_steps`.
pub const OBS_LEN: usize = WINDOW_CELLS + 1;
/// Margin of unknown cells around every belief copy, so a window never leaves it.
const PAD: usize = WINDOW / 2;

/// A cell of the belief map, with its observation value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(i8)]
pub enum Belief {
    Unknown = -1,
    Free = 0,
    Obstacle = 1,
    Base = 2,
}

impl Belief {
    fn from_i8(v: i8) -> Belief {
        match v {
            0 => Belief::Free,
            1 => Belief::Obstacle,
            2 => Belief::Base,
            _ => Belief::Unknown,
        }
    }

    /// Known to be free (visited, or the base).
    pub fn is_free(self) -> bool {
        matches!(self, Belief::Free | Belief::Base)
    }
}

/// How the observation window is oriented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum View {
    /// Rotated so that the robot's heading is up and its right is right.
    #[default]
    Egocentric,
    /// North up, as the paper describes it (no heading information).
    Allocentric,
}

impl View {
    pub fn name(self) -> &'static str {
        match self {
            View::Egocentric => "egocentric",
            View::Allocentric => "allocentric",
        }
    }
}

impl std::str::FromStr for View {
    type Err = String;
    fn from_str(s: &str) -> Result<View, String> {
        match s {
            "egocentric" => Ok(View::Egocentric),
            "allocentric" => Ok(View::Allocentric),
            _ => Err(format!(
                "unknown view {}: expected egocentric or allocentric",
                crate::error_text::quoted(s)
            )),
        }
    }
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// +1 onto a new cell, -1 on a collision, 0 otherwise.
    pub reward: f32,
    pub collided: bool,
    /// The robot moved onto a cell it had not visited.
    pub new_cell: bool,
    /// The episode is over (complete or timed out).
    pub done: bool,
}

/// How an episode stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Running,
    /// Every free cell visited.
    Complete,
    /// `max_steps` reached first.
    TimedOut,
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EnvError {
    #[error("the episode has ended ({0:?}): reset before stepping again")]
    Finished(Status),
}

/// The simulator. Create once, then [`Env::reset`] for each episode: buffers
/// are reused, so a long run allocates only when rooms get bigger.
#[derive(Debug, Clone)]
pub struct Env {
    rows: usize,
    cols: usize,
    /// Padded row length of the world-frame maps below.
    stride: usize,
    obstacle: Vec<bool>,
    visited: Vec<bool>,
    /// Belief copies, indexed by heading; see `rotated`.
    belief: [Vec<i8>; 4],
    belief_stride: [usize; 4],
    /// Index step of `forward` in the world-frame maps, per heading.
    forward: [isize; 4],
    pos: usize,
    row: usize,
    col: usize,
    heading: Heading,
    base: Pos,
    t: u32,
    max_steps: u32,
    covered: u32,
    free: u32,
    collisions: u32,
    status: Status,
    last_collided: bool,
}

impl Env {
    /// An environment at the start of an episode in `room`.
    pub fn new(room: &Room, max_steps: u32) -> Env {
        let mut env = Env {
            rows: 0,
            cols: 0,
            stride: 0,
            obstacle: Vec::new(),
            visited: Vec::new(),
            belief: Default::default(),
            belief_stride: [0; 4],
            forward: [0; 4],
            pos: 0,
            row: 0,
            col: 0,
            heading: Heading::N,
            base: Pos::new(0, 0),
            t: 0,
            max_steps,
            covered: 0,
            free: 0,
            collisions: 0,
            status: Status::Running,
            last_collided: false,
        };
        env.reset(room, max_steps);
        env
    }

    /// Starts a new episode in `room`, reusing this environment's buffers.
    pub fn reset(&mut self, room: &Room, max_steps: u32) {
        let (rows, cols) = (room.rows(), room.cols());
        self.rows = rows;
        self.cols = cols;
        self.stride = cols + 2 * PAD;
        let padded = (rows + 2 * PAD) * self.stride;
        self.obstacle.clear();
        self.obstacle.resize(padded, true);
        self.visited.clear();
        self.visited.resize(padded, false);
        for (r, row) in room.obstacles().chunks_exact(cols).enumerate() {
            let start = (r + PAD) * self.stride + PAD;
            self.obstacle[start..start + cols].copy_from_slice(row);
        }
        for h in Heading::ALL {
            let (_, bcols) = rotated_dims(h, rows, cols);
            self.belief_stride[h.index()] = bcols + 2 * PAD;
            let map = &mut self.belief[h.index()];
            map.clear();
            map.resize(padded, Belief::Unknown as i8);
            let (dr, dc) = h.delta();
            self.forward[h.index()] = dr * self.stride as isize + dc;
        }
        self.base = room.base();
        self.row = room.base().row;
        self.col = room.base().col;
        self.pos = self.world_index(self.row, self.col);
        self.heading = room.heading();
        self.t = 0;
        self.max_steps = max_steps;
        self.free = room.free_cells() as u32;
        self.covered = 1;
        self.collisions = 0;
        self.last_collided = false;
        self.visited[self.pos] = true;
        self.set_belief(self.row, self.col, Belief::Base);
        self.status = if self.covered == self.free {
            Status::Complete
        } else if max_steps == 0 {
            Status::TimedOut
        } else {
            Status::Running
        };
    }

    /// Takes one action.
    #[inline]
    pub fn step(&mut self, action: Action) -> Result<StepResult, EnvError> {
        if self.status != Status::Running {
            return Err(EnvError::Finished(self.status));
        }
        self.t += 1;
        let mut result = StepResult {
            reward: 0.0,
            collided: false,
            new_cell: false,
            done: false,
        };
        match action {
            Action::Forward => {
                let next = self
                    .pos
                    .wrapping_add_signed(self.forward[self.heading.index()]);
                let (dr, dc) = self.heading.delta();
                let (nr, nc) = (
                    self.row.wrapping_add_signed(dr),
                    self.col.wrapping_add_signed(dc),
                );
                if self.obstacle[next] {
                    result.collided = true;
                    result.reward = -1.0;
                    self.collisions += 1;
                    self.set_belief(nr, nc, Belief::Obstacle);
                } else {
                    self.pos = next;
                    self.row = nr;
                    self.col = nc;
                    if !self.visited[next] {
                        self.visited[next] = true;
                        self.covered += 1;
                        result.new_cell = true;
                        result.reward = 1.0;
                        self.set_belief(nr, nc, Belief::Free);
                    }
                }
            }
            Action::Left => self.heading = self.heading.left(),
            Action::Right => self.heading = self.heading.right(),
        }
        self.last_collided = result.collided;
        if self.covered == self.free {
            self.status = Status::Complete;
        } else if self.t >= self.max_steps {
            self.status = Status::TimedOut;
        }
        result.done = self.status != Status::Running;
        Ok(result)
    }

    /// Writes the 9x9 window of the belief map, row by row.
    #[inline]
    pub fn window(&self, view: View, out: &mut [i8; WINDOW_CELLS]) {
        let h = self.view_heading(view);
        let (map, stride, start) = self.window_origin(h);
        for (u, dst) in out.chunks_exact_mut(WINDOW).enumerate() {
            let at = start + u * stride;
            dst.copy_from_slice(&map[at..at + WINDOW]);
        }
    }

    /// Writes the flat observation: the window as numbers, then `t / max_steps`.
    /// `out` must hold at least [`OBS_LEN`] values.
    #[inline]
    pub fn observe(&self, view: View, out: &mut [f32]) {
        let out = &mut out[..OBS_LEN];
        let h = self.view_heading(view);
        let (map, stride, start) = self.window_origin(h);
        for (u, dst) in out[..WINDOW_CELLS].chunks_exact_mut(WINDOW).enumerate() {
            let at = start + u * stride;
            for (d, &s) in dst.iter_mut().zip(&map[at..at + WINDOW]) {
                *d = f32::from(s);
            }
        }
        out[WINDOW_CELLS] = self.time_input();
    }

    /// `t / max_steps`, the observation's time input.
    pub fn time_input(&self) -> f32 {
        if self.max_steps == 0 {
            1.0
        } else {
            self.t as f32 / self.max_steps as f32
        }
    }

    /// What the robot believes about `p` (unknown outside the grid).
    pub fn belief(&self, p: Pos) -> Belief {
        if p.row >= self.rows || p.col >= self.cols {
            return Belief::Unknown;
        }
        let idx = (p.row + PAD) * self.belief_stride[0] + p.col + PAD;
        Belief::from_i8(self.belief[Heading::N.index()][idx])
    }

    /// Beliefs (as `i8`) along row `row` from column `col`, one per cell of
    /// `out`: unknown outside the grid.
    pub fn belief_span(&self, row: i64, col: i64, out: &mut [i8]) {
        out.fill(Belief::Unknown as i8);
        if row < 0 || row >= self.rows as i64 {
            return;
        }
        // The part of the span inside the grid, copied from the north-up map.
        let from = col.max(0);
        let to = (col + out.len() as i64).min(self.cols as i64);
        if from >= to {
            return;
        }
        let start = (row as usize + PAD) * self.belief_stride[0] + from as usize + PAD;
        let len = (to - from) as usize;
        let at = (from - col) as usize;
        out[at..at + len].copy_from_slice(&self.belief[Heading::N.index()][start..start + len]);
    }

    pub fn pos(&self) -> Pos {
        Pos::new(self.row, self.col)
    }

    pub fn heading(&self) -> Heading {
        self.heading
    }

    pub fn base(&self) -> Pos {
        self.base
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Time steps taken.
    pub fn t(&self) -> u32 {
        self.t
    }

    pub fn max_steps(&self) -> u32 {
        self.max_steps
    }

    /// Visited free cells, base included.
    pub fn covered(&self) -> u32 {
        self.covered
    }

    pub fn free_cells(&self) -> u32 {
        self.free
    }

    pub fn collisions(&self) -> u32 {
        self.collisions
    }

    pub fn status(&self) -> Status {
        self.status
    }

    pub fn is_done(&self) -> bool {
        self.status != Status::Running
    }

    /// Whether the last step bumped.
    pub fn last_collided(&self) -> bool {
        self.last_collided
    }

    /// Visited free cells over all free cells, in `[0, 1]`.
    pub fn coverage(&self) -> f64 {
        f64::from(self.covered) / f64::from(self.free)
    }

    fn world_index(&self, row: usize, col: usize) -> usize {
        (row + PAD) * self.stride + col + PAD
    }

    fn view_heading(&self, view: View) -> Heading {
        match view {
            View::Egocentric => self.heading,
            View::Allocentric => Heading::N,
        }
    }

    /// The belief copy for heading `h`, its stride, and the index of the
    /// window's top-left cell in it.
    #[inline]
    fn window_origin(&self, h: Heading) -> (&[i8], usize, usize) {
        let (r, c) = rotated(h, self.row, self.col, self.rows, self.cols);
        let stride = self.belief_stride[h.index()];
        // With PAD == WINDOW / 2, the padded (r, c) is the window's top left.
        (&self.belief[h.index()], stride, r * stride + c)
    }

    fn set_belief(&mut self, row: usize, col: usize, value: Belief) {
        for h in Heading::ALL {
            let (r, c) = rotated(h, row, col, self.rows, self.cols);
            let idx = (r + PAD) * self.belief_stride[h.index()] + c + PAD;
            self.belief[h.index()][idx] = value as i8;
        }
    }
}

/// Dimensions of the belief copy for heading `h`.
fn rotated_dims(h: Heading, rows: usize, cols: usize) -> (usize, usize) {
    match h {
        Heading::N | Heading::S => (rows, cols),
        Heading::E | Heading::W => (cols, rows),
    }
}

/// Where world cell (row, col) lies in the belief copy for heading `h`.
///
/// The copy's row is minus the cell's distance along `ahead`, its column the
/// distance along `right`, so that egocentric window cell (u, v), which shows
/// `position - du * ahead + dv * right`, sits at copy (R + du, C + dv).
#[inline]
fn rotated(h: Heading, row: usize, col: usize, rows: usize, cols: usize) -> (usize, usize) {
    match h {
        Heading::N => (row, col),
        Heading::E => (cols - 1 - col, row),
        Heading::S => (rows - 1 - row, cols - 1 - col),
        Heading::W => (col, rows - 1 - row),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::room_file;

    fn env(text: &str) -> Env {
        Env::new(&room_file::parse(text, "t.room").unwrap(), 1800)
    }

    /// The spec's formula, cell by cell, against the rotated copies.
    fn window_by_formula(env: &Env, view: View) -> [i8; WINDOW_CELLS] {
        let h = match view {
            View::Egocentric => env.heading(),
            View::Allocentric => Heading::N,
        };
        let (ar, ac) = h.delta();
        let (rr, rc) = h.right().delta();
        let mut out = [0; WINDOW_CELLS];
        for u in 0..WINDOW {
            for v in 0..WINDOW {
                let (du, dv) = (u as isize - 4, v as isize - 4);
                let r = env.pos().row as isize - du * ar + dv * rr;
                let c = env.pos().col as isize - du * ac + dv * rc;
                out[u * WINDOW + v] = if r < 0 || c < 0 {
                    -1
                } else {
                    env.belief(Pos::new(r as usize, c as usize)) as i8
                };
            }
        }
        out
    }

    #[test]
    fn windows_match_the_spec_formula_in_every_heading() {
        let mut e = env("#######\n#.....#\n#.#...#\n#..^..#\n#.....#\n#######\n");
        let script = [
            0, 0, 2, 0, 0, 0, 2, 0, 0, 1, 1, 0, 0, 0, 0, 2, 0, 0, 2, 0, 0,
        ];
        for a in script {
            e.step(Action::from_index(a).unwrap()).unwrap();
            for view in [View::Egocentric, View::Allocentric] {
                let mut w = [0; WINDOW_CELLS];
                e.window(view, &mut w);
                assert_eq!(w, window_by_formula(&e, view), "{view:?} at t={}", e.t());
                let mut f = [0.0; OBS_LEN];
                e.observe(view, &mut f);
                assert!(w.iter().zip(&f).all(|(&a, &b)| f32::from(a) == b));
                assert_eq!(f[WINDOW_CELLS], e.t() as f32 / 1800.0);
            }
        }
    }

    #[test]
    fn finishing_is_final_and_reset_restarts() {
        let room = room_file::parse("#####\n#>..#\n#####\n", "t.room").unwrap();
        let mut e = Env::new(&room, 1800);
        assert!(e.step(Action::Forward).unwrap().new_cell);
        let last = e.step(Action::Forward).unwrap();
        assert!(last.done && last.reward == 1.0);
        assert_eq!(e.status(), Status::Complete);
        assert_eq!(
            e.step(Action::Left),
            Err(EnvError::Finished(Status::Complete))
        );
        e.reset(&room, 1);
        assert_eq!((e.t(), e.covered(), e.pos()), (0, 1, Pos::new(1, 1)));
        assert!(e.step(Action::Left).unwrap().done);
        assert_eq!(e.status(), Status::TimedOut);
    }
}
