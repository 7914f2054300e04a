//! `sweep plot RUN_DIR`: the paper's training figures from a run's metrics, as SVG.
//!
//! Running averages (over 100 episodes) of coverage and of collisions against
//! the training episode, the ε schedule as the episodes used it, and the loss
//! against updates. One file per figure in `RUN_DIR/plots/`.

use crate::atomic::write_atomic;
use crate::train::METRICS_FILE;
use anyhow::Context;
use clap::Args;
use std::fmt::Write;
use std::path::PathBuf;

#[derive(Debug, Clone, Args)]
pub struct PlotArgs {
    /// The run directory (holding metrics.jsonl).
    pub run_dir: PathBuf,
    /// Where to write the figures [default: RUN_DIR/plots].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Episodes in each running average.
    #[arg(long, default_value_t = 100)]
    pub window: usize,
}

/// A metrics file that reads but holds nothing to draw, or a line that is
/// not one (EX_DATAERR).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadMetrics(pub String);

/// One line of a figure.
struct Series {
    xs: Vec<f64>,
    ys: Vec<f64>,
}

fn running_mean(xs: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(xs.len());
    let mut sum = 0.0;
    for (i, &x) in xs.iter().enumerate() {
        sum += x;
        if i >= window {
            sum -= xs[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// Escapes text for SVG.
pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The opening of an SVG figure: the canvas, a white ground and the title.
pub(crate) fn svg_head(w: f64, h: f64, title: &str) -> String {
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(svg, r##"<rect width="{w}" height="{h}" fill="#ffffff"/>"##);
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="24" font-size="15" text-anchor="middle">{}</text>"#,
        w / 2.0,
        esc(title)
    );
    svg
}

/// An SVG line chart with axes, ticks and labels.
fn chart(title: &str, xlabel: &str, ylabel: &str, s: &Series) -> String {
    let (w, h, left, bottom, top, right) = (720.0, 360.0, 70.0, 50.0, 40.0, 20.0);
    let finite = |v: &&f64| v.is_finite();
    let x0 = s.xs.iter().copied().fold(f64::INFINITY, f64::min);
    let x1 = s.xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    // A figure with nothing to show yet (no update logged) still gets axes.
    let x0 = if x0.is_finite() { x0 } else { 0.0 };
    let y0 =
        s.ys.iter()
            .filter(finite)
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(0.0);
    let mut y1 =
        s.ys.iter()
            .filter(finite)
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
    if y1.partial_cmp(&y0) != Some(std::cmp::Ordering::Greater) {
        y1 = y0 + 1.0;
    }
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let ya = crate::ticks::axis(y0, y1, 5);
    let xa = crate::ticks::inside(x0, x1, 5);
    let (y0, y1) = (ya.lo, ya.hi);
    let px = |x: f64| left + (x - x0) / (x1 - x0) * (w - left - right);
    let py = |y: f64| h - bottom - (y - y0) / (y1 - y0) * (h - bottom - top);
    let mut svg = svg_head(w, h, title);
    for &yv in &ya.ticks {
        let _ = writeln!(
            svg,
            r##"<line x1="{left}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e4e4e4"/><text x="{:.1}" y="{:.1}" text-anchor="end">{yv:.d$}</text>"##,
            w - right,
            left - 6.0,
            py(yv) + 4.0,
            y = py(yv),
            d = ya.decimals
        );
    }
    for &xv in &xa.ticks {
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{xv:.d$}</text>"#,
            px(xv),
            h - bottom + 18.0,
            d = xa.decimals
        );
    }
    let _ = writeln!(
        svg,
        r##"<line x1="{left}" y1="{b}" x2="{r}" y2="{b}" stroke="#333"/><line x1="{left}" y1="{top}" x2="{left}" y2="{b}" stroke="#333"/>"##,
        b = h - bottom,
        r = w - right
    );
    let _ = writeln!(
        svg,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{xlabel}</text><text x="16" y="{:.1}" text-anchor="middle" transform="rotate(-90 16 {:.1})">{ylabel}</text>"#,
        (left + w - right) / 2.0,
        h - 10.0,
        (top + h - bottom) / 2.0,
        (top + h - bottom) / 2.0
    );
    // At most ~1500 points: thin long runs evenly, always to the last one.
    let stride = (s.xs.len() / 1500).max(1);
    let last = s.xs.len().saturating_sub(1);
    let mut pts = String::new();
    let mut drawn = 0;
    for (k, (x, y)) in s.xs.iter().zip(&s.ys).enumerate() {
        if (k % stride == 0 || k == last) && y.is_finite() {
            let _ = write!(pts, "{:.1},{:.1} ", px(*x), py(*y));
            drawn += 1;
        }
    }
    let _ = writeln!(
        svg,
        r##"<polyline points="{}" fill="none" stroke="#1f6feb" stroke-width="1.5"/>"##,
        pts.trim_end()
    );
    // A line of one point draws nothing: mark it.
    if drawn == 1
        && let Some((x, y)) = pts.trim_end().split_once(',')
    {
        let _ = writeln!(svg, r##"<circle cx="{x}" cy="{y}" r="3" fill="#1f6feb"/>"##);
    }
    svg.push_str("</svg>\n");
    svg
}

pub fn run(args: &PlotArgs) -> anyhow::Result<()> {
    for p in draw(args)? {
        crate::stdout::line(&p.display().to_string())?;
    }
    Ok(())
}

/// Writes the figures; returns their paths.
pub fn draw(args: &PlotArgs) -> anyhow::Result<Vec<PathBuf>> {
    use crate::capped_line::Line;
    if args.window == 0 {
        return Err(crate::config::ConfigError::Value(
            "--window: 0 episodes; a running mean needs 1 or more".into(),
        )
        .into());
    }
    let path = args.run_dir.join(METRICS_FILE);
    let cannot = || format!("{}: cannot read the run's metrics", path.display());
    // A line at a time: a long run's file (its accounting lines above all)
    // can be far larger than what the figures need.
    let mut reader = std::io::BufReader::new(std::fs::File::open(&path).with_context(cannot)?);
    let (mut ep, mut coverage, mut collisions, mut epsilon) = (vec![], vec![], vec![], vec![]);
    let (mut updates, mut loss) = (vec![], vec![]);
    let mut buf = Vec::new();
    for i in 0.. {
        let whole =
            match crate::capped_line::read(&mut reader, &mut buf, crate::train::MAX_EPISODE_LINE)
                .with_context(cannot)?
            {
                Line::Eof => break,
                Line::Whole => true,
                Line::Unfinished => false,
                // Episode and training lines are short: a long line that
                // begins as an object is an accounting line, passed over unkept.
                Line::TooLong if buf.trim_ascii_start().starts_with(b"{") => continue,
                Line::TooLong => {
                    return Err(BadMetrics(format!(
                        "{}:{}: not a JSON metrics line (and longer than any sweep writes \
                     but accounting lines)",
                        path.display(),
                        i + 1
                    ))
                    .into());
                }
            };
        let line = buf.as_slice();
        if line.trim_ascii().is_empty() {
            continue;
        }
        // Only the kinds drawn are parsed; the others (accounting lines can
        // be megabytes) need only look like a JSON object.
        let wanted = |kind| crate::train::line_is_kind(line, kind);
        let object = line.trim_ascii().starts_with(b"{") && line.trim_ascii().ends_with(b"}");
        if whole && object && !wanted("episode") && !wanted("train") {
            continue;
        }
        let v: serde_json::Value = match serde_json::from_slice(line) {
            Ok(v) => v,
            // A run still writing, or killed mid-line, ends in a partial
            // line: the figures are of what was written in full.
            Err(_) if !whole => {
                tracing::warn!(
                    line = i + 1,
                    "{}: skipping the unfinished last line",
                    path.display()
                );
                break;
            }
            Err(e) => {
                return Err(BadMetrics(format!(
                    "{}:{}: not a JSON metrics line: {e}",
                    path.display(),
                    i + 1
                ))
                .into());
            }
        };
        let num = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
        match v.get("kind").and_then(|k| k.as_str()) {
            Some("episode") => {
                if let (Some(e), Some(c), Some(b), Some(eps)) = (
                    num("episode"),
                    num("coverage"),
                    num("collisions"),
                    num("epsilon"),
                ) {
                    ep.push(e);
                    coverage.push(100.0 * c);
                    collisions.push(b);
                    epsilon.push(eps);
                }
            }
            Some("train") => {
                if let (Some(u), Some(l)) = (num("updates"), num("loss")) {
                    updates.push(u);
                    loss.push(l);
                }
            }
            _ => {}
        }
    }
    if ep.is_empty() {
        return Err(BadMetrics(format!("{}: no episodes recorded yet", path.display())).into());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run_dir.join("plots"));
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
    let w = args.window;
    let of = if w == 1 {
        "1 episode".to_string()
    } else {
        format!("{w} episodes")
    };
    let figures = [
        (
            "coverage.svg",
            chart(
                &format!("Coverage, running mean of {of}"),
                "episode",
                "coverage %",
                &Series {
                    xs: ep.clone(),
                    ys: running_mean(&coverage, w),
                },
            ),
        ),
        (
            "collisions.svg",
            chart(
                &format!("Collisions, running mean of {of}"),
                "episode",
                "collisions",
                &Series {
                    xs: ep.clone(),
                    ys: running_mean(&collisions, w),
                },
            ),
        ),
        (
            "epsilon.svg",
            chart(
                "ε as used",
                "episode",
                "ε",
                &Series {
                    xs: ep.clone(),
                    ys: epsilon,
                },
            ),
        ),
        (
            "loss.svg",
            chart(
                "Huber loss",
                "update",
                "loss",
                &Series {
                    xs: updates,
                    ys: loss,
                },
            ),
        ),
    ];
    let mut written = Vec::new();
    for (name, svg) in figures {
        let p = out.join(name);
        write_atomic(&p, svg.as_bytes())?;
        written.push(p);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chart of the points `xs`, `ys`.
    fn drawn(xs: Vec<f64>, ys: Vec<f64>) -> String {
        chart("t", "x", "y", &Series { xs, ys })
    }

    /// The last point of a chart's line, as drawn.
    fn last_point(svg: &str) -> &str {
        let points = svg.split("points=\"").nth(1).unwrap();
        points
            .split('"')
            .next()
            .unwrap()
            .rsplit(' ')
            .next()
            .unwrap()
    }

    #[test]
    fn running_mean_is_over_the_last_window() {
        assert_eq!(
            running_mean(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
        let svg = drawn(vec![0.0, 1.0], vec![1.0, 2.0]);
        assert!(svg.contains("<polyline") && svg.ends_with("</svg>\n"));
        // A long run is thinned, but its last point is drawn; a run of one
        // point gets a mark.
        let all: Vec<f64> = (0..10_001).map(f64::from).collect();
        let long = drawn(all.clone(), all);
        let ends = drawn(vec![0.0, 10_000.0], vec![0.0, 10_000.0]);
        assert_eq!(last_point(&long), last_point(&ends));
        assert!(!long.contains("<circle"));
        let one = drawn(vec![3.0], vec![0.5]);
        assert!(one.contains("<circle"), "{one}");
    }

    fn plot(dir: &std::path::Path) -> anyhow::Result<()> {
        run(&PlotArgs {
            run_dir: dir.to_path_buf(),
            out: None,
            window: 2,
        })
    }

    #[test]
    fn an_unfinished_last_line_is_left_out_and_a_bad_whole_one_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ep = |k: u32| {
            format!(
                r#"{{"kind":"episode","episode":{k},"coverage":0.5,"collisions":3,"epsilon":0.9}}"#
            )
        };
        let metrics = dir.path().join(METRICS_FILE);
        std::fs::write(&metrics, format!("{}\n{}\n{{\"kind\":\"epis", ep(1), ep(2))).unwrap();
        plot(dir.path()).unwrap();
        let loss = std::fs::read_to_string(dir.path().join("plots/loss.svg")).unwrap();
        assert!(
            !loss.contains("NaN"),
            "no updates yet still gives a sound figure"
        );

        std::fs::write(
            &metrics,
            format!("{}\n{{\"kind\":\"epis\n{}\n", ep(1), ep(3)),
        )
        .unwrap();
        let why = format!("{:#}", plot(dir.path()).unwrap_err());
        assert!(
            why.contains("metrics.jsonl:2: not a JSON metrics line"),
            "{why}"
        );
    }

    #[test]
    fn a_long_line_is_passed_over_without_being_kept() {
        let dir = tempfile::tempdir().unwrap();
        let ep = |k: u32| {
            format!(
                r#"{{"kind":"episode","episode":{k},"coverage":0.5,"collisions":3,"epsilon":0.9}}"#
            )
        };
        let long = "x".repeat(crate::train::MAX_EPISODE_LINE * 3);
        let metrics = dir.path().join(METRICS_FILE);
        // Longer than any line sweep writes but accounting ones, of a kind
        // that is drawn: read whole, it would be a third point.
        let padded = format!(
            r#"{{"kind":"episode","episode":9,"coverage":0.5,"collisions":3,"epsilon":0.9,"pad":"{long}"}}"#
        );
        std::fs::write(&metrics, format!("{}\n{padded}\n{}\n", ep(1), ep(2))).unwrap();
        plot(dir.path()).unwrap();
        let svg = std::fs::read_to_string(dir.path().join("plots/coverage.svg")).unwrap();
        let points = svg
            .split("points=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        assert_eq!(points.split(' ').count(), 2, "{svg}");
        std::fs::write(&metrics, format!("{}\n{long}\n{}\n", ep(1), ep(2))).unwrap();
        let why = format!("{:#}", plot(dir.path()).unwrap_err());
        assert!(
            why.contains("metrics.jsonl:2: not a JSON metrics line"),
            "{why}"
        );
    }

    #[test]
    fn lines_spaced_by_other_writers_are_drawn() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join(METRICS_FILE),
            "{ \"kind\": \"episode\", \"episode\": 1, \"coverage\": 0.5, \"collisions\": 3, \
             \"epsilon\": 0.9 }\n",
        )
        .unwrap();
        plot(dir.path()).unwrap();
        let svg = std::fs::read_to_string(dir.path().join("plots/coverage.svg")).unwrap();
        assert!(svg.contains("<circle"), "{svg}");
    }

    #[test]
    fn a_window_of_no_episodes_is_a_usage_error() {
        let dir = tempfile::tempdir().unwrap();
        let e = run(&PlotArgs {
            run_dir: dir.path().to_path_buf(),
            out: None,
            window: 0,
        })
        .unwrap_err();
        assert!(
            matches!(
                e.downcast_ref::<crate::config::ConfigError>(),
                Some(crate::config::ConfigError::Value(_))
            ),
            "{e:#}"
        );
        assert!(e.to_string().contains("--window: 0"), "{e}");
    }
}
