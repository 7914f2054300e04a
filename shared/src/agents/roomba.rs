//! `roomba`: the paper's baseline, exactly as written: an outward spiral until
//! the first collision, then a random walk that drives straight until it bumps
//! and turns to a uniformly chosen other heading (right, left or about-face).

use super::spiral::Spiral;
use super::{Agent, Percept};
use crate::geometry::Action;
use crate::rng::SweepRng;

#[derive(Debug, Clone)]
pub struct Roomba {
    rng: SweepRng,
    spiralling: bool,
    spiral: Spiral,
    /// Turns still to make before driving on (an about-face is two).
    pending: Vec<Action>,
}

impl Default for Roomba {
    fn default() -> Self {
        Roomba {
            rng: SweepRng::new(0),
            spiralling: true,
            spiral: Spiral::new(),
            pending: Vec::with_capacity(2),
        }
    }
}

/// Queues the turns to a uniformly chosen heading other than the current one.
pub(super) fn random_turn(rng: &mut SweepRng, pending: &mut Vec<Action>) {
    match rng.index(3) {
        0 => pending.push(Action::Right),
        1 => pending.push(Action::Left),
        _ => pending.extend([Action::Right, Action::Right]),
    }
}

impl Agent for Roomba {
    fn begin(&mut self, _: &Percept<'_>, seed: u64) {
        self.rng = SweepRng::new(seed);
        self.spiralling = true;
        self.spiral = Spiral::new();
        self.pending.clear();
    }

    fn act(&mut self, p: &Percept<'_>) -> Action {
        if p.bumped() {
            self.spiralling = false;
            self.pending.clear();
            random_turn(&mut self.rng, &mut self.pending);
            // Turns are queued in reverse so that `pop` takes them in order.
            self.pending.reverse();
        }
        if self.spiralling {
            return self.spiral.next();
        }
        self.pending.pop().unwrap_or(Action::Forward)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_rooms::open;
    use crate::env::Env;

    #[test]
    fn spirals_then_bounces_with_uniform_turns() {
        let room = open(concat!(
            "###########\n",
            "#.........#\n",
            "#.........#\n",
            "#.........#\n",
            "#....^....#\n",
            "#.........#\n",
            "#.........#\n",
            "###########\n",
        ));
        let mut env = Env::new(&room, 1800);
        let mut agent = Roomba::default();
        agent.begin(&Percept::new(&env), 5);
        let mut actions = Vec::new();
        let mut first_bump = None;
        while !env.is_done() {
            let a = agent.act(&Percept::new(&env));
            actions.push(a);
            if env.step(a).unwrap().collided && first_bump.is_none() {
                first_bump = Some(actions.len());
            }
        }
        let first_bump = first_bump.expect("the spiral meets a wall");
        let spiral: Vec<Action> = {
            let mut s = Spiral::new();
            (0..first_bump).map(|_| s.next()).collect()
        };
        assert_eq!(actions[..first_bump], spiral[..]);
        // After each bump: right, left or right twice, then forward.
        let (mut seen, mut i) = ([0usize; 3], first_bump);
        let bumps = env.collisions() as usize;
        while i < actions.len() {
            let turn = match actions[i..] {
                [Action::Left, Action::Forward, ..] => 1,
                [Action::Right, Action::Forward, ..] => 0,
                [Action::Right, Action::Right, Action::Forward, ..] => 2,
                _ if actions.len() - i <= 2 => break,
                _ => panic!("after a bump at step {i}: {:?}", &actions[i..i + 3]),
            };
            seen[turn] += 1;
            // On to the next bump: forward until one.
            i += if turn == 2 { 2 } else { 1 };
            i += actions[i..]
                .iter()
                .position(|&a| a != Action::Forward)
                .unwrap_or(actions.len() - i);
        }
        assert!(bumps > 100, "{bumps}");
        assert!(seen.iter().all(|&n| n > bumps / 5), "{seen:?} of {bumps}");
    }

    #[test]
    fn random_turns_are_uniform_over_the_three_other_headings() {
        let mut rng = SweepRng::new(11);
        let (mut counts, mut pending) = ([0usize; 3], Vec::new());
        for _ in 0..3000 {
            pending.clear();
            random_turn(&mut rng, &mut pending);
            let k = match pending[..] {
                [Action::Right] => 0,
                [Action::Left] => 1,
                [Action::Right, Action::Right] => 2,
                _ => panic!("{pending:?}"),
            };
            counts[k] += 1;
        }
        assert!(
            counts.iter().all(|&n| (850..1150).contains(&n)),
            "{counts:?}"
        );
    }
}
