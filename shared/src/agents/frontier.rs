//! `frontier`: a complete online coverage planner on the belief map.
//!
//! It knows only what the robot has bumped or visited. At each decision it runs
//! a breadth-first search over poses (cell, heading) through known-free cells,
//! where `forward`, `left` and `right` each cost one step, so distances count
//! turns exactly. Every pose facing an unknown cell is a *probe*: driving
//! forward there either covers a new cell or bumps. The planner takes the probe
//! with the least expected cost per new cell, `(steps to it + 1) / P(free)^α`,
//! drives the shortest path to it, and replans only when a step taught it
//! something (the probe itself); moves through known cells follow the plan.
//!
//! `P(free)` comes from [`probe_model`](super::probe_model), a small network
//! over what the robot knows around the probe, fitted on generated rooms. It is
//! what lifts nearest-frontier search towards a planner that knew the room: a
//! cell beside a line of bumps is wall, a cell flanked by visited ones is a gap,
//! a cell past 20 visited rows is outside (dropped in a room already known to
//! be larger than any generated one). Measured on 300 generated rooms (mean
//! steps over mean free cells): with a perfect `P(free)` this planner needs
//! 1.34; with all probes equal (naive nearest frontier) 2.40.
//!
//! Completeness: the score only orders probes, it never drops one, and every
//! unknown cell next to a known-free cell is a reachable probe. The planner stops
//! probing only when no such cell is left, which in a connected room means every
//! free cell has been visited.

use super::probe_model::{self, BeliefMap, Model};
use super::probe_weights::PARAMS;
use std::sync::LazyLock;

static FITTED: LazyLock<Model> = LazyLock::new(|| Model::new(PARAMS));
use super::{Agent, Percept};
use crate::env::Belief;
use crate::geometry::{Action, Heading, Pos};

/// 32 bits: a room file can be large enough for 16-bit step counts to wrap.
const UNSEEN: u32 = u32::MAX;
/// How much `P(free)` weighs against distance: a probe's score is
/// `(steps + 1) / P(free)^ALPHA`. At 1 this would be the expected steps per
/// new cell; below 1 it favours near probes, because a near cell left for
/// later costs a long trip back if it turns out free (measured best: 0.55).
const ALPHA: f32 = 0.55;

#[derive(Debug, Clone, Default)]
pub struct Frontier {
    rows: usize,
    cols: usize,
    /// Copy of the belief map taken at each replan, row-major.
    map: Vec<Belief>,
    dist: Vec<u32>,
    /// The state each state was first reached from, and by which action.
    parent: Vec<(u32, Action)>,
    queue: Vec<u32>,
    /// Actions still to take, last first.
    plan: Vec<Action>,
    features: Vec<u16>,
    /// A model other than the fitted one (for fitting new ones).
    model: Option<Box<Model>>,
    /// The cell behind the base at the start. Generated rooms put the base
    /// against a wall, facing away from it, so the model may count it as a
    /// wall; it stays a probe like any other unknown cell, so a room whose
    /// base breaks that rule is still covered. In the episode's fixed frame
    /// ([`Percept::origin`]): a real robot's map moves under it.
    behind_base: Option<(i64, i64)>,
    /// [`Percept::origin`] at the last replan.
    origin: (i64, i64),
    /// Bounding box of the known-free cells at the last replan.
    free_bounds: (usize, usize, usize, usize),
    /// When set, every scored probe is reported here (for fitting).
    record: Option<Vec<Recorded>>,
}

/// A probe the planner scored: where, which way, and the model's inputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recorded {
    pub cell: Pos,
    pub heading: Heading,
    pub features: Vec<u16>,
}

impl BeliefMap for Frontier {
    fn size(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// The belief map as the probe model sees it: with the wall behind the
    /// base taken as bumped (see `behind_base`).
    fn at(&self, p: Pos) -> Belief {
        let fixed = (p.row as i64 + self.origin.0, p.col as i64 + self.origin.1);
        if Some(fixed) == self.behind_base && self.known(p) == Belief::Unknown {
            return Belief::Obstacle;
        }
        self.known(p)
    }

    fn free_bounds(&self) -> (usize, usize, usize, usize) {
        self.free_bounds
    }
}

impl Frontier {
    /// What the robot knows about `p` (unknown outside the map).
    fn known(&self, p: Pos) -> Belief {
        if p.row < self.rows && p.col < self.cols {
            self.map[p.row * self.cols + p.col]
        } else {
            Belief::Unknown
        }
    }

