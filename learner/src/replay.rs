//! The replay buffer: a fixed-capacity ring of transitions, sampled uniformly
//! or by priority.

use serde::{Deserialize, Serialize};
use shared::SweepRng;
use shared::observation::{ObsLayout, forward_blocked};
use shared::transition::Transition;

/// A ring of at most `capacity` transitions; the oldest is overwritten first.
#[derive(Debug, Clone)]
pub struct Replay {
    items: Vec<Transition>,
    capacity: usize,
    next: usize,
    inserted: u64,
    priority: Option<Priorities>,
}

/// Proportional prioritized replay (Schaul et al. 2016): a transition is
/// drawn with probability `p^alpha / sum`, `p` its last |TD error| (plus a
/// small floor), and its update weighted by `(N P)^-beta` over the batch's
/// largest. A new transition starts at the |TD error| its actor computed
/// (Ape-X), or, with `initial = "max"` or where the actor sent none, at the
/// largest priority seen so far, so that it is drawn soon.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Prioritized {
    pub alpha: f64,
    pub beta: f64,
    #[serde(default)]
    pub initial: Initial,
}

/// Where a new transition's priority comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Initial {
    /// The actor's |TD error| by its copy of the network (Ape-X).
    #[default]
    Actor,
    /// The largest priority seen (Schaul et al.): every new transition is
    /// drawn soon, however little it would teach.
    Max,
}

impl Prioritized {
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("alpha", self.alpha), ("beta", self.beta)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("prioritized.{name} must be in [0, 1], not {v}"));
            }
        }
        Ok(())
    }
}

/// Priorities (as `p^alpha`) in a sum tree over the ring's slots.
#[derive(Debug, Clone)]
struct Priorities {
    config: Prioritized,
    /// Leaves at `[leaves, 2 leaves)`; each inner node the sum of its two
    /// children, recomputed (not accumulated), so the tree is a function of
    /// its leaves and a rebuilt one samples the same.
    tree: Vec<f64>,
    leaves: usize,
    /// The largest priority `p` seen, from 1 before any (Schaul et al.'s
    /// start: a new transition is drawn at least as often as any other).
    max: f64,
}

/// Added to |TD error|, so that no transition becomes undrawable.
const PRIORITY_FLOOR: f64 = 1e-3;

impl Priorities {
    fn new(config: Prioritized, capacity: usize) -> Priorities {
        let leaves = capacity.next_power_of_two();
        Priorities {
            config,
            tree: vec![0.0; 2 * leaves],
            leaves,
            max: 1.0,
        }
    }

    fn set(&mut self, slot: usize, value: f64) {
        let mut i = self.leaves + slot;
        self.tree[i] = value;
        while i > 1 {
            i /= 2;
            self.tree[i] = self.tree[2 * i] + self.tree[2 * i + 1];
        }
    }

    fn total(&self) -> f64 {
        self.tree[1]
    }

    /// The slot where the running sum of leaves passes `u`.
    fn find(&self, mut u: f64) -> usize {
        let mut i = 1;
        while i < self.leaves {
            if u < self.tree[2 * i] || self.tree[2 * i + 1] == 0.0 {
                i *= 2;
            } else {
                u -= self.tree[2 * i];
                i = 2 * i + 1;
            }
        }
        i - self.leaves
    }
}

/// A sampled minibatch laid out for the network: row-major observations.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<i64>,
    pub rewards: Vec<f32>,
    /// 0 where s' is terminal (no bootstrap), 1 otherwise. A truncated
    /// episode (time ran out) still bootstraps: the room was not covered.
    pub not_terminal: Vec<f32>,
    /// Where `forward` is masked in s' (the layout masks it and a known
    /// obstacle is ahead): bootstrapping leaves it out.
    pub next_blocked: Vec<bool>,
    /// Steps between s and s' (n-step returns): the bootstrap's discount is γ to this power.
    pub steps: Vec<u8>,
    /// Each sample's weight in the loss (1 unless prioritized).
    pub weights: Vec<f32>,
    /// The replay slot of each sample, for priority updates.
    pub slots: Vec<usize>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

