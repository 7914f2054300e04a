//! The campaign's SVG figures: coverage and collision distributions per
//! agent (box plots), mean coverage against the step (one line per agent),
//! and the training curves when the campaign trained.

use super::Finished;
use super::report::Cell;
use super::stats::five_numbers;
use crate::atomic::write_atomic;
use crate::plot::{esc, svg_head};
use std::fmt::Write;
use std::path::Path;

const COLOURS: [&str; 10] = [
    "#1f6feb", "#d1242f", "#1a7f37", "#9a6700", "#8250df", "#bf3989", "#0a7d8c", "#57606a",
    "#fb8500", "#2da44e",
];

struct Frame {
    w: f64,
    h: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
    /// The y axis: its range and the ticks drawn on it, one and the same.
    y: crate::ticks::Axis,
}

impl Frame {
    fn py(&self, y: f64) -> f64 {
        let (y0, y1) = (self.y.lo, self.y.hi);
        self.h - self.bottom - (y - y0) / (y1 - y0) * (self.h - self.bottom - self.top)
    }

    /// The canvas, title, y grid and axis labels.
    fn open(&self, title: &str, ylabel: &str) -> String {
        let (w, h) = (self.w, self.h);
        let mut svg = svg_head(w, h, title);
        let axis = &self.y;
        for &yv in &axis.ticks {
            let y = self.py(yv);
            let _ = writeln!(
                svg,
                r##"<line x1="{}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#e4e4e4"/><text x="{}" y="{:.1}" text-anchor="end">{yv:.d$}</text>"##,
                self.left,
                w - self.right,
                self.left - 6.0,
                y + 4.0,
                d = axis.decimals
            );
        }
        let mid = (self.top + h - self.bottom) / 2.0;
        let _ = writeln!(
            svg,
            r#"<text x="16" y="{mid:.1}" text-anchor="middle" transform="rotate(-90 16 {mid:.1})">{}</text>"#,
            esc(ylabel)
        );
        svg
    }
}

fn range(values: impl Iterator<Item = f64>) -> crate::ticks::Axis {
    let (mut lo, mut hi) = (0.0f64, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    // Widened to round ticks, which the frame then draws.
    crate::ticks::axis(lo, if hi <= lo { lo + 1.0 } else { hi }, 5)
}

/// Box plots (whiskers at the extremes) of `value` per cell.
fn boxes(
    title: &str,
    ylabel: &str,
    cells: &[&Cell<'_>],
    value: impl Fn(&super::journal::Episode) -> f64,
) -> String {
    let data: Vec<Vec<f64>> = cells
        .iter()
        .map(|c| c.episodes.iter().map(&value).collect())
        .collect();
    let y = range(data.iter().flatten().copied());
    let n = cells.len().max(1) as f64;
    let f = Frame {
        w: (160.0 + 90.0 * n).max(480.0),
        h: 400.0,
        left: 70.0,
        right: 20.0,
        top: 40.0,
        bottom: 90.0,
        y,
    };
    let mut svg = f.open(title, ylabel);
    let slot = (f.w - f.left - f.right) / n;
    for (i, (c, d)) in cells.iter().zip(&data).enumerate() {
        let Some([mn, q1, med, q3, mx]) = five_numbers(d) else {
            continue;
        };
        let x = f.left + slot * (i as f64 + 0.5);
        let colour = COLOURS[i % COLOURS.len()];
        let half = (slot * 0.3).min(30.0);
        let _ = writeln!(
            svg,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="{colour}"/><rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}" fill-opacity="0.25" stroke="{colour}"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{colour}" stroke-width="2"/>"##,
            f.py(mn),
            f.py(mx),
            x - half,
            f.py(q3),
            2.0 * half,
            (f.py(q1) - f.py(q3)).max(0.5),
            x - half,
            f.py(med),
            x + half,
            f.py(med)
        );
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let _ = writeln!(
            svg,
            r##"<circle cx="{x:.1}" cy="{:.1}" r="3" fill="#ffffff" stroke="{colour}"/>"##,
            f.py(mean)
        );
        let ly = f.h - f.bottom + 14.0;
        let _ = writeln!(
            svg,
            r#"<text x="{x:.1}" y="{ly:.1}" text-anchor="end" transform="rotate(-30 {x:.1} {ly:.1})">{}</text>"#,
            esc(c.agent)
        );
    }
    let _ = writeln!(
        svg,
        r##"<text x="{:.1}" y="{:.1}" text-anchor="end" fill="#57606a">box: quartiles; line: median; circle: mean; whiskers: min and max</text>"##,
        f.w - f.right,
        f.h - 8.0
    );
    svg.push_str("</svg>\n");
    svg
}

/// Mean coverage against the step, one line per cell.
fn curves(title: &str, cells: &[&Cell<'_>], steps: &[u32], max_steps: u32) -> String {
    let f = Frame {
        w: 760.0,
        h: 420.0,
        left: 70.0,
        right: 190.0,
        top: 40.0,
        bottom: 50.0,
        y: crate::ticks::axis(0.0, 100.0, 5),
    };
    let mut svg = f.open(title, "mean coverage %");
    let px = |t: f64| f.left + t / f64::from(max_steps.max(1)) * (f.w - f.left - f.right);
    let x = crate::ticks::inside(0.0, f64::from(max_steps), 6);
    for &t in &x.ticks {
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{t:.d$}</text>"#,
            px(t),
            f.h - f.bottom + 18.0,
            d = x.decimals
        );
    }
    let _ = writeln!(
        svg,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">step</text>"#,
        (f.left + f.w - f.right) / 2.0,
        f.h - 10.0
    );
    for (i, c) in cells.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let pts: String = c
            .curve
            .iter()
            .zip(steps)
            .map(|(y, &t)| format!("{:.1},{:.1} ", px(f64::from(t)), f.py(*y)))
            .collect();
        let _ = writeln!(
            svg,
            r##"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.6"/>"##,
            pts.trim_end()
        );
        let ly = f.top + 16.0 * i as f64 + 8.0;
        let lx = f.w - f.right + 12.0;
        let _ = writeln!(
            svg,
            r##"<line x1="{lx:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="{colour}" stroke-width="2"/><text x="{:.1}" y="{:.1}">{}</text>"##,
            lx + 18.0,
            lx + 24.0,
            ly + 4.0,
            esc(c.agent)
        );
    }
    svg.push_str("</svg>\n");
    svg
}

