//! The belief map and pose of a real robot, rebuilt from what it reports.
//!
//! A robot that has no simulator tells us, after each command, whether it
//! moved or bumped. That is all the [`Env`](crate::Env) lets an agent know,
//! so the tracker can build the very observation the simulator would have
//! built, without knowing the room: positions are relative to the base, and
//! a cell nobody has stood on or bumped into is unknown, just as a cell
//! outside the grid is in the simulator.
//!
//! The map is sparse (a hash map of known cells): a client can drive the
//! robot anywhere, and memory must grow with the cells it learns, not with
//! the area it could reach.

use crate::env::{Belief, Status, StepResult, View, WINDOW, WINDOW_CELLS};
use crate::geometry::{Action, Heading};
use std::collections::HashMap;
use thiserror::Error;

/// What the robot reports after a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Outcome {
    /// `forward`, and it moved one cell.
    Moved,
    /// `forward`, and the bumper fired: it did not move.
    Bumped,
    /// A turn, done.
    Turned,
}

impl Outcome {
    /// What a robot reports after `action` had `result` in the simulator.
    pub fn of(action: Action, result: &StepResult) -> Outcome {
        match action {
            Action::Forward if result.collided => Outcome::Bumped,
            Action::Forward => Outcome::Moved,
            _ => Outcome::Turned,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Outcome::Moved => "moved",
            Outcome::Bumped => "bumped",
            Outcome::Turned => "turned",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TrackError {
    #[error("the episode has ended ({0:?})")]
    Finished(Status),
    #[error(
        "a {} cannot have {}: a forward moves or bumps, a turn turns",
        command_name(*action),
        outcome.name()
    )]
    Mismatch { action: Action, outcome: Outcome },
}

/// An action as a robot's command is said.
fn command_name(a: Action) -> &'static str {
    match a {
        Action::Forward => "forward",
        Action::Left => "turn left",
        Action::Right => "turn right",
    }
}

/// One known cell.
#[derive(Debug, Clone, Copy)]
struct Cell {
    belief: Belief,
    visited: bool,
}

/// Pose, clock and belief map of one episode on a real robot.
#[derive(Debug, Clone)]
pub struct Tracker {
    /// Known cells by (row, col) relative to the base; north is row - 1.
    cells: HashMap<(i64, i64), Cell>,
    row: i64,
    col: i64,
    heading: Heading,
    t: u32,
    max_steps: u32,
    covered: u32,
    collisions: u32,
    free_cells: Option<u32>,
    status: Status,
    /// Whether the last command bumped.
    bumped: bool,
    /// Rows and columns of the known cells: (min row, max row, min col, max col).
    bounds: (i64, i64, i64, i64),
}

impl Tracker {
    /// A robot on its base facing `heading`, for `max_steps` steps. With
    /// `free_cells`, the episode completes when that many cells are visited.
    pub fn new(heading: Heading, max_steps: u32, free_cells: Option<u32>) -> Tracker {
        let mut cells = HashMap::new();
        cells.insert(
            (0, 0),
            Cell {
                belief: Belief::Base,
                visited: true,
            },
        );
        let mut t = Tracker {
            cells,
            row: 0,
            col: 0,
            heading,
            t: 0,
            max_steps,
            covered: 1,
            collisions: 0,
            free_cells,
            status: Status::Running,
            bumped: false,
            bounds: (0, 0, 0, 0),
        };
        t.update_status();
        t
    }

    /// Applies what the robot reports after `action`.
    ///
    /// The world may change under a real robot (a door closes, a chair
    /// moves), so a report against the map wins: a bump into a visited cell
    /// makes it an obstacle, a move onto a bumped cell makes it free. The
    /// coverage still counts each cell once.
    pub fn apply(&mut self, action: Action, outcome: Outcome) -> Result<StepResult, TrackError> {
        if self.status != Status::Running {
            return Err(TrackError::Finished(self.status));
        }
        let ok = matches!(
            (action, outcome),
            (Action::Forward, Outcome::Moved | Outcome::Bumped)
                | (Action::Left | Action::Right, Outcome::Turned)
        );
        if !ok {
            return Err(TrackError::Mismatch { action, outcome });
        }
        self.t += 1;
        let mut result = StepResult {
            reward: 0.0,
            collided: false,
            new_cell: false,
            done: false,
        };
        let (dr, dc) = self.heading.delta();
        let ahead = (self.row + dr as i64, self.col + dc as i64);
        self.bumped = outcome == Outcome::Bumped;
        if action == Action::Forward {
            let b = &mut self.bounds;
            *b = (
                b.0.min(ahead.0),
                b.1.max(ahead.0),
                b.2.min(ahead.1),
                b.3.max(ahead.1),
            );
        }
        match (action, outcome) {
            (Action::Left, _) => self.heading = self.heading.left(),
            (Action::Right, _) => self.heading = self.heading.right(),
            (_, Outcome::Bumped) => {
                result.collided = true;
                result.reward = -1.0;
                self.collisions += 1;
                let cell = self.cells.entry(ahead).or_insert(Cell {
                    belief: Belief::Obstacle,
                    visited: false,
                });
                cell.belief = Belief::Obstacle;
            }
            _ => {
                (self.row, self.col) = ahead;
                let cell = self.cells.entry(ahead).or_insert(Cell {
                    belief: Belief::Free,
                    visited: false,
                });
                // A bump there earlier was a moving obstacle, not a wall; the
                // base stays the base.
                if cell.belief == Belief::Obstacle {
                    cell.belief = if ahead == (0, 0) {
                        Belief::Base
                    } else {
                        Belief::Free
                    };
                }
                if !cell.visited {
                    cell.visited = true;
                    self.covered += 1;
                    result.new_cell = true;
                    result.reward = 1.0;
                }
            }
        }
        self.update_status();
        result.done = self.status != Status::Running;
        Ok(result)
    }