impl Replay {
    /// An empty buffer. `capacity` must be positive.
    pub fn new(capacity: usize) -> Replay {
        assert!(
            capacity > 0,
            "a replay buffer needs room for one transition"
        );
        Replay {
            items: Vec::with_capacity(capacity.min(1 << 20)),
            capacity,
            next: 0,
            inserted: 0,
            priority: None,
        }
    }

    /// An empty buffer sampled by priority.
    pub fn prioritized(capacity: usize, config: Prioritized) -> Replay {
        Replay {
            priority: Some(Priorities::new(config, capacity)),
            ..Replay::new(capacity)
        }
    }

    /// The priority settings; `None` when sampled uniformly.
    pub fn sampling(&self) -> Option<Prioritized> {
        self.priority.as_ref().map(|p| p.config)
    }

    /// The priority settings, the slots' priorities (`p^alpha`) oldest
    /// first, and the largest priority seen; `None` when sampled uniformly.
    pub fn priorities(&self) -> Option<(Prioritized, Vec<f64>, f64)> {
        let p = self.priority.as_ref()?;
        let leaf = |slot: usize| p.tree[p.leaves + slot];
        let (start, len) = self.split();
        let values = (start..len).chain(0..start).map(leaf);
        Some((p.config, values.collect(), p.max))
    }

    /// A rebuilt buffer ([`Replay::from_parts`]) sampled by the priorities
    /// [`Replay::priorities`] returned.
    pub fn with_priorities(
        mut self,
        config: Prioritized,
        oldest_first: &[f64],
        max: f64,
    ) -> Option<Replay> {
        if oldest_first.len() != self.items.len()
            || !oldest_first.iter().all(|v| v.is_finite() && *v >= 0.0)
        {
            return None;
        }
        let mut p = Priorities::new(config, self.capacity);
        p.max = max;
        let (start, _) = self.split();
        for (k, &v) in oldest_first.iter().enumerate() {
            p.set((start + k) % self.items.len().max(1), v);
        }
        self.priority = Some(p);
        Some(self)
    }

    /// The slot of the oldest transition, and how many are stored.
    fn split(&self) -> (usize, usize) {
        let start = if self.items.len() < self.capacity {
            0
        } else {
            self.next
        };
        (start, self.items.len())
    }

