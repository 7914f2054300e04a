//! Running one agent for one episode, with an optional trace for pictures.

use crate::agents::{Agent, Percept};
use crate::env::{Env, Status};
use crate::geometry::{Heading, Pos};
use crate::room::Room;
use serde::{Deserialize, Serialize};

/// The paper's metrics of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub free: u32,
    pub covered: u32,
    pub collisions: u32,
    /// Steps taken; for a complete episode, the steps to completion.
    pub steps: u32,
    pub complete: bool,
}

impl EpisodeStats {
    pub fn of(env: &Env) -> EpisodeStats {
        EpisodeStats {
            free: env.free_cells(),
            covered: env.covered(),
            collisions: env.collisions(),
            steps: env.t(),
            complete: env.status() == Status::Complete,
        }
    }

    /// Visited free cells over all free cells, in `[0, 1]`.
    pub fn coverage(&self) -> f64 {
        f64::from(self.covered) / f64::from(self.free)
    }
}

/// Where the robot was after each step, for drawing.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Trace {
    /// Pose at t = 0, then after each step.
    pub poses: Vec<(Pos, Heading)>,
    /// Cells bumped into, with the step that bumped (1-based).
    pub bumps: Vec<(Pos, u32)>,
    /// Covered cells after each step, starting with 1 at t = 0.
    pub covered: Vec<u32>,
}

/// Runs `agent` on `room` from the base until the episode ends.
pub fn run_episode(
    env: &mut Env,
    room: &Room,
    max_steps: u32,
    agent: &mut dyn Agent,
    seed: u64,
    trace: Option<&mut Trace>,
) -> EpisodeStats {
    run_episode_until(env, room, max_steps, agent, seed, trace, &|| false).expect("never stopped")
}

/// [`run_episode`], given up (`None`) at the first step after `stop` says
/// so: in a large enough room one episode of a planner takes minutes, and a
/// Ctrl-C must not wait for it.
pub fn run_episode_until(
    env: &mut Env,
    room: &Room,
    max_steps: u32,
    agent: &mut dyn Agent,
    seed: u64,
    mut trace: Option<&mut Trace>,
    stop: &dyn Fn() -> bool,
) -> Option<EpisodeStats> {
    env.reset(room, max_steps);
    agent.begin(&Percept::new(env), seed);
    if let Some(tr) = trace.as_deref_mut() {
        *tr = Trace::default();
        tr.poses.push((env.pos(), env.heading()));
        tr.covered.push(env.covered());
    }
    while !env.is_done() {
        if stop() {
            return None;
        }
        let action = agent.act(&Percept::new(env));
        let ahead = env.pos().step(env.heading());
        let result = env
            .step(action)
            .expect("the loop steps only while the episode runs");
        if let Some(tr) = trace.as_deref_mut() {
            tr.poses.push((env.pos(), env.heading()));
            tr.covered.push(env.covered());
            if let (true, Some(cell)) = (result.collided, ahead) {
                tr.bumps.push((cell, env.t()));
            }
        }
    }
    Some(EpisodeStats::of(env))
}
