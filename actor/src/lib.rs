//! Rollouts: running agents on rooms, many episodes at once, reproducibly.
//!
//! The actor side of sweep: the evaluation pool that every command uses to
//! roll out agents, the ε-greedy rollouts of the Q-network that feed the
//! learner with transitions, and the actor process that streams them to a
//! learner over gRPC or shared memory.

/// `eprintln!` without its panic: a message to a stderr that has gone (a
/// pipe whose reader a Ctrl-C also stopped, a terminal hung up) is lost,
/// not a crash at the end of a stop that has saved everything.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

pub mod credentials;
pub mod link;
pub mod pool;
pub mod process;
pub mod rollout;
pub mod shm;
pub mod signals;
pub mod sink;
pub mod wire;

pub use pool::{EpisodeJob, Pool, run_pool};
pub use process::{ActorArgs, ActorError, ActorTransport};
pub use rollout::{EpisodeReport, RolloutConfig, VecRollout};
