//! The coverage world of sweep: rooms, the simulator, the room generator and the
//! classical agents, shared by every other crate.
//!
//! Nothing here knows about networks, processes or the learner: a classical agent,
//! an actor and an evaluation all run this very code.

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
