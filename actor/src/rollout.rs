//! ε-greedy rollouts of the Q-network in K environments at once.
//!
//! Each step builds the K observations, runs one batched inference and acts
//! ε-greedily in every environment; finished episodes start again in a fresh
//! generated room. What comes out: transitions for the learner and a report
//! per finished episode.

use shared::agents::{Percept, random_action};
use shared::env::Env;
use shared::generator::generate;
use shared::model::{ACTIONS, Network};
use shared::observation::{Hint, ObsLayout, Observer, PackedObs, choose, forward_blocked};
use shared::rng::derive_seed;
use shared::room::Room;
use shared::transition::Transition;
use shared::{Action, Status, SweepRng};

/// Per-episode statistics an actor reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeReport {
    pub free: u32,
    pub covered: u32,
    pub collisions: u32,
    pub steps: u32,
    pub complete: bool,
    /// ε the episode started with.
    pub epsilon: f64,
    /// Weights version that chose its first greedy action.
    pub weights_version: u64,
    /// Return (sum of rewards).
    pub reward: f32,
}

impl EpisodeReport {
    pub fn coverage(&self) -> f64 {
        f64::from(self.covered) / f64::from(self.free)
    }
}

/// The rollout settings of one actor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutConfig {
    /// Environments stepped together (K).
    pub envs: usize,
    pub max_steps: u32,
    pub layout: ObsLayout,
    /// Subtracted from every step's reward (0: the paper's reward).
    pub step_penalty: f32,
    /// Added to the reward of a step that takes the search hint's action
    /// (0: none). The coverage reward alone separates following the hint
    /// from a detour by a couple of steps' discount, too little for the
    /// network to see; the bonus makes the hint worth learning, and the
    /// coverage and collision rewards still say when it is worth leaving.
    pub hint_bonus: f32,
    /// Steps summed into one transition's return (1: one-step Q-learning).
    /// Transitions come out `n_steps - 1` steps late (one more with
    /// priorities), all of an episode's by its end, so a step gives one
    /// transition per environment on average.
    pub n_steps: usize,
    /// The learner's discount γ, for n-step returns.
    pub gamma: f32,
    /// Whether each transition carries this actor's |TD error| as its
    /// initial priority (Ape-X): the learner replays by priority and would
    /// otherwise give every new transition the largest priority seen.
    pub priorities: bool,
    /// Seeds this actor's rooms and exploration; distinct actors take
    /// distinct seeds.
    pub seed: u64,
}

/// A step whose transition waits for its n-step return.
#[derive(Debug, Clone, Copy)]
struct Pending {
    s: PackedObs,
    action: u8,
    reward: f32,
    /// Q(s, action) by the network that chose it, for the initial priority.
    q: f32,
}

struct Slot {
    env: Env,
    room: Room,
    /// Episodes this slot has started, naming the room of the next one.
    episodes: u64,
    epsilon: f64,
    weights_version: u64,
    reward: f32,
    observer: Observer,
    /// Steps not yet sent (n-step returns).
    pending: std::collections::VecDeque<Pending>,
    /// The packed observation of the environment as it stands: the next
    /// transition's `s`, kept from the last one's `s'`.
    current: PackedObs,
}

impl Slot {
    /// Starts the slot's next episode in `room`.
    fn start(&mut self, room: Room, max_steps: u32) {
        self.room = room;
        self.env.reset(&self.room, max_steps);
        self.observer.begin(&Percept::new(&self.env));
        self.current = self.observer.observe(&Percept::new(&self.env));
    }
}

/// K environments and the buffers to step them together.
pub struct VecRollout {
    config: RolloutConfig,
    slots: Vec<Slot>,
    rng: SweepRng,
    obs: Vec<f32>,
    q: Vec<f32>,
    /// Q(s, a) of the transitions that end an episode in this step, for
    /// their priorities.
    emitted_q: Vec<f32>,
    /// With priorities, the last step's transitions whose episode goes on:
    /// their s' is the slot's next observation, whose Q-values the next
    /// step's inference computes anyway, so they wait for it (the slot, the
    /// transition, its Q(s, a)).
    held: Vec<(usize, Transition, f32)>,
    /// The s' of the transitions that end an episode, laid out flat, its
    /// Q-values, and where `forward` is masked.
    next_obs: Vec<f32>,
    next_q: Vec<f32>,
    next_blocked: Vec<bool>,
}