    /// A planner using `model` for its probes instead of the fitted one.
    pub fn with_model(model: Model) -> Frontier {
        Frontier {
            model: Some(Box::new(model)),
            ..Frontier::default()
        }
    }

    /// Starts recording every probe scored from now on.
    pub fn record_probes(&mut self) {
        self.record = Some(Vec::new());
    }

    /// The action the plan takes next and the steps left to its probe
    /// (`None`: no probe left), replanning exactly when [`Agent::act`] would.
    /// With [`Frontier::follow`] this is the planner as a search hint for
    /// another policy.
    pub fn peek(&mut self, p: &Percept<'_>) -> Option<(Action, usize)> {
        // A plan moves through visited cells and ends in its probe, the only
        // step that can teach anything; so replan when it is used up. A bump
        // mid-plan cannot happen, but replanning on one keeps this safe.
        if self.plan.is_empty() || p.bumped() {
            self.replan(p);
        }
        self.plan.last().map(|&a| (a, self.plan.len()))
    }

    /// Moves the plan on by `a`; a step off the plan drops it.
    pub fn follow(&mut self, a: Action) {
        if self.plan.last() == Some(&a) {
            self.plan.pop();
        } else {
            self.plan.clear();
        }
    }

    /// The probes recorded since the last call.
    pub fn take_recorded(&mut self) -> Vec<Recorded> {
        self.record.as_mut().map(std::mem::take).unwrap_or_default()
    }

    fn state(&self, p: Pos, h: Heading) -> u32 {
        ((p.row * self.cols + p.col) * 4 + h.index()) as u32
    }

    fn pose(&self, s: u32) -> (Pos, Heading) {
        let s = s as usize;
        let cell = s / 4;
        (
            Pos::new(cell / self.cols, cell % self.cols),
            Heading::from_index(s % 4),
        )
    }

    fn ahead(&self, p: Pos, h: Heading) -> Option<Pos> {
        p.step(h).filter(|q| q.row < self.rows && q.col < self.cols)
    }

    /// Expected steps per new cell of probing `q` towards `h` from `dist` steps away.
    fn score(&mut self, q: Pos, h: Heading, dist: u32) -> f32 {
        let mut features = std::mem::take(&mut self.features);
        probe_model::active_features(self, q, h, false, &mut features);
        let model = self.model.as_deref().unwrap_or_else(|| &FITTED);
        let p_free = 1.0 - model.p_obstacle(&features);
        if let Some(rec) = self.record.as_mut() {
            rec.push(Recorded {
                cell: q,
                heading: h,
                features: features.clone(),
            });
        }
        self.features = features;
        (dist as f32 + 1.0) / libm::powf(p_free.max(1e-4), ALPHA)
    }

