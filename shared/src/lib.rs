//! The coverage world of sweep, shared by every other crate: rooms, the
//! simulator, the room generator, the classical agents, the observation
//! layouts, packed transitions, the Q-networks' inference kernels and weights
//! format (the `dqn:PATH` agent), and the tracker that rebuilds a real robot's
//! map for Drive.
//!
//! No threads, processes, network I/O or burn: a classical agent, an actor and
//! an evaluation all run this very code.

pub mod agents;
pub mod bounded_read;
pub mod coarse;
pub mod env;
pub mod episode;
pub mod epsilon;
pub mod error_text;
pub mod furniture;
pub mod generator;
pub mod geometry;
pub mod model;
pub mod observation;
pub mod ood;
pub mod rng;
pub mod room;
pub mod room_file;
pub mod room_set;
pub mod stats;
pub mod tracker;
pub mod transition;

#[cfg(test)]
mod conformance;

pub use env::{Belief, Env, EnvError, Status, StepResult, View};
pub use geometry::{Action, Heading, Pos};
pub use rng::SweepRng;
pub use room::{Room, RoomError};