impl std::fmt::Debug for VecRollout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VecRollout")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// The transition from the first of `pending` to `next`: the discounted sum
/// of their rewards, the count of steps in the flags.
fn n_step(
    pending: &std::collections::VecDeque<Pending>,
    gamma: f32,
    flags: u8,
    next: &PackedObs,
) -> Transition {
    let first = pending[0];
    let mut ret = 0.0;
    for p in pending.iter().rev() {
        ret = p.reward + gamma * ret;
    }
    let steps = Transition::steps_flags(pending.len());
    Transition::between(&first.s, first.action, flags | steps, ret, next)
}

/// |R + γⁿ max Q(s', ·) − Q(s, a)| with `q_next` the network's values of
/// s' (`forward` left out where `blocked`, no bootstrap where s'
/// is terminal): the TD error the learner would see with this network as
/// its target too. `q_sa` may be by weights a few steps older than
/// `q_next`'s (the learner publishes between steps, and with n > 1 the
/// steps are apart): an initial priority is an estimate either way.
fn td_error(t: &Transition, blocked: bool, gamma: f32, q_sa: f32, q_next: &[f32]) -> f32 {
    let bootstrap = if t.terminal() {
        0.0
    } else {
        let best = q_next[choose(q_next, blocked)];
        gamma.powi(i32::from(t.steps())) * best
    };
    (t.reward + bootstrap - q_sa).abs()
}

/// The room of `slot`'s `episode`-th episode under `seed`.
fn room_for(seed: u64, slot: usize, episode: u64) -> Room {
    generate(derive_seed(seed, &[0x726f_6f6d, slot as u64]), episode).room
}

impl VecRollout {
    pub fn new(config: RolloutConfig) -> VecRollout {
        assert!(config.envs > 0, "at least one environment");
        let slots = (0..config.envs)
            .map(|i| {
                let room = room_for(config.seed, i, 0);
                let env = Env::new(&room, config.max_steps);
                let mut observer = Observer::new(config.layout);
                observer.begin(&Percept::new(&env));
                Slot {
                    current: observer.observe(&Percept::new(&env)),
                    pending: std::collections::VecDeque::with_capacity(config.n_steps),
                    observer,
                    env,
                    room,
                    episodes: 1,
                    epsilon: 1.0,
                    weights_version: 0,
                    reward: 0.0,
                }
            })
            .collect();
        VecRollout {
            config,
            slots,
            rng: SweepRng::new(derive_seed(config.seed, &[0x6578_706c])),
            obs: vec![0.0; config.envs * config.layout.inputs()],
            q: vec![0.0; config.envs * ACTIONS],
            emitted_q: Vec::new(),
            held: Vec::new(),
            next_obs: Vec::new(),
            next_q: Vec::new(),
            next_blocked: Vec::new(),
        }
    }

    pub fn config(&self) -> &RolloutConfig {
        &self.config
    }

    /// Steps a transition may wait before it is pushed: its n-step return's,
    /// and one more held for its priority. A batch's weights version must
    /// cover the actions of that many steps back.
    pub fn lag(&self) -> usize {
        self.config.n_steps.max(1) - 1 + usize::from(self.config.priorities)
    }

    /// Whether every environment is at the start of an episode: the only
    /// moments whose state [`VecRollout::save`] captures completely.
    pub fn at_episode_starts(&self) -> bool {
        self.held.is_empty() && self.slots.iter().all(|s| s.env.t() == 0)
    }