    fn replan(&mut self, p: &Percept<'_>) {
        let (rows, cols) = p.map_size();
        self.rows = rows;
        self.cols = cols;
        self.origin = p.origin();
        self.map.clear();
        self.map
            .extend((0..rows * cols).map(|i| p.belief(Pos::new(i / cols, i % cols))));
        self.free_bounds = probe_model::scan_free_bounds(self);
        let states = rows * cols * 4;
        self.dist.clear();
        self.dist.resize(states, UNSEEN);
        self.parent.clear();
        self.parent.resize(states, (0, Action::Forward));
        self.queue.clear();

        let start = self.state(p.pos(), p.heading());
        self.dist[start as usize] = 0;
        self.queue.push(start);
        let mut best: Option<(f32, u32)> = None;
        let mut head = 0;
        while head < self.queue.len() {
            let s = self.queue[head];
            head += 1;
            let d = self.dist[s as usize];
            // A score is at least `dist + 1` (P(free) <= 1): once BFS depth
            // passes the best score, nothing better can appear.
            if best.is_some_and(|(b, _)| d as f32 + 1.0 > b) {
                break;
            }
            let (pos, h) = self.pose(s);
            let ahead = self.ahead(pos, h);
            if let Some(q) = ahead
                && self.known(q) == Belief::Unknown
            {
                let score = self.score(q, h, d);
                // Ties go to the probe found first: BFS expands forward,
                // then left, then right.
                if best.is_none_or(|(b, _)| score < b) {
                    best = Some((score, s));
                }
            }
            let cell = (pos.row * cols + pos.col) as u32 * 4;
            let forward = ahead
                .filter(|&q| self.known(q).is_free())
                .map(|q| ((q.row * cols + q.col) * 4 + h.index()) as u32);
            let moves = [
                (forward, Action::Forward),
                (Some(cell + h.left().index() as u32), Action::Left),
                (Some(cell + h.right().index() as u32), Action::Right),
            ];
            for (next, a) in moves {
                if let Some(next) = next
                    && self.dist[next as usize] == UNSEEN
                {
                    self.dist[next as usize] = d + 1;
                    self.parent[next as usize] = (s, a);
                    self.queue.push(next);
                }
            }
        }

        self.plan.clear();
        let Some((_, target)) = best else {
            return;
        };
        self.plan.push(Action::Forward);
        let mut s = target;
        while s != start {
            let (prev, a) = self.parent[s as usize];
            self.plan.push(a);
            s = prev;
        }
    }
}

impl Agent for Frontier {
    fn begin(&mut self, p: &Percept<'_>, _seed: u64) {
        self.plan.clear();
        let (r0, c0) = p.origin();
        self.behind_base = p
            .pos()
            .step(p.heading().reverse())
            .map(|b| (b.row as i64 + r0, b.col as i64 + c0));
    }

    fn act(&mut self, p: &Percept<'_>) -> Action {
        // No probe left: every free cell is covered and the episode is over.
        let Some((a, _)) = self.peek(p) else {
            return Action::Left;
        };
        self.plan.pop();
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_rooms::open;
    use crate::env::Env;
    use crate::generator::generate;

    fn run(room: &crate::Room) -> Env {
        let mut env = Env::new(room, 100_000);
        let mut agent = Frontier::default();
        agent.begin(&Percept::new(&env), 0);
        while !env.is_done() {
            let a = agent.act(&Percept::new(&env));
            env.step(a).unwrap();
        }
        env
    }

    #[test]
    fn covers_a_maze_like_room_completely() {
        let room = open(concat!(
            "###########\n",
            "#^..#.....#\n",
            "#.#.#.###.#\n",
            "#.#...#...#\n",
            "#.#####.#.#\n",
            "#.......#.#\n",
            "###########\n",
        ));
        let env = run(&room);
        assert_eq!(env.status(), crate::Status::Complete);
    }

    #[test]
    fn completes_generated_rooms_efficiently() {
        let (mut steps, mut bumps, mut free) = (0u64, 0u64, 0u64);
        for i in 0..200 {
            let room = generate(11, i).room;
            let env = run(&room);
            assert_eq!(env.status(), crate::Status::Complete, "room {i}");
            steps += u64::from(env.t());
            bumps += u64::from(env.collisions());
            free += u64::from(env.free_cells());
        }
        // The targets (mean steps and collisions over mean free
        // cells, on 1000 rooms), here on a smaller sample.
        let (steps, bumps) = (steps as f64 / free as f64, bumps as f64 / free as f64);
        assert!(steps <= 1.6, "steps/free {steps}");
        assert!(bumps <= 0.2, "collisions/free {bumps}");
    }

    #[test]
    fn drives_down_a_corridor_longer_than_any_generated_room() {
        // Interior 1 x 298, the base at the west end facing the side wall.
        let wall = "#".repeat(300);
        let room = open(&format!("{wall}\n#^{}#\n{wall}\n", ".".repeat(297)));
        let env = run(&room);
        assert_eq!(env.status(), crate::Status::Complete);
        // Bumping both side walls at every cell would take over 3 steps a cell.
        assert!(env.t() < 600, "{} steps", env.t());
        assert!(env.collisions() < 60, "{} collisions", env.collisions());
    }
}