/// Writes the figures of every room set (and the training curves) into `dir`.
pub fn write(f: &Finished<'_>, cells: &[Cell<'_>], dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    for (k, set) in f.sets.iter().enumerate() {
        let here: Vec<&Cell<'_>> = cells.iter().filter(|c| std::ptr::eq(c.set, set)).collect();
        let name = |what: &str| dir.join(format!("{what}-{}.svg", k + 1));
        let on = format!("on {}", set.spec);
        write_atomic(
            &name("coverage"),
            boxes(
                &format!("Coverage per episode {on}"),
                "coverage %",
                &here,
                |e| 100.0 * f64::from(e.covered) / f64::from(e.free),
            )
            .as_bytes(),
        )?;
        write_atomic(
            &name("collisions"),
            boxes(
                &format!("Collisions per episode {on}"),
                "collisions",
                &here,
                |e| f64::from(e.collisions),
            )
            .as_bytes(),
        )?;
        write_atomic(
            &name("coverage-over-time"),
            curves(
                &format!("Coverage over the episode {on}"),
                &here,
                &f.campaign.curve_steps().collect::<Vec<_>>(),
                f.campaign.max_steps,
            )
            .as_bytes(),
        )?;
    }
    if let Some(run) = &f.trained {
        crate::plot::draw(&crate::plot::PlotArgs {
            run_dir: run.clone(),
            out: Some(dir.join("training")),
            window: 100,
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::RoomSet;
    use crate::campaign::journal::Episode;

    #[test]
    fn the_grid_drawn_is_the_frames_own() {
        let set = RoomSet {
            spec: "one".into(),
            rooms: Vec::new(),
            jobs: Vec::new(),
        };
        let cell = Cell {
            agent: "a",
            set: &set,
            episodes: vec![Episode {
                room: 0,
                episode: 0,
                free: 100,
                covered: 65,
                collisions: 0,
                steps: 1800,
                complete: false,
            }],
            curve: Vec::new(),
        };
        let svg = boxes("t", "coverage %", &[&cell], |e| f64::from(e.covered));
        // 0 to 70 in tens; before, a second choice of ticks drew 80 above
        // the frame, in the title's row.
        assert!(svg.contains(">70</text>"), "{svg}");
        assert!(!svg.contains(">80</text>"), "{svg}");
    }
}
