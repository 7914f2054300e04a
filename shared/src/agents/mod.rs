//! Agents that drive the robot, behind one trait, and the names that pick them.
//!
//! An agent sees the world only through a [`Percept`]: its pose, the clock, the
//! bumper and the belief map it has built. It never sees the room itself.

mod dqn;
mod frontier;
pub mod probe_model;
mod probe_weights;
mod random;
mod roomba;
mod roomba_wall;
mod spiral;

pub use dqn::{DqnAgent, random_action};
pub use frontier::{Frontier, Recorded};
pub use random::RandomAgent;
pub use roomba::Roomba;
pub use roomba_wall::RoombaWall;

use crate::env::{Belief, Env, View, WINDOW_CELLS};
use crate::geometry::{Action, Heading, Pos};
use crate::tracker::Tracker;
use std::fmt;
use std::str::FromStr;

/// What the robot knows: everything an agent may use to decide.
///
/// It comes from the simulator or from a real robot's [`Tracker`] (a
/// `Drive` session); an agent cannot tell which.
#[derive(Debug, Clone, Copy)]
pub struct Percept<'a> {
    source: Source<'a>,
}

#[derive(Debug, Clone, Copy)]
enum Source<'a> {
    Sim(&'a Env),
    Robot(&'a Tracker),
}

impl<'a> Percept<'a> {
    pub fn new(env: &'a Env) -> Percept<'a> {
        Percept {
            source: Source::Sim(env),
        }
    }

    /// What a real robot knows, rebuilt from its reports.
    pub fn tracked(tracker: &'a Tracker) -> Percept<'a> {
        Percept {
            source: Source::Robot(tracker),
        }
    }

    pub fn pos(&self) -> Pos {
        match self.source {
            Source::Sim(e) => e.pos(),
            Source::Robot(t) => t.frame_pos(),
        }
    }

    pub fn heading(&self) -> Heading {
        match self.source {
            Source::Sim(e) => e.heading(),
            Source::Robot(t) => t.heading(),
        }
    }

    pub fn t(&self) -> u32 {
        match self.source {
            Source::Sim(e) => e.t(),
            Source::Robot(t) => t.t(),
        }
    }

    pub fn max_steps(&self) -> u32 {
        match self.source {
            Source::Sim(e) => e.max_steps(),
            Source::Robot(t) => t.max_steps(),
        }
    }

    /// Whether the last action bumped into something.
    pub fn bumped(&self) -> bool {
        match self.source {
            Source::Sim(e) => e.last_collided(),
            Source::Robot(t) => t.bumped(),
        }
    }

    /// The belief map at `p` (unknown outside it).
    pub fn belief(&self, p: Pos) -> Belief {
        match self.source {
            Source::Sim(e) => e.belief(p),
            Source::Robot(t) => t.frame_belief(p),
        }
    }

    /// Beliefs (as `i8`) along row `row` of the belief map from column
    /// `col`, one per cell of `out` (unknown outside the map): a fast read
    /// of a patch.
    pub fn belief_span(&self, row: i64, col: i64, out: &mut [i8]) {
        match self.source {
            Source::Sim(e) => e.belief_span(row, col, out),
            Source::Robot(t) => t.frame_belief_span(row, col, out),
        }
    }

    /// Size of the belief map. The planner must not read the room's border
    /// from it: every cell is unknown until visited or bumped.
    pub fn map_size(&self) -> (usize, usize) {
        match self.source {
            Source::Sim(e) => (e.rows(), e.cols()),
            Source::Robot(t) => t.frame().1,
        }
    }

    /// Where the belief map's corner is in a frame fixed for the episode: a
    /// real robot's map grows, and its corner with it, so that positions
    /// kept across steps must be kept in this frame (the simulator's never
    /// moves).
    pub fn origin(&self) -> (i64, i64) {
        match self.source {
            Source::Sim(_) => (0, 0),
            Source::Robot(t) => t.frame().0,
        }
    }

    pub fn window(&self, view: View, out: &mut [i8; WINDOW_CELLS]) {
        match self.source {
            Source::Sim(e) => e.window(view, out),
            Source::Robot(t) => t.window(view, out),
        }
    }

    /// `t / max_steps`, the observations' time input.
    pub fn time_input(&self) -> f32 {
        match self.source {
            Source::Sim(e) => e.time_input(),
            Source::Robot(t) => t.time_input(),
        }
    }
}

/// A policy for the robot. Agents are reused across episodes: `begin` resets
/// all per-episode state and seeds any randomness.
pub trait Agent: Send {
    /// Called at t = 0 of each episode.
    fn begin(&mut self, percept: &Percept<'_>, seed: u64);
    /// The next action.
    fn act(&mut self, percept: &Percept<'_>) -> Action;
}

/// The classical agents, by the names the command line uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClassicalAgent {
    Random,
    Roomba,
    RoombaWall,
    Frontier,
}

impl ClassicalAgent {
    pub const ALL: [ClassicalAgent; 4] = [
        ClassicalAgent::Random,
        ClassicalAgent::Roomba,
        ClassicalAgent::RoombaWall,
        ClassicalAgent::Frontier,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ClassicalAgent::Random => "random",
            ClassicalAgent::Roomba => "roomba",
            ClassicalAgent::RoombaWall => "roomba-wall",
            ClassicalAgent::Frontier => "frontier",
        }
    }

    pub fn build(self) -> Box<dyn Agent> {
        match self {
            ClassicalAgent::Random => Box::new(RandomAgent::default()),
            ClassicalAgent::Roomba => Box::new(Roomba::default()),
            ClassicalAgent::RoombaWall => Box::new(RoombaWall::default()),
            ClassicalAgent::Frontier => Box::new(Frontier::default()),
        }
    }
}

impl fmt::Display for ClassicalAgent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ClassicalAgent {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|a| a.name()).collect();
                format!("unknown agent {s:?}: expected one of {}", names.join(", "))
            })
    }
}

#[cfg(test)]
pub(crate) mod test_rooms {
    use crate::room::Room;
    use crate::room_file;

    pub fn open(text: &str) -> Room {
        room_file::parse(text, "test.room").unwrap()
    }
}
