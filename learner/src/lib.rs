//! The learner and the `sweep` command line.
//!
//! Training (the DQN, the replay buffer, the ε schedule, actor supervision),
//! the gRPC services (Learner for actors, Policy for robots and tools) and the
//! user-facing commands: train, learner, actor, eval, room, render, plot,
//! serve, status, campaign, bench-suite, load-test.

pub mod agent_spec;
pub mod atomic;
pub mod campaign;
pub mod capped_line;
pub mod cli;
pub mod config;
pub mod dqn;
pub mod eval;
pub mod histogram;
pub mod load;
pub mod perf;
pub mod plot;
pub mod progress;
pub mod render;
pub mod replay;
pub mod report;
pub mod room_cmd;
pub mod serve;
pub mod signals;
pub mod status;
pub mod stdout;
pub mod supervise;
pub mod ticks;
pub mod train;
