//! `roomba-wall`: closer to the real robot's published behaviour than the paper's
//! baseline: a spiral, then wall following alternating with straight runs.
//!
//! iRobot's published behaviour (Jones, "Robots at the tipping point", IEEE RAM
//! 2006, and the Roomba patents) combines three modes: a spot spiral, edge
//! following along walls and furniture, and straight runs that bounce off
//! obstacles at a random angle. With only a bumper (no side wall sensor) the
//! rules here are:
//!
//! 1. **Spiral** outward (legs 1, 1, 2, 2, ...) until the first bump.
//! 2. **Follow** the obstacle with it on the right, for a budget of steps drawn
//!    uniformly in `FOLLOW_STEPS`: on entering, and on any bump ahead, turn
//!    left; after every `FEEL_EVERY` forward moves, turn right and drive forward
//!    to feel for the obstacle: a bump means it is still there (turn left and go
//!    on); a move means it ended, and the robot has turned round its end.
//! 3. **Cross** the room: runs of a length drawn uniformly in `RUN_CELLS`,
//!    each ended by a bump or by its length, then a turn to a uniformly chosen
//!    other heading; for a number of runs drawn uniformly in `CROSS_RUNS`,
//!    then follow again from the next bump. Ending runs at random lengths
//!    stands in for the real robot's random bounce angles: on a grid with
//!    90-degree turns, runs ended only by bumps keep to the same few lines.

use super::roomba::random_turn;
use super::spiral::Spiral;
use super::{Agent, Percept};
use crate::geometry::Action;
use crate::rng::SweepRng;
use std::ops::RangeInclusive;

const FOLLOW_STEPS: RangeInclusive<u64> = 10..=40;
const CROSS_RUNS: RangeInclusive<u64> = 8..=24;
const RUN_CELLS: RangeInclusive<u64> = 2..=8;
const FEEL_EVERY: u32 = 3;

#[derive(Debug, Clone)]
enum Mode {
    Spiral(Spiral),
    /// Steps left in this follow, forward moves since the last feel, and
    /// whether the last forward was a feel.
    Follow {
        steps_left: u64,
        since_feel: u32,
        feeling: bool,
    },
    Cross {
        runs_left: u64,
        cells_left: u64,
    },
}

#[derive(Debug, Clone)]
pub struct RoombaWall {
    rng: SweepRng,
    mode: Mode,
    pending: Vec<Action>,
}

impl Default for RoombaWall {
    fn default() -> Self {
        RoombaWall {
            rng: SweepRng::new(0),
            mode: Mode::Spiral(Spiral::new()),
            pending: Vec::with_capacity(3),
        }
    }
}

impl RoombaWall {
    fn start_follow(&mut self) -> Action {
        let steps_left = self
            .rng
            .range_inclusive(*FOLLOW_STEPS.start(), *FOLLOW_STEPS.end());
        self.mode = Mode::Follow {
            steps_left,
            since_feel: 0,
            feeling: false,
        };
        Action::Left
    }

    fn start_cross(&mut self) -> Action {
        let runs_left = self
            .rng
            .range_inclusive(*CROSS_RUNS.start(), *CROSS_RUNS.end());
        let cells_left = self.run_length();
        self.mode = Mode::Cross {
            runs_left,
            cells_left,
        };
        self.turn_randomly()
    }

    fn run_length(&mut self) -> u64 {
        self.rng
            .range_inclusive(*RUN_CELLS.start(), *RUN_CELLS.end())
    }

    fn turn_randomly(&mut self) -> Action {
        random_turn(&mut self.rng, &mut self.pending);
        self.pending.reverse();
        self.pending.pop().unwrap_or(Action::Forward)
    }
}

impl Agent for RoombaWall {
    fn begin(&mut self, _: &Percept<'_>, seed: u64) {
        self.rng = SweepRng::new(seed);
        self.mode = Mode::Spiral(Spiral::new());
        self.pending.clear();
    }

    fn act(&mut self, p: &Percept<'_>) -> Action {
        if let Some(a) = self.pending.pop() {
            return a;
        }
        let bumped = p.bumped();
        match &mut self.mode {
            Mode::Spiral(spiral) => {
                if bumped {
                    self.start_follow()
                } else {
                    spiral.next()
                }
            }
            Mode::Follow {
                steps_left,
                since_feel,
                feeling,
            } => {
                if *steps_left == 0 {
                    return self.start_cross();
                }
                *steps_left -= 1;
                if bumped {
                    // Ahead is blocked, or the feel found the obstacle: keep it
                    // on the right by turning left.
                    *feeling = false;
                    *since_feel = 0;
                    return Action::Left;
                }
                if *feeling {
                    // The feel moved: the obstacle ended and we went round it.
                    *feeling = false;
                    *since_feel = 0;
                }
                if *since_feel >= FEEL_EVERY {
                    *feeling = true;
                    *since_feel = 0;
                    self.pending.push(Action::Forward);
                    return Action::Right;
                }
                *since_feel += 1;
                Action::Forward
            }
            Mode::Cross {
                runs_left,
                cells_left,
            } => {
                if !bumped && *cells_left > 0 {
                    *cells_left -= 1;
                    return Action::Forward;
                }
                if *runs_left == 0 {
                    if bumped {
                        return self.start_follow();
                    }
                    // Drive on to the next obstacle, then follow it.
                    return Action::Forward;
                }
                *runs_left -= 1;
                let len = self
                    .rng
                    .range_inclusive(*RUN_CELLS.start(), *RUN_CELLS.end());
                *cells_left = len;
                self.turn_randomly()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_rooms::open;
    use crate::env::Env;

    #[test]
    fn follows_walls_and_covers_an_empty_room_better_than_random() {
        let room = open(concat!(
            "############\n",
            "#..........#\n",
            "#..........#\n",
            "#..........#\n",
            "#..........#\n",
            "#..........#\n",
            "#....v.....#\n",
            "############\n",
        ));
        let run = |agent: &mut dyn Agent, seed: u64| {
            let mut env = Env::new(&room, 600);
            agent.begin(&Percept::new(&env), seed);
            while !env.is_done() {
                let a = agent.act(&Percept::new(&env));
                env.step(a).unwrap();
            }
            env
        };
        let env = run(&mut RoombaWall::default(), 1);
        // Edge cells: the ones next to the outer wall.
        let edge_visited = (1..11)
            .filter(|&c| env.belief(crate::Pos::new(1, c)).is_free())
            .count();
        assert!(edge_visited >= 8, "top edge visited {edge_visited}/10");
        assert!(env.coverage() > 0.9, "coverage {}", env.coverage());
        // Better than random and the paper's roomba, on average over seeds.
        let mean = |make: fn() -> Box<dyn Agent>| {
            (1..=20)
                .map(|seed| run(make().as_mut(), seed).coverage())
                .sum::<f64>()
                / 20.0
        };
        let wall = mean(|| Box::new(RoombaWall::default()));
        let random = mean(|| Box::new(super::super::RandomAgent::default()));
        let roomba = mean(|| Box::new(super::super::Roomba::default()));
        assert!(
            wall > random + 0.05 && wall > roomba + 0.05,
            "{wall} {random} {roomba}"
        );
    }
}
