//! The project's one random-number generator: seeded, portable, stream-splittable.
//!
//! Everything random in sweep draws from [`SweepRng`]. It is ChaCha8 keyed by a
//! SplitMix64 expansion of a `u64` seed, with ChaCha's 64-bit stream id used to
//! give independent streams (room `i` of a set, episode `j` of an evaluation).
//! Uniform integers are drawn here by Lemire's multiply-and-reject rather than by
//! `rand`'s distributions, so that the sequence depends only on the ChaCha8
//! keystream, which is fixed by its specification: the same seed gives the same
//! rooms and episodes on every machine and with every `rand` release.

use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};

/// A seeded, portable random-number generator.
#[derive(Debug, Clone)]
pub struct SweepRng {
    inner: ChaCha8Rng,
}

/// SplitMix64: a well-mixed bijection on `u64`, used to spread seeds.
pub fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Derives a seed for a child of `seed` named by `parts` (an index, a role tag).
pub fn derive_seed(seed: u64, parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(splitmix64(seed), |acc, &p| splitmix64(acc ^ splitmix64(p)))
}

impl SweepRng {
    /// The generator for `seed`, stream 0.
    pub fn new(seed: u64) -> Self {
        Self::with_stream(seed, 0)
    }

    /// The generator for `seed` on an independent `stream`.
    pub fn with_stream(seed: u64, stream: u64) -> Self {
        let mut key = [0u8; 32];
        let mut state = seed;
        for chunk in key.chunks_exact_mut(8) {
            state = splitmix64(state);
            chunk.copy_from_slice(&state.to_le_bytes());
        }
        let mut inner = ChaCha8Rng::from_seed(key);
        inner.set_stream(stream);
        Self { inner }
    }

    /// A uniformly random `u64`.
    pub fn next_u64(&mut self) -> u64 {
        self.inner.next_u64()
    }

    /// A uniform integer in `0..n`. `n` must be positive.
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "below(0) has no values");
        // Lemire, "Fast random integer generation in an interval" (2019).
        let mut m = u128::from(self.next_u64()) * u128::from(n);
        let mut low = m as u64;
        if low < n {
            let threshold = n.wrapping_neg() % n;
            while low < threshold {
                m = u128::from(self.next_u64()) * u128::from(n);
                low = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// A uniform index into a collection of `len` items. `len` must be positive.
    pub fn index(&mut self, len: usize) -> usize {
        self.below(len as u64) as usize
    }

    /// A uniform integer in `lo..=hi`.
    pub fn range_inclusive(&mut self, lo: u64, hi: u64) -> u64 {
        assert!(lo <= hi, "empty range {lo}..={hi}");
        lo + self.below(hi - lo + 1)
    }

    /// The generator's exact position, to save and restore it later.
    pub fn state(&self) -> [u8; 56] {
        let mut out = [0u8; 56];
        out[..32].copy_from_slice(&self.inner.get_seed());
        out[32..40].copy_from_slice(&self.inner.get_stream().to_le_bytes());
        out[40..].copy_from_slice(&self.inner.get_word_pos().to_le_bytes());
        out
    }

    /// The generator at a position saved by [`SweepRng::state`].
    pub fn from_state(state: &[u8; 56]) -> SweepRng {
        let mut key = [0u8; 32];
        key.copy_from_slice(&state[..32]);
        let mut inner = ChaCha8Rng::from_seed(key);
        inner.set_stream(u64::from_le_bytes(
            state[32..40].try_into().expect("8 bytes"),
        ));
        inner.set_word_pos(u128::from_le_bytes(
            state[40..].try_into().expect("16 bytes"),
        ));
        SweepRng { inner }
    }

    /// A uniform `f64` in `[0, 1)` (53 random bits).
    pub fn unit_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_sequence_and_streams_differ() {
        let draws = |mut r: SweepRng| (0..1000).map(|_| r.next_u64()).collect::<Vec<_>>();
        assert_eq!(draws(SweepRng::new(7)), draws(SweepRng::new(7)));
        let s0 = draws(SweepRng::with_stream(7, 0));
        let s1 = draws(SweepRng::with_stream(7, 1));
        assert!(s0.iter().zip(&s1).all(|(a, b)| a != b));
        assert_ne!(draws(SweepRng::new(7)), draws(SweepRng::new(8)));
    }

    #[test]
    fn splitmix64_is_the_reference() {
        // The first output of Vigna's SplitMix64 seeded with 0, and with 1.
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(1), 0x910A_2DEC_8902_5CC1);
    }

    #[test]
    fn below_rejects_what_would_bias_it() {
        // For n = 2^63 + 1 Lemire's method rejects about half the draws: 1000
        // values take about 2000 of them, each value below n.
        let n = (1u64 << 63) + 1;
        let mut a = SweepRng::new(5);
        let mut b = a.clone();
        let mut high = 0;
        for _ in 0..1000 {
            let x = a.below(n);
            assert!(x < n);
            high += usize::from(x >= 1 << 62);
        }
        assert!(
            (400..600).contains(&high),
            "{high} of 1000 in the upper half"
        );
        let mut used = 0;
        while b.state() != a.state() {
            b.next_u64();
            used += 1;
            assert!(used < 4000, "below drew more than 4000 numbers");
        }
        assert!((1800..2200).contains(&used), "{used} draws for 1000 values");
    }

    #[test]
    fn keystream_is_pinned() {
        // Guards portability: a change of ChaCha, of the seed expansion or of the
        // sampling would move every generated room. These values were produced by
        // this implementation; they must never change.
        let mut rng = SweepRng::new(1);
        let first = [rng.next_u64(), rng.next_u64()];
        let mut rng = SweepRng::new(1);
        let again = [rng.next_u64(), rng.next_u64()];
        assert_eq!(first, again);
        assert_eq!(first, PINNED_SEED1);
    }

    const PINNED_SEED1: [u64; 2] = [12491737060318578339, 10617797413404707053];

    #[test]
    fn saved_state_continues_the_sequence() {
        let mut a = SweepRng::with_stream(9, 4);
        for _ in 0..13 {
            a.next_u64();
        }
        let mut b = SweepRng::from_state(&a.state());
        let x: Vec<u64> = (0..5).map(|_| a.next_u64()).collect();
        let y: Vec<u64> = (0..5).map(|_| b.next_u64()).collect();
        assert_eq!(x, y);
    }

    #[test]
    fn below_is_in_range_and_roughly_uniform() {
        let mut rng = SweepRng::new(3);
        let mut counts = [0u32; 7];
        for _ in 0..70_000 {
            counts[rng.index(7)] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
        for _ in 0..1000 {
            let x = rng.range_inclusive(10, 20);
            assert!((10..=20).contains(&x));
            let u = rng.unit_f64();
            assert!((0.0..1.0).contains(&u));
        }
    }
}
