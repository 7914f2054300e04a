//! Means with 95 % confidence intervals, proportions with Wilson intervals,
//! and paired differences: the numbers a campaign report stands on.

use serde::Serialize;

/// Two-sided 95 % quantiles of Student's t for 1 to 30 degrees of freedom.
const T95: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// The two-sided 95 % quantile of t with `df` degrees of freedom.
pub fn t95(df: usize) -> f64 {
    match df {
        0 => f64::NAN,
        1..=30 => T95[df - 1],
        // Beyond 30: the Cornish-Fisher expansion around the normal quantile.
        _ => {
            let (z, n) = (1.959_964f64, df as f64);
            z + (z.powi(3) + z) / (4.0 * n)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
        }
    }
}

/// A sample mean with the half-width of its 95 % confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mean {
    pub n: usize,
    pub mean: f64,
    pub std: f64,
    /// Half-width of the 95 % interval (t-based); 0 for one sample.
    pub ci95: f64,
}

impl Mean {
    pub fn of(xs: impl IntoIterator<Item = f64>) -> Mean {
        // Welford's update: one pass, and no loss of precision on large sums.
        let (mut n, mut mean, mut sq) = (0usize, 0.0, 0.0);
        for x in xs {
            n += 1;
            let d = x - mean;
            mean += d / n as f64;
            sq += d * (x - mean);
        }
        if n == 0 {
            return Mean {
                n,
                mean: f64::NAN,
                std: f64::NAN,
                ci95: f64::NAN,
            };
        }
        let std = if n > 1 {
            (sq / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        let ci95 = if n > 1 {
            t95(n - 1) * std / (n as f64).sqrt()
        } else {
            0.0
        };
        Mean { n, mean, std, ci95 }
    }
}

/// A proportion with its 95 % Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Proportion {
    pub n: usize,
    pub p: f64,
    pub low: f64,
    pub high: f64,
}

impl Proportion {
    pub fn of(successes: usize, n: usize) -> Proportion {
        Proportion::wilson(successes as f64 / n as f64, n)
    }

    /// The share over clusters of trials (a room's episodes), each given as
    /// its own share: the interval counts clusters, not trials, which is
    /// conservative where the trials of a cluster are alike. With one trial
    /// a cluster it is [`Proportion::of`], bit for bit.
    pub fn over_rooms(shares: &[f64]) -> Proportion {
        let n = shares.len();
        Proportion::wilson(shares.iter().sum::<f64>() / n as f64, n)
    }

    /// With no trials, every figure is NaN (whatever `p`).
    fn wilson(p: f64, n: usize) -> Proportion {
        if n == 0 {
            return Proportion {
                n,
                p: f64::NAN,
                low: f64::NAN,
                high: f64::NAN,
            };
        }
        let z = 1.959_964f64;
        let nf = n as f64;
        let denom = 1.0 + z * z / nf;
        let centre = (p + z * z / (2.0 * nf)) / denom;
        let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / denom;
        Proportion {
            n,
            p,
            low: (centre - half).max(0.0),
            high: (centre + half).min(1.0),
        }
    }
}

/// Which way a metric is better.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Better {
    Higher,
    Lower,
}

/// `b - a` over pairs of episodes on the same room and seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Paired {
    pub diff: Mean,
    /// Pairs where b is better, the same, worse (for collisions and steps
    /// fewer is better).
    pub wins: usize,
    pub ties: usize,
    pub losses: usize,
}

impl Paired {
    pub fn of(a: &[f64], b: &[f64], better: Better) -> Paired {
        assert_eq!(a.len(), b.len(), "pairs need equal samples");
        let diff = Mean::of(a.iter().zip(b).map(|(x, y)| y - x));
        let (mut wins, mut ties, mut losses) = (0, 0, 0);
        for (x, y) in a.iter().zip(b) {
            let order = match better {
                Better::Higher => y.partial_cmp(x),
                Better::Lower => x.partial_cmp(y),
            };
            match order {
                Some(std::cmp::Ordering::Greater) => wins += 1,
                Some(std::cmp::Ordering::Less) => losses += 1,
                _ => ties += 1,
            }
        }
        Paired {
            diff,
            wins,
            ties,
            losses,
        }
    }
}

/// Minimum, quartiles and maximum, for box plots.
pub fn five_numbers(xs: &[f64]) -> Option<[f64; 5]> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let q = |p: f64| {
        let at = p * (v.len() - 1) as f64;
        let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
    };
    Some([v[0], q(0.25), q(0.5), q(0.75), v[v.len() - 1]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_and_intervals() {
        let m = Mean::of([1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        assert!((m.std - 1.290_994).abs() < 1e-6);
        // t(3) = 3.182: 3.182 * 1.291 / 2.
        assert!((m.ci95 - 2.054_0).abs() < 1e-3, "{m:?}");
        assert_eq!(Mean::of([5.0]).ci95, 0.0);
        assert!(Mean::of([]).mean.is_nan());
        assert!((t95(1000) - 1.962).abs() < 1e-3);
        assert!(t95(31) < t95(30) && t95(31) > 2.03, "{}", t95(31));
    }

    #[test]
    fn wilson_intervals_stay_inside_zero_and_one() {
        let p = Proportion::of(0, 10);
        assert_eq!((p.p, p.low), (0.0, 0.0));
        assert!((p.high - 0.2775).abs() < 1e-3, "{p:?}");
        let p = Proportion::of(50, 100);
        assert!((p.low - 0.4038).abs() < 1e-3 && (p.high - 0.5962).abs() < 1e-3);
        assert!((Proportion::of(10, 10).high - 1.0).abs() < 1e-12);
    }

    #[test]
    fn pairs_count_wins_and_differences() {
        let p = Paired::of(&[1.0, 2.0, 3.0], &[2.0, 2.5, 2.0], Better::Higher);
        assert_eq!((p.wins, p.ties, p.losses), (2, 0, 1));
        assert!((p.diff.mean - (0.5 / 3.0)).abs() < 1e-12);
        // Fewer collisions win: before, they counted as losses.
        let p = Paired::of(&[1.0, 2.0, 3.0], &[2.0, 2.0, 1.0], Better::Lower);
        assert_eq!((p.wins, p.ties, p.losses), (1, 1, 1));
        let p = Paired::of(&[5.0, 5.0], &[1.0, 9.0], Better::Lower);
        assert_eq!((p.wins, p.ties, p.losses), (1, 0, 1));
        let p = Paired::of(&[5.0, 5.0, 5.0], &[1.0, 1.0, 9.0], Better::Lower);
        assert_eq!((p.wins, p.losses), (2, 1));
        assert_eq!(
            five_numbers(&[4.0, 1.0, 3.0, 2.0, 5.0]),
            Some([1.0, 2.0, 3.0, 4.0, 5.0])
        );
        assert_eq!(five_numbers(&[]), None);
    }
}
