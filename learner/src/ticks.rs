//! Round axis ticks for the SVG figures: steps of 1, 2 or 5 times a power
//! of ten, so that an axis reads 0, 20, 40 … rather than 0, 21, 42 ….

/// An axis from `lo` to `hi`, widened to whole steps, and its tick values.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub lo: f64,
    pub hi: f64,
    pub ticks: Vec<f64>,
    /// Decimals that show a tick exactly.
    pub decimals: usize,
}

/// About `count` round ticks spanning `lo..=hi` (widened to `lo + 1` when
/// the range is empty or not finite).
pub fn axis(lo: f64, hi: f64, count: u32) -> Axis {
    let (lo, hi) = match (lo.is_finite(), hi.is_finite()) {
        (true, true) if hi > lo => (lo, hi),
        (true, _) => (lo, lo + 1.0),
        _ => (0.0, 1.0),
    };
    let want = f64::from(count.max(1));
    let power = 10f64.powf(((hi - lo) / want).log10().floor());
    // The round step whose number of intervals is nearest the count asked.
    let off = |s: f64| ((hi - lo) / s - want).abs();
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * power)
        .fold(power, |best, s| if off(s) < off(best) { s } else { best });
    if !(step > 0.0 && step.is_finite()) {
        // A range below f64's resolution, or past its largest values.
        return axis(0.0, 1.0, count);
    }
    // Float noise (0.30000000000000004) is not a step more.
    let first = (lo / step + 1e-9).floor();
    let last = (hi / step - 1e-9).ceil();
    let ticks: Vec<f64> = (0..=(last - first) as i64)
        .map(|k| (first + k as f64) * step)
        .collect();
    let decimals = ((-step.log10().floor()).max(0.0) as usize).min(17);
    let (wide_lo, wide_hi) = (first * step, last * step);
    if !(wide_lo.is_finite() && wide_hi.is_finite()) {
        // Widened past f64's largest values: the range as it is.
        let ticks = ticks
            .into_iter()
            .filter(|t| (lo..=hi).contains(t))
            .collect();
        return Axis {
            lo,
            hi,
            ticks,
            decimals,
        };
    }
    Axis {
        lo: wide_lo,
        hi: wide_hi,
        ticks,
        decimals,
    }
}

/// Round ticks inside `lo..=hi`, the axis left as it is: for an x axis
/// whose end is the data's (the last step, the last episode).
pub fn inside(lo: f64, hi: f64, count: u32) -> Axis {
    let a = axis(lo, hi, count);
    let eps = (a.hi - a.lo) * 1e-9;
    Axis {
        lo,
        hi,
        ticks: a
            .ticks
            .into_iter()
            .filter(|t| *t >= lo - eps && *t <= hi + eps)
            .collect(),
        decimals: a.decimals,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_span_the_data() {
        let a = axis(0.0, 105.0, 5);
        assert_eq!(a.ticks, [0.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0]);
        assert_eq!((a.lo, a.hi, a.decimals), (0.0, 120.0, 0));
        let a = axis(0.0, 1800.0, 6);
        assert_eq!(a.ticks, [0.0, 500.0, 1000.0, 1500.0, 2000.0]);
        let a = axis(0.0, 0.0173, 5);
        assert_eq!((a.ticks.len(), a.decimals), (5, 3));
        assert!((a.hi - 0.02).abs() < 1e-12);
        let a = axis(-3.0, 7.0, 5);
        assert_eq!(a.ticks, [-4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0]);
        assert_eq!(axis(5.0, 5.0, 5).lo, 5.0);
        let a = axis(f64::NAN, 1.0, 5);
        assert_eq!((a.ticks.len(), a.decimals), (6, 1));
        // Not a step more for float noise: 0, 0.1, 0.2, 0.3.
        assert_eq!(axis(0.0, 0.30000000000000004, 3).ticks.len(), 4);
        for (lo, hi) in [(0.0, 1e-320), (0.0, f64::MAX), (-f64::MAX, f64::MAX)] {
            let a = axis(lo, hi, 5);
            assert!(
                a.ticks.iter().all(|t| t.is_finite()) && a.decimals <= 17,
                "{a:?}"
            );
        }
        let x = inside(0.0, 1800.0, 6);
        assert_eq!(x.ticks, [0.0, 500.0, 1000.0, 1500.0]);
        assert_eq!((x.lo, x.hi), (0.0, 1800.0));
    }
}
