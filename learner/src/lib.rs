//! The learner and the `sweep` command line.
//!
//! For now: evaluation of agents on room sets, room generation and pictures of
//! episodes. Training, the replay buffer and the services arrive with their issues.

pub mod agent_spec;
pub mod atomic;
pub mod cli;
pub mod config;
pub mod dqn;
pub mod eval;
pub mod plot;
pub mod progress;
pub mod render;
pub mod replay;
pub mod report;
pub mod room_cmd;
pub mod serve;
pub mod status;
pub mod supervise;
pub mod train;