    /// The exploration RNG and each slot's episode count. Restored with
    /// [`VecRollout::restore`], episodes in progress start again.
    pub fn save(&self) -> (Vec<u8>, Vec<u64>) {
        (
            self.rng.state().to_vec(),
            self.slots.iter().map(|s| s.episodes - 1).collect(),
        )
    }

    /// A rollout continuing from [`VecRollout::save`]; `None` if the saved
    /// state does not fit `config`.
    pub fn restore(config: RolloutConfig, rng: &[u8], episodes: &[u64]) -> Option<VecRollout> {
        let rng: &[u8; 56] = rng.try_into().ok()?;
        if episodes.len() != config.envs {
            return None;
        }
        let mut r = VecRollout::new(config);
        r.rng = SweepRng::from_state(rng);
        for (i, (slot, &e)) in r.slots.iter_mut().zip(episodes).enumerate() {
            slot.episodes = e.checked_add(1)?;
            slot.start(room_for(config.seed, i, e), config.max_steps);
        }
        Some(r)
    }

    /// Takes one step in every environment with `net` at `epsilon`, pushing
    /// the transitions it completes to `transitions` (one per environment
    /// on average) and a report per finished episode to `finished`.
    /// `version` is the weights version of `net`.
    ///
    /// With priorities, a transition whose episode goes on is pushed one
    /// step late, with its priority from that step's inference; an
    /// episode's transitions all come before or with its report, and a
    /// rollout dropped mid-episode loses at most one step per environment
    /// of an episode that is cut anyway.
    pub fn step(
        &mut self,
        net: &Network,
        version: u64,
        epsilon: f64,
        transitions: &mut Vec<Transition>,
        finished: &mut Vec<EpisodeReport>,
    ) {
        let layout = self.config.layout;
        for (slot, obs) in self
            .slots
            .iter()
            .zip(self.obs.chunks_exact_mut(layout.inputs()))
        {
            layout.write_flat(&slot.current, obs);
        }
        net.q_batch(&self.obs, &mut self.q);
        if self.config.priorities {
            self.release_held(transitions);
        }
        let first = transitions.len();
        self.emitted_q.clear();
        for (i, slot) in self.slots.iter_mut().enumerate() {
            if slot.env.t() == 0 {
                slot.epsilon = epsilon;
                slot.weights_version = version;
                slot.reward = 0.0;
            }
            let blocked = forward_blocked(&layout, &slot.current);
            let action = if self.rng.unit_f64() < epsilon {
                random_action(&mut self.rng, blocked)
            } else {
                choose(&self.q[i * ACTIONS..(i + 1) * ACTIONS], blocked)
            };
            let a = Action::from_index(action).expect("three actions");
            slot.observer.taken(a);
            let r = slot
                .env
                .step(a)
                .expect("finished episodes are reset before stepping");
            let next = slot.observer.observe(&Percept::new(&slot.env));
            let mut flags = 0;
            match slot.env.status() {
                Status::Complete => flags |= Transition::TERMINAL,
                Status::TimedOut => flags |= Transition::TRUNCATED,
                Status::Running => {}
            }
            let mut reward = r.reward - self.config.step_penalty;
            // Without a hint the byte is 0 (`forward`): no bonus then.
            if layout.features.hint != Hint::None && slot.current.extra[1] == action as i8 {
                reward += self.config.hint_bonus;
            }
            slot.reward += reward;
            slot.pending.push_back(Pending {
                s: slot.current,
                action: action as u8,
                reward,
                q: self.q[i * ACTIONS + action],
            });
            let n = self.config.n_steps.max(1);
            while slot.pending.len() == n || (r.done && !slot.pending.is_empty()) {
                let t = n_step(&slot.pending, self.config.gamma, flags, &next);
                let q_sa = slot.pending[0].q;
                if self.config.priorities && !r.done {
                    self.held.push((i, t, q_sa));
                } else {
                    transitions.push(t);
                    self.emitted_q.push(q_sa);
                }
                slot.pending.pop_front();
            }
            slot.current = next;
            if r.done {
                finished.push(EpisodeReport {
                    free: slot.env.free_cells(),
                    covered: slot.env.covered(),
                    collisions: slot.env.collisions(),
                    steps: slot.env.t(),
                    complete: slot.env.status() == Status::Complete,
                    epsilon: slot.epsilon,
                    weights_version: slot.weights_version,
                    reward: slot.reward,
                });
                let room = room_for(self.config.seed, i, slot.episodes);
                slot.episodes += 1;
                slot.start(room, self.config.max_steps);
            }
        }
        if self.config.priorities {
            self.prioritize(net, &mut transitions[first..]);
        }
    }

