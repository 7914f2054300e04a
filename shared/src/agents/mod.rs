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
use std::fmt;
use std::str::FromStr;

/// What the robot knows: everything an agent may use to decide.
#[derive(Debug, Clone, Copy)]
pub struct Percept<'a> {
    env: &'a Env,
}

impl<'a> Percept<'a> {
    pub fn new(env: &'a Env) -> Percept<'a> {
        Percept { env }
    }

    pub fn pos(&self) -> Pos {
        self.env.pos()
    }

    pub fn heading(&self) -> Heading {
        self.env.heading()
    }

    pub fn t(&self) -> u32 {
        self.env.t()
    }

    pub fn max_steps(&self) -> u32 {
        self.env.max_steps()
    }

    /// Whether the last action bumped into something.
    pub fn bumped(&self) -> bool {
        self.env.last_collided()
    }

    /// The belief map at `p` (unknown outside it).
    pub fn belief(&self, p: Pos) -> Belief {
        self.env.belief(p)
    }

    /// Size of the belief map. The planner must not read the room's border
    /// from it: every cell is unknown until visited or bumped.
    pub fn map_size(&self) -> (usize, usize) {
        (self.env.rows(), self.env.cols())
    }

    pub fn window(&self, view: View, out: &mut [i8; WINDOW_CELLS]) {
        self.env.window(view, out)
    }

    /// `t / max_steps`, the observations' time input.
    pub fn time_input(&self) -> f32 {
        self.env.time_input()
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
