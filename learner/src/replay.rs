//! The replay buffer: a fixed-capacity ring of transitions, sampled uniformly.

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
        let mut items = oldest_first[oldest_first.len() - len..].to_vec();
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
        }
    }

    pub fn push(&mut self, t: Transition) {
        if self.items.len() < self.capacity {
            self.items.push(t);
        } else {
            self.items[self.next] = t;
        }
        self.next = (self.next + 1) % self.capacity;
        self.inserted += 1;
    }

    /// Fills `batch` with `size` transitions drawn uniformly (with
    /// replacement) using `rng`, laid out in `layout`. The buffer must not
    /// be empty.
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
        for i in 0..size {
            let t = &self.items[rng.index(self.items.len())];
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
            r.push(Transition {
                window,
                next_window: window,
                extra: [0; shared::observation::EXTRA],
                next_extra: [0; shared::observation::EXTRA],
                action: (i % 3) as u8,
                flags: if i % 50 == 0 { Transition::TERMINAL } else { 0 },
                time: 0.1,
                next_time: 0.2,
                reward: if i % 3 == 0 { 1.0 } else { -1.0 },
            });
        }
        r
    }

    /// The stored transitions, oldest first (for checkpoints).
    pub fn oldest_first(&self) -> impl Iterator<Item = &Transition> {
        let (newer, older) = self.items.split_at(if self.items.len() < self.capacity {
            0
        } else {
            self.next
        });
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
            window: [0; 81],
            next_window: [1; 81],
            extra: [0; shared::observation::EXTRA],
            next_extra: [0; shared::observation::EXTRA],
            action: 2,
            flags,
            time: 0.5,
            next_time: 0.6,
            reward,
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