    /// Pushes the last step's held transitions with their priorities, from
    /// this step's Q-values of their s' (Ape-X's actors do the same with
    /// their copy of the network).
    fn release_held(&mut self, transitions: &mut Vec<Transition>) {
        let layout = self.config.layout;
        for (i, mut t, q_sa) in self.held.drain(..) {
            let blocked = forward_blocked(&layout, &self.slots[i].current);
            let q_next = &self.q[i * ACTIONS..(i + 1) * ACTIONS];
            let p = td_error(&t, blocked, self.config.gamma, q_sa, q_next);
            // A network gone non-finite leaves the learner's default.
            if p.is_finite() {
                t.set_priority(p);
            }
            transitions.push(t);
        }
    }

    /// Sets the initial priority of `emitted`, transitions that end an
    /// episode: one batched inference over their s'.
    fn prioritize(&mut self, net: &Network, emitted: &mut [Transition]) {
        if emitted.is_empty() {
            return;
        }
        let layout = self.config.layout;
        let n = layout.inputs();
        self.next_obs.resize(emitted.len() * n, 0.0);
        self.next_q.resize(emitted.len() * ACTIONS, 0.0);
        self.next_blocked.clear();
        for (t, obs) in emitted.iter().zip(self.next_obs.chunks_exact_mut(n)) {
            // Unpacked once, for both the network and the mask.
            let next = t.next_obs();
            layout.write_flat(&next, obs);
            self.next_blocked.push(forward_blocked(&layout, &next));
        }
        net.q_batch(&self.next_obs, &mut self.next_q);
        for (((t, &q_sa), q_next), &blocked) in emitted
            .iter_mut()
            .zip(&self.emitted_q)
            .zip(self.next_q.chunks_exact(ACTIONS))
            .zip(&self.next_blocked)
        {
            let p = td_error(t, blocked, self.config.gamma, q_sa, q_next);
            // A network gone non-finite leaves the learner's default.
            if p.is_finite() {
                t.set_priority(p);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::model::PaperMlp;

    fn config(seed: u64) -> RolloutConfig {
        RolloutConfig {
            envs: 4,
            max_steps: 50,
            layout: ObsLayout::paper(shared::View::Egocentric),
            step_penalty: 0.0,
            hint_bonus: 0.0,
            n_steps: 1,
            gamma: 0.99,
            priorities: false,
            seed,
        }
    }

    #[test]
    fn rewards_take_the_step_penalty_and_the_bonus_for_the_hints_action() {
        let net = Network::from(PaperMlp::init_for(
            &"egocentric+hint=nearest".parse().unwrap(),
            3,
        ));
        let mut r = VecRollout::new(RolloutConfig {
            layout: "egocentric+hint=nearest".parse().unwrap(),
            step_penalty: 0.1,
            hint_bonus: 2.0,
            ..config(4)
        });
        let (mut ts, mut done) = (Vec::new(), Vec::new());
        for _ in 0..120 {
            r.step(&net, 0, 0.5, &mut ts, &mut done);
        }
        let (mut paid, mut unpaid) = (0, 0);
        for t in &ts {
            let hinted = t.extra[1] == t.action as i8;
            if hinted {
                paid += 1;
            } else {
                unpaid += 1;
            }
            // What the simulator gave: +1 a new cell, -1 a bump, 0 else.
            let base = t.reward + 0.1 - if hinted { 2.0 } else { 0.0 };
            assert!(
                [-1.0f32, 0.0, 1.0].iter().any(|v| (base - v).abs() < 1e-5),
                "reward {} (hinted: {hinted})",
                t.reward
            );
        }
        assert!(paid > 0 && unpaid > 0, "{paid} paid, {unpaid} not");
    }

    #[test]
    fn actor_priorities_are_the_td_errors_of_its_network() {
        let net = Network::from(PaperMlp::init(3));
        let layout: ObsLayout = "egocentric+mask".parse().unwrap();
        let run = |priorities| {
            let mut r = VecRollout::new(RolloutConfig {
                envs: 3,
                n_steps: 3,
                layout,
                priorities,
                ..config(6)
            });
            let (mut ts, mut done) = (Vec::new(), Vec::new());
            for _ in 0..120 {
                r.step(&net, 0, 0.4, &mut ts, &mut done);
            }
            ts
        };
        let (plain, prioritized) = (run(false), run(true));
        assert!(plain.iter().all(|t| t.actor_priority().is_none()));
        // The same experience, only the priority added, and those of the
        // last step whose episodes go on still held (one per environment).
        assert_eq!(plain.len() - prioritized.len(), 3);
        let mut unmatched = plain.clone();
        let n = layout.inputs();
        let (mut obs, mut next) = (vec![0.0; n], vec![0.0; n]);
        let (mut bootstrapped, mut masked) = (0, 0);
        for b in &prioritized {
            let mut stripped = *b;
            stripped.flags &= !Transition::PRIORITIZED;
            stripped.priority = 0.0;
            let at = unmatched
                .iter()
                .position(|a| *a == stripped)
                .expect("a transition of the plain run");
            unmatched.swap_remove(at);
            b.write_obs(&layout, &mut obs);
            b.write_next_obs(&layout, &mut next);
            let q = net.q_values(&obs)[usize::from(b.action)];
            let q_next = net.q_values(&next);
            let best = if b.terminal() {
                0.0
            } else {
                bootstrapped += 1;
                let blocked = forward_blocked(&layout, &b.next_obs());
                masked += usize::from(blocked);
                let from = usize::from(blocked);
                q_next[from..].iter().copied().fold(f32::MIN, f32::max)
            };
            let want = (b.reward + 0.99f32.powi(i32::from(b.steps())) * best - q).abs();
            let got = b.actor_priority().expect("a priority");
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
        assert!(
            bootstrapped > 300 && masked > 10,
            "{bootstrapped}, {masked}"
        );
        // Both kinds of episode end were priced by their own inference.
        assert!(prioritized.iter().any(|t| t.truncated()));
    }

    #[test]
    fn held_transitions_keep_each_environment_in_order() {
        let net = Network::from(PaperMlp::init(4));
        let run = |priorities| {
            let mut r = VecRollout::new(RolloutConfig {
                priorities,
                ..config(9)
            });
            let (mut ts, mut done) = (Vec::new(), Vec::new());
            for _ in 0..130 {
                r.step(&net, 0, 0.5, &mut ts, &mut done);
                // Ending transitions are never held.
                let ends = ts.iter().filter(|t| t.terminal() || t.truncated()).count();
                assert_eq!(ends, done.len());
            }
            assert!(done.len() >= 8, "{}", done.len());
            ts
        };
        let (plain, prioritized) = (run(false), run(true));
        assert_eq!(
            prioritized.len(),
            plain.len() - 4,
            "one step held per environment"
        );
        // Without priorities environment i's transitions are i, i + 4, …: each
        // environment's come in the same order with them.
        // (Environments can take equal steps at the start: any equal one
        // that keeps its environment in order matches.)
        let (mut last, mut used) = ([None; 4], vec![false; plain.len()]);
        for t in &prioritized {
            let mut t = *t;
            t.flags &= !Transition::PRIORITIZED;
            t.priority = 0.0;
            let at = (0..plain.len())
                .find(|&j| !used[j] && plain[j] == t && last[j % 4] < Some(j))
                .expect("the same experience, each environment in order");
            used[at] = true;
            last[at % 4] = Some(at);
        }
    }

    #[test]
    fn steps_all_envs_and_reports_finished_episodes() {
        let net = Network::from(PaperMlp::init(1));
        let mut r = VecRollout::new(config(3));
        let (mut ts, mut done) = (Vec::new(), Vec::new());
        for _ in 0..120 {
            r.step(&net, 7, 0.3, &mut ts, &mut done);
        }
        assert_eq!(ts.len(), 4 * 120);
        // 50-step episodes: each env finished at least twice.
        assert!(done.len() >= 8, "{}", done.len());
        assert!(
            done.iter()
                .all(|d| d.steps <= 50 && d.weights_version == 7 && d.epsilon == 0.3)
        );
        let truncated = ts.iter().filter(|t| t.truncated()).count();
        assert_eq!(
            truncated + ts.iter().filter(|t| t.terminal()).count(),
            done.len()
        );
        // Consecutive transitions of one env chain: s' of one is s of the next.
        let env0: Vec<&Transition> = ts.iter().step_by(4).take(10).collect();
        for w in env0.windows(2) {
            assert_eq!(w[0].next_window, w[1].window);
        }
    }

    #[test]
    fn restored_rollout_continues_at_episode_boundaries() {
        let net = Network::from(PaperMlp::init(2));
        let cfg = RolloutConfig {
            envs: 1,
            ..config(8)
        };
        let mut a = VecRollout::new(cfg);
        let (mut ts, mut done) = (Vec::new(), Vec::new());
        while done.len() < 2 {
            a.step(&net, 0, 0.5, &mut ts, &mut done);
        }
        assert!(a.at_episode_starts());
        let (rng, eps) = a.save();
        let mut b = VecRollout::restore(cfg, &rng, &eps).unwrap();
        let (mut ta, mut tb) = (Vec::new(), Vec::new());
        for _ in 0..70 {
            a.step(&net, 0, 0.5, &mut ta, &mut done);
            b.step(&net, 0, 0.5, &mut tb, &mut done);
        }
        assert_eq!(ta, tb);
    }

    #[test]
    fn n_step_transitions_sum_the_one_step_rewards() {
        let net = Network::from(PaperMlp::init(1));
        let run = |n_steps| {
            let mut r = VecRollout::new(RolloutConfig {
                envs: 1,
                n_steps,
                ..config(4)
            });
            let (mut ts, mut done) = (Vec::new(), Vec::new());
            for _ in 0..130 {
                r.step(&net, 0, 0.5, &mut ts, &mut done);
            }
            ts
        };
        let (one, three) = (run(1), run(3));
        // The last two steps of the episode in progress are still pending.
        assert_eq!(three.len(), one.len() - 2);
        assert!(one.iter().all(|t| t.steps() == 1));
        for (i, t) in three.iter().enumerate() {
            let end = (i..one.len())
                .find(|&j| one[j].terminal() || one[j].truncated())
                .unwrap_or(one.len());
            let k = t.steps() as usize;
            assert_eq!(k, 3.min(end - i + 1), "transition {i}");
            assert_eq!((t.obs(), t.action), (one[i].obs(), one[i].action));
            assert_eq!(t.next_obs(), one[i + k - 1].next_obs());
            assert_eq!(t.flags & 3, one[i + k - 1].flags & 3);
            let want: f32 = (0..k)
                .map(|j| 0.99f32.powi(j as i32) * one[i + j].reward)
                .sum();
            assert!((t.reward - want).abs() < 1e-5, "{} vs {want}", t.reward);
        }
    }

    #[test]
    fn same_seed_same_rollout() {
        let net = Network::from(PaperMlp::init(2));
        let run = |seed| {
            let mut r = VecRollout::new(config(seed));
            let (mut ts, mut done) = (Vec::new(), Vec::new());
            for _ in 0..60 {
                r.step(&net, 0, 0.5, &mut ts, &mut done);
            }
            ts
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }
}