    fn update_status(&mut self) {
        self.status = if self.free_cells.is_some_and(|f| self.covered >= f) {
            Status::Complete
        } else if self.t >= self.max_steps {
            Status::TimedOut
        } else {
            Status::Running
        };
    }

    fn belief_at(&self, row: i64, col: i64) -> Belief {
        self.cells
            .get(&(row, col))
            .map_or(Belief::Unknown, |c| c.belief)
    }

    /// The 9x9 window, as [`Env::window`](crate::Env::window) builds it.
    pub fn window(&self, view: View, out: &mut [i8; WINDOW_CELLS]) {
        let h = match view {
            View::Egocentric => self.heading,
            View::Allocentric => Heading::N,
        };
        let (ar, ac) = h.delta();
        let (rr, rc) = h.right().delta();
        let half = (WINDOW / 2) as i64;
        for (i, dst) in out.iter_mut().enumerate() {
            let du = (i / WINDOW) as i64 - half;
            let dv = (i % WINDOW) as i64 - half;
            let r = self.row - du * ar as i64 + dv * rr as i64;
            let c = self.col - du * ac as i64 + dv * rc as i64;
            *dst = self.belief_at(r, c) as i8;
        }
    }

    pub fn t(&self) -> u32 {
        self.t
    }

    pub fn max_steps(&self) -> u32 {
        self.max_steps
    }

    pub fn heading(&self) -> Heading {
        self.heading
    }

    /// Visited cells, base included.
    pub fn covered(&self) -> u32 {
        self.covered
    }

    pub fn collisions(&self) -> u32 {
        self.collisions
    }

    pub fn free_cells(&self) -> Option<u32> {
        self.free_cells
    }

    pub fn status(&self) -> Status {
        self.status
    }

    /// Visited over free cells, in `[0, 1]`, when the free cells are known.
    pub fn coverage(&self) -> Option<f64> {
        self.free_cells
            .filter(|&f| f > 0)
            .map(|f| f64::from(self.covered) / f64::from(f))
    }

    /// Cells the map holds: what a session costs in memory.
    pub fn known_cells(&self) -> usize {
        self.cells.len()
    }

    /// Whether the last command bumped.
    pub fn bumped(&self) -> bool {
        self.bumped
    }

    /// `t / max_steps`, as [`Env::time_input`](crate::Env::time_input).
    pub fn time_input(&self) -> f32 {
        if self.max_steps == 0 {
            1.0
        } else {
            self.t as f32 / self.max_steps as f32
        }
    }

    /// The dense frame a planner sees the map in: every known cell and a
    /// ring of unknown ones around them (so that the planner can probe
    /// past each known edge, as it can in the simulator, whose border is
    /// always wall). Its corner, relative to the base, and its size; a
    /// frame grows (and its corner moves) as the robot learns cells.
    pub fn frame(&self) -> ((i64, i64), (usize, usize)) {
        let (r0, r1, c0, c1) = self.bounds;
        (
            (r0 - 1, c0 - 1),
            ((r1 - r0 + 3) as usize, (c1 - c0 + 3) as usize),
        )
    }

    /// The robot's cell in [`Tracker::frame`].
    pub fn frame_pos(&self) -> crate::geometry::Pos {
        let ((r0, c0), _) = self.frame();
        crate::geometry::Pos::new((self.row - r0) as usize, (self.col - c0) as usize)
    }

    /// What the robot believes about `p`, a cell of [`Tracker::frame`].
    pub fn frame_belief(&self, p: crate::geometry::Pos) -> Belief {
        let ((r0, c0), _) = self.frame();
        self.belief_at(r0 + p.row as i64, c0 + p.col as i64)
    }

