//! Histograms of bounded size for timings: quantiles to within 0.4 % however
//! long a measurement runs, where keeping every sample would grow without end.

/// Sub-buckets per power of two: 2^7, so a bucket is under 1/128 of its
/// values wide.
const SUB: u32 = 7;
const BUCKETS: usize = ((64 - SUB as usize) + 1) << SUB;

/// Counts of `u64` values (nanoseconds, say): exact below 128, and above it
/// in buckets under 0.8 % of their value wide (HdrHistogram's scheme).
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u64>,
    total: u64,
    max: u64,
}

impl Default for Histogram {
    fn default() -> Histogram {
        Histogram {
            counts: vec![0; BUCKETS],
            total: 0,
            max: 0,
        }
    }
}

fn index(v: u64) -> usize {
    if v < 1 << SUB {
        return v as usize;
    }
    let shift = 63 - v.leading_zeros() - SUB;
    let mantissa = (v >> shift) as usize & ((1 << SUB) - 1);
    ((shift as usize + 1) << SUB) + mantissa
}

/// The smallest value of bucket `i`.
fn lower(i: usize) -> u64 {
    if i < 1 << SUB {
        return i as u64;
    }
    let shift = (i >> SUB) - 1;
    let mantissa = (i & ((1 << SUB) - 1)) as u64;
    ((1 << SUB) + mantissa) << shift
}

impl Histogram {
    pub fn record(&mut self, v: u64) {
        self.counts[index(v)] += 1;
        self.total += 1;
        self.max = self.max.max(v);
    }

    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.total += other.total;
        self.max = self.max.max(other.max);
    }

    /// How many values were recorded.
    pub fn len(&self) -> u64 {
        self.total
    }

    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// The largest value recorded (0 for none).
    pub fn max(&self) -> u64 {
        self.max
    }

    /// The value of rank `round((len - 1) · p)` in sorted order, as the
    /// middle of its bucket (and at most the largest value); `None` when
    /// empty.
    pub fn quantile(&self, p: f64) -> Option<f64> {
        if self.total == 0 {
            return None;
        }
        let rank = ((self.total - 1) as f64 * p.clamp(0.0, 1.0)).round() as u64;
        let mut seen = 0;
        for (i, &n) in self.counts.iter().enumerate() {
            seen += n;
            if seen > rank {
                let lo = lower(i);
                let hi = if i + 1 < BUCKETS {
                    lower(i + 1) - 1
                } else {
                    u64::MAX
                };
                let mid = lo as f64 + (hi - lo) as f64 / 2.0;
                return Some(mid.min(self.max as f64));
            }
        }
        Some(self.max as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_tile_the_values_in_order() {
        let mut last = 0;
        for v in (0..5000u64).chain([u64::MAX / 3, u64::MAX - 1, u64::MAX]) {
            let i = index(v);
            assert!(i >= last && i < BUCKETS, "{v}");
            assert!(
                lower(i) <= v && (i + 1 == BUCKETS || v < lower(i + 1)),
                "{v}"
            );
            last = i;
        }
        // Each bucket under 1/128 of its values wide.
        for i in 128..BUCKETS - 1 {
            assert!((lower(i + 1) - lower(i)) * 128 <= lower(i), "{i}");
        }
    }

    #[test]
    fn quantiles_pick_the_ranked_value_to_within_its_bucket() {
        let mut h = Histogram::default();
        assert_eq!(h.quantile(0.5), None);
        for v in (1..=1000).map(|i| i * 1000) {
            h.record(v);
        }
        assert_eq!(h.len(), 1000);
        assert_eq!(h.max(), 1_000_000);
        for (p, exact) in [(0.5, 501_000.0), (0.99, 990_000.0), (0.0, 1000.0)] {
            let q = h.quantile(p).unwrap();
            assert!((q - exact).abs() <= exact * 0.004, "{p}: {q}");
        }
        assert_eq!(h.quantile(1.0), Some(1_000_000.0));
        // Small values are exact, and a merge counts both.
        let mut small = Histogram::default();
        for v in [3, 5, 7] {
            small.record(v);
        }
        assert_eq!(small.quantile(0.5), Some(5.0));
        small.merge(&h);
        assert_eq!(small.len(), 1003);
        assert_eq!(small.max(), 1_000_000);
        // The last bucket too.
        let mut top = Histogram::default();
        top.record(u64::MAX);
        let q = top.quantile(0.5).unwrap();
        assert!(q <= u64::MAX as f64 && q >= u64::MAX as f64 * 0.996, "{q}");
    }
}