    /// New priorities from the |TD errors| of the batch sampled last.
    pub fn update_priorities(&mut self, slots: &[usize], td: &[f32]) {
        let Some(p) = self.priority.as_mut() else {
            return;
        };
        for (&slot, &d) in slots.iter().zip(td) {
            let v = f64::from(d.abs()) + PRIORITY_FLOOR;
            p.max = p.max.max(v);
            // `libm`: the same priorities, to the bit, on every machine.
            p.set(slot, libm::pow(v, p.config.alpha));
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The stored transitions, in slot order.
    pub fn transitions(&self) -> &[Transition] {
        &self.items
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions ever inserted (including overwritten ones).
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// A buffer rebuilt from [`Replay::oldest_first`] and its counters, slot
    /// for slot: sampling draws slot indices, so a ring that has wrapped must
    /// come back with its oldest transition in the same slot, or a resumed
    /// run would train on other batches.
    pub fn from_parts(capacity: usize, oldest_first: Vec<Transition>, inserted: u64) -> Replay {
        let len = oldest_first.len().min(capacity);
        // The newest `len`, in the vector given (no copy of a large replay).
        let mut items = oldest_first;
        items.drain(..items.len() - len);
        let next = if len == capacity {
            let next = (inserted % capacity as u64) as usize;
            items.rotate_right(next);
            next
        } else {
            len % capacity
        };
        Replay {
            next,
            items,
            capacity,
            inserted,
            priority: None,
        }
    }

    pub fn push(&mut self, t: Transition) {
        if let Some(p) = self.priority.as_mut() {
            let v = match (p.config.initial, t.actor_priority()) {
                (Initial::Actor, Some(d)) => {
                    let v = f64::from(d) + PRIORITY_FLOOR;
                    p.max = p.max.max(v);
                    v
                }
                _ => p.max,
            };
            p.set(self.next, libm::pow(v, p.config.alpha));
        }
        if self.items.len() < self.capacity {
            self.items.push(t);
        } else {
            self.items[self.next] = t;
        }
        self.next = (self.next + 1) % self.capacity;
        self.inserted += 1;
    }

    /// Fills `batch` with `size` transitions drawn with replacement using
    /// `rng` (uniformly, or by priority with its importance weights), laid
    /// out in `layout`. The buffer must not be empty.
    pub fn sample(&self, size: usize, layout: &ObsLayout, rng: &mut SweepRng, batch: &mut Batch) {
        assert!(!self.items.is_empty(), "sampling an empty replay buffer");
        let n = layout.inputs();
        batch.obs.resize(size * n, 0.0);
        batch.next_obs.resize(size * n, 0.0);
        batch.actions.clear();
        batch.rewards.clear();
        batch.not_terminal.clear();
        batch.next_blocked.clear();
        batch.steps.clear();
        batch.weights.clear();
        batch.slots.clear();
        let total = self.priority.as_ref().map_or(0.0, Priorities::total);
        for i in 0..size {
            let slot = match &self.priority {
                // Stratified: one draw in each of `size` equal parts of the sum.
                Some(p) => {
                    let u = (i as f64 + rng.unit_f64()) * total / size as f64;
                    let slot = p.find(u).min(self.items.len() - 1);
                    let prob = p.tree[p.leaves + slot] / total;
                    batch
                        .weights
                        .push(libm::pow(self.items.len() as f64 * prob, -p.config.beta) as f32);
                    slot
                }
                None => {
                    batch.weights.push(1.0);
                    rng.index(self.items.len())
                }
            };
            batch.slots.push(slot);
            let t = &self.items[slot];
            let next = t.next_obs();
            t.write_obs(layout, &mut batch.obs[i * n..(i + 1) * n]);
            layout.write_flat(&next, &mut batch.next_obs[i * n..(i + 1) * n]);
            batch.next_blocked.push(forward_blocked(layout, &next));
            batch.steps.push(t.steps());
            batch.actions.push(i64::from(t.action));
            batch.rewards.push(t.reward);
            batch
                .not_terminal
                .push(if t.terminal() { 0.0 } else { 1.0 });
        }
        if self.priority.is_some() {
            let top = batch.weights.iter().copied().fold(0f32, f32::max);
            if top > 0.0 && top.is_finite() {
                batch.weights.iter_mut().for_each(|w| *w /= top);
            }
        }
    }

    /// A full buffer of `n` made-up transitions (random windows, rewards by
    /// action, every 50th terminal): data for tests and benchmarks.
    pub fn synthetic(n: usize, seed: u64) -> Replay {
        let mut r = Replay::new(n.max(1));
        let mut rng = SweepRng::new(seed);
        for i in 0..n {
            let mut window = [0i8; 81];
            for w in &mut window {
                *w = rng.index(4) as i8 - 1;
            }
            let window = shared::observation::pack_window(&window);
            r.push(Transition {
                window,
                next_window: window,
                maps: [0; shared::coarse::BYTES],
                next_maps: [0; shared::coarse::BYTES],
                extra: [0; shared::observation::EXTRA],
                next_extra: [0; shared::observation::EXTRA],
                action: (i % 3) as u8,
                flags: if i % 50 == 0 { Transition::TERMINAL } else { 0 },
                time: 0.1,
                next_time: 0.2,
                reward: if i % 3 == 0 { 1.0 } else { -1.0 },
                priority: 0.0,
            });
        }
        r
    }

    /// The stored transitions, oldest first (for checkpoints).
    pub fn oldest_first(&self) -> impl Iterator<Item = &Transition> {
        let (newer, older) = self.items.split_at(self.split().0);
        older.iter().chain(newer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::env::OBS_LEN;

    const PAPER: ObsLayout = ObsLayout::paper(shared::View::Egocentric);

    fn t(reward: f32, flags: u8) -> Transition {
        Transition {
            window: shared::observation::pack_window(&[0; 81]),
            next_window: shared::observation::pack_window(&[1; 81]),
            maps: [0; shared::coarse::BYTES],
            next_maps: [0; shared::coarse::BYTES],
            extra: [0; shared::observation::EXTRA],
            next_extra: [0; shared::observation::EXTRA],
            action: 2,
            flags,
            time: 0.5,
            next_time: 0.6,
            reward,
            priority: 0.0,
        }
    }

    #[test]
    fn ring_overwrites_the_oldest_and_keeps_order() {
        let mut r = Replay::new(3);
        for i in 0..5 {
            r.push(t(i as f32, 0));
        }
        assert_eq!(r.len(), 3);
        assert_eq!(r.inserted(), 5);
        let order: Vec<f32> = r.oldest_first().map(|t| t.reward).collect();
        assert_eq!(order, vec![2.0, 3.0, 4.0]);
        // Rebuilt from its contents, the ring behaves the same from here on.
        let mut back = Replay::from_parts(3, r.oldest_first().copied().collect(), 5);
        // Slot for slot, since sampling draws slots.
        assert_eq!(back.transitions(), r.transitions());
        r.push(t(5.0, 0));
        back.push(t(5.0, 0));
        let a: Vec<f32> = r.oldest_first().map(|t| t.reward).collect();
        let b: Vec<f32> = back.oldest_first().map(|t| t.reward).collect();
        assert_eq!(a, b);
        assert_eq!(back.transitions(), r.transitions());
        let (mut x, mut y) = (Batch::default(), Batch::default());
        r.sample(8, &PAPER, &mut SweepRng::new(1), &mut x);
        back.sample(8, &PAPER, &mut SweepRng::new(1), &mut y);
        assert_eq!(x.rewards, y.rewards);
        // Not yet full: the same.
        let mut small = Replay::new(4);
        small.push(t(1.0, 0));
        small.push(t(2.0, 0));
        let back = Replay::from_parts(4, small.oldest_first().copied().collect(), 2);
        assert_eq!(back.transitions(), small.transitions());
    }

    #[test]
    fn prioritized_samples_follow_the_priorities_and_survive_a_rebuild() {
        let config = Prioritized {
            alpha: 1.0,
            beta: 0.5,
            initial: Initial::Actor,
        };
        let mut r = Replay::prioritized(5, config);
        for i in 0..7 {
            r.push(t(i as f32, 0));
        }
        // Slots hold rewards 5, 6, 2, 3, 4; give them priorities 1 to 5.
        let slots: Vec<usize> = (0..5).collect();
        let td: Vec<f32> = (0..5).map(|k| k as f32 + 1.0 - 1e-3).collect();
        r.update_priorities(&slots, &td);
        let mut seen = [0u32; 5];
        let mut b = Batch::default();
        let mut rng = SweepRng::new(3);
        for _ in 0..300 {
            r.sample(50, &PAPER, &mut rng, &mut b);
            for &slot in &b.slots {
                seen[slot] += 1;
            }
            assert!(b.weights.iter().all(|&w| w > 0.0 && w <= 1.0));
            assert_eq!(b.weights.iter().copied().fold(0f32, f32::max), 1.0);
        }
        let total: u32 = seen.iter().sum();
        for (k, &n) in seen.iter().enumerate() {
            let want = (k + 1) as f64 / 15.0;
            let got = f64::from(n) / f64::from(total);
            assert!((got - want).abs() < 0.01, "slot {k}: {got} vs {want}");
        }
        // The rarest sample weighs most.
        r.sample(50, &PAPER, &mut SweepRng::new(4), &mut b);
        let w = |slot| b.weights[b.slots.iter().position(|&s| s == slot).unwrap()];
        assert!(w(0) > w(4));
        // (N P(i))^-β over its batch's largest: with α = 1 and β = 1/2, the
        // ratio of priorities 1 and 5 is √5.
        assert!((w(0) / w(4) - 5f32.sqrt()).abs() < 1e-3, "{}", w(0) / w(4));
        // Rebuilt as a resumed run rebuilds it, it draws the same batches.
        let (c, values, max) = r.priorities().unwrap();
        let back = Replay::from_parts(5, r.oldest_first().copied().collect(), 7)
            .with_priorities(c, &values, max)
            .unwrap();
        let (mut x, mut y) = (Batch::default(), Batch::default());
        r.sample(64, &PAPER, &mut SweepRng::new(9), &mut x);
        back.sample(64, &PAPER, &mut SweepRng::new(9), &mut y);
        assert_eq!(x, y);
        // A new transition without the actor's priority gets the largest seen.
        r.push(t(9.0, 0));
        assert!((r.priorities().unwrap().1[4] - 5.0).abs() < 1e-6);
        // One with it starts there (plus the floor), and may raise the largest.
        let mut low = t(9.0, 0);
        low.set_priority(0.5);
        r.push(low);
        assert!((r.priorities().unwrap().1[4] - 0.501).abs() < 1e-6);
        let mut high = t(9.0, 0);
        high.set_priority(8.0);
        r.push(high);
        let (_, values, max) = r.priorities().unwrap();
        assert!((values[4] - 8.001).abs() < 1e-6 && (max - 8.001).abs() < 1e-9);
        // Told to ignore it, the learner starts every one at the largest.
        let mut m = Replay::prioritized(
            4,
            Prioritized {
                initial: Initial::Max,
                ..config
            },
        );
        m.push(low);
        assert_eq!(m.priorities().unwrap().1, [1.0]);
        assert!(
            Prioritized {
                alpha: 1.5,
                beta: 0.0,
                initial: Initial::Actor,
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn samples_are_seeded_uniform_and_laid_out() {
        let mut r = Replay::new(100);
        for i in 0..100 {
            r.push(t(
                i as f32,
                if i == 7 {
                    Transition::TERMINAL
                } else {
                    Transition::TRUNCATED
                },
            ));
        }
        let mut a = Batch::default();
        let mut b = Batch::default();
        r.sample(64, &PAPER, &mut SweepRng::new(1), &mut a);
        r.sample(64, &PAPER, &mut SweepRng::new(1), &mut b);
        assert_eq!(a, b);
        assert_eq!(a.len(), 64);
        assert_eq!(a.obs.len(), 64 * OBS_LEN);
        assert_eq!(a.obs[81], 0.5);
        assert_eq!(a.next_obs[0], 1.0);
        // The cell ahead in s' is an obstacle, but this layout masks nothing.
        assert!(a.next_blocked.iter().all(|b| !b));
        let masked: ObsLayout = "egocentric+mask".parse().unwrap();
        r.sample(8, &masked, &mut SweepRng::new(1), &mut a);
        assert!(a.next_blocked.iter().all(|&b| b));
        for (reward, nt) in a.rewards.iter().zip(&a.not_terminal) {
            assert_eq!(
                *nt == 0.0,
                *reward == 7.0,
                "only the terminal one stops bootstrapping"
            );
        }
        let mut seen = [0u32; 100];
        for _ in 0..200 {
            r.sample(
                64,
                &PAPER,
                &mut SweepRng::with_stream(2, seen.iter().sum::<u32>() as u64),
                &mut a,
            );
            for &x in &a.rewards {
                seen[x as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c > 60 && c < 200), "{seen:?}");
    }
}