    /// Beliefs (as `i8`) along row `row` of [`Tracker::frame`] from column
    /// `col`, one per cell of `out`.
    pub fn frame_belief_span(&self, row: i64, col: i64, out: &mut [i8]) {
        let ((r0, c0), _) = self.frame();
        for (j, o) in out.iter_mut().enumerate() {
            *o = self.belief_at(r0 + row, c0 + col + j as i64) as i8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::generator;
    use crate::rng::SweepRng;

    /// Driven by nothing but the simulator's reports, the tracker must see
    /// exactly what the simulator shows, in both views, at every step.
    #[test]
    fn reports_alone_rebuild_the_simulators_observations() {
        let mut rng = SweepRng::new(11);
        for seed in 0..40 {
            let room = generator::generate(5, seed).room;
            let max_steps = 400;
            let mut env = Env::new(&room, max_steps);
            let free = room.free_cells() as u32;
            let mut tr = Tracker::new(room.heading(), max_steps, Some(free));
            let (mut a, mut b) = ([0i8; WINDOW_CELLS], [0i8; WINDOW_CELLS]);
            loop {
                for view in [View::Egocentric, View::Allocentric] {
                    env.window(view, &mut a);
                    tr.window(view, &mut b);
                    assert_eq!(a, b, "room {seed}, t={}, {view:?}", env.t());
                }
                assert_eq!(
                    (env.time_input(), env.last_collided()),
                    (tr.time_input(), tr.bumped())
                );
                assert_eq!(env.status(), tr.status());
                if env.is_done() {
                    break;
                }
                // Mostly forward, so that the robot gets around and bumps.
                let action = match rng.index(6) {
                    0 => Action::Left,
                    1 => Action::Right,
                    _ => Action::Forward,
                };
                let r = env.step(action).unwrap();
                let s = tr.apply(action, Outcome::of(action, &r)).unwrap();
                assert_eq!(r, s);
            }
            assert_eq!(
                (env.covered(), env.collisions(), env.t()),
                (tr.covered(), tr.collisions(), tr.t())
            );
            assert_eq!(tr.coverage(), Some(env.coverage()));
        }
    }

    #[test]
    fn refuses_reports_that_do_not_fit_the_command() {
        let mut tr = Tracker::new(Heading::E, 3, None);
        assert_eq!(
            tr.apply(Action::Left, Outcome::Moved),
            Err(TrackError::Mismatch {
                action: Action::Left,
                outcome: Outcome::Moved
            })
        );
        assert!(tr.apply(Action::Forward, Outcome::Turned).is_err());
        assert_eq!(tr.t(), 0, "a refused report takes no step");
        tr.apply(Action::Forward, Outcome::Moved).unwrap();
        tr.apply(Action::Forward, Outcome::Bumped).unwrap();
        let last = tr.apply(Action::Right, Outcome::Turned).unwrap();
        assert!(last.done);
        assert_eq!(tr.status(), Status::TimedOut);
        assert_eq!(tr.coverage(), None);
        assert_eq!(
            tr.apply(Action::Left, Outcome::Turned),
            Err(TrackError::Finished(Status::TimedOut))
        );
        assert_eq!((tr.covered(), tr.collisions()), (2, 1));
    }

    #[test]
    fn a_changed_world_follows_the_latest_report() {
        let mut tr = Tracker::new(Heading::N, 100, None);
        tr.apply(Action::Forward, Outcome::Bumped).unwrap();
        let mut w = [0i8; WINDOW_CELLS];
        tr.window(View::Allocentric, &mut w);
        assert_eq!(w[3 * WINDOW + 4], Belief::Obstacle as i8);
        // The chair has gone: the robot drives where it bumped.
        let r = tr.apply(Action::Forward, Outcome::Moved).unwrap();
        assert!(r.new_cell);
        tr.window(View::Allocentric, &mut w);
        assert_eq!(w[4 * WINDOW + 4], Belief::Free as i8);
        assert_eq!(w[5 * WINDOW + 4], Belief::Base as i8);
        // Back on the base, it is not a new cell.
        tr.apply(Action::Left, Outcome::Turned).unwrap();
        tr.apply(Action::Left, Outcome::Turned).unwrap();
        assert!(!tr.apply(Action::Forward, Outcome::Moved).unwrap().new_cell);
        assert_eq!((tr.covered(), tr.known_cells()), (2, 2));
        // Something stood on the base while the robot was away: it bumps,
        // then drives onto it once it has gone. It is still the base.
        tr.apply(Action::Forward, Outcome::Moved).unwrap();
        tr.apply(Action::Left, Outcome::Turned).unwrap();
        tr.apply(Action::Left, Outcome::Turned).unwrap();
        tr.apply(Action::Forward, Outcome::Bumped).unwrap();
        tr.apply(Action::Forward, Outcome::Moved).unwrap();
        tr.window(View::Allocentric, &mut w);
        assert_eq!(
            w[4 * WINDOW + 4],
            Belief::Base as i8,
            "standing on the base"
        );
    }
}
