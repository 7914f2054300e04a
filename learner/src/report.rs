//! Writing evaluation results as a table, CSV or JSON.

use serde::{Deserialize, Serialize};
use shared::episode::EpisodeStats;
use shared::stats::Summary;
use std::io::Write;

/// How `sweep eval` prints its results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// The paper's metrics, one row per agent.
    #[default]
    Table,
    /// One row per episode.
    Csv,
    /// The summary as a JSON object.
    Json,
}

/// A CSV field, quoted where it holds a comma, a quote or a line break.
pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.digits$}"))
}

/// One episode of an evaluation, with the room it ran in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeRow {
    pub room: String,
    pub episode: u32,
    pub stats: EpisodeStats,
}

/// Writes `summaries` (and, for CSV, the `episodes` behind each) in `format`.
pub fn write_summary(
    out: &mut dyn Write,
    format: Format,
    summaries: &[Summary],
    episodes: &[&[EpisodeRow]],
) -> std::io::Result<()> {
    match format {
        Format::Json => {
            let json = if summaries.len() == 1 {
                serde_json::to_string_pretty(&summaries[0])
            } else {
                serde_json::to_string_pretty(summaries)
            }
            .map_err(std::io::Error::other)?;
            writeln!(out, "{json}")
        }
        Format::Csv => {
            writeln!(
                out,
                "agent,room,episode,free,covered,coverage_percent,collisions,steps,complete"
            )?;
            for (summary, eps) in summaries.iter().zip(episodes) {
                for row in eps.iter() {
                    let e = &row.stats;
                    writeln!(
                        out,
                        "{},{},{},{},{},{:.4},{},{},{}",
                        csv_field(&summary.agent),
                        csv_field(&row.room),
                        row.episode,
                        e.free,
                        e.covered,
                        // In percent, as the table, the JSON and campaigns.
                        100.0 * e.coverage(),
                        e.collisions,
                        e.steps,
                        e.complete
                    )?;
                }
            }
            Ok(())
        }
        Format::Table => {
            let headers = [
                "agent",
                "episodes",
                "coverage %",
                "collisions",
                "steps",
                "complete",
                "steps/free",
                "collisions/free",
                "free cells",
            ];
            let rows: Vec<[String; 9]> = summaries
                .iter()
                .map(|s| {
                    [
                        s.agent.clone(),
                        s.episodes.to_string(),
                        mean_pm(s.coverage_mean, s.coverage_std, s.episodes, 2),
                        mean_pm(s.collisions_mean, s.collisions_std, s.episodes, 1),
                        format!("{:.1}", s.steps_mean),
                        format!("{:.1} %", 100.0 * s.complete_fraction),
                        opt(s.steps_per_free_mean, 3),
                        format!("{:.3}", s.collisions_per_free_mean),
                        format!("{:.1}", s.free_mean),
                    ]
                })
                .collect();
            let mut widths: Vec<usize> = headers.iter().map(|h| h.chars().count()).collect();
            for row in &rows {
                for (w, cell) in widths.iter_mut().zip(row) {
                    *w = (*w).max(cell.chars().count());
                }
            }
            let line = |cells: &[&str]| {
                cells
                    .iter()
                    .zip(&widths)
                    .map(|(c, w)| format!("{c:<w$}"))
                    .collect::<Vec<_>>()
                    .join("  ")
                    .trim_end()
                    .to_string()
            };
            writeln!(out, "{}", line(&headers))?;
            for row in &rows {
                let cells: Vec<&str> = row.iter().map(String::as_str).collect();
                writeln!(out, "{}", line(&cells))?;
            }
            Ok(())
        }
    }
}

/// "1 room", "2 rooms".
pub fn counted(n: usize, thing: &str) -> String {
    format!("{n} {thing}{}", if n == 1 { "" } else { "s" })
}

/// `mean ± spread`, or the mean alone where `n` is under 2: one sample has no
/// spread, and `± 0.00` would claim it is exact.
pub fn mean_pm(mean: f64, spread: f64, n: usize, digits: usize) -> String {
    with_spread(format!("{mean:.digits$}"), spread, n, digits)
}

/// `mean` as written, then `± spread` where `n` is 2 or more.
pub fn with_spread(mean: String, spread: f64, n: usize, digits: usize) -> String {
    if n < 2 {
        mean
    } else {
        format!("{mean} ± {spread:.digits$}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_thing_is_singular() {
        assert_eq!(counted(1, "room set"), "1 room set");
        assert_eq!(counted(0, "episode"), "0 episodes");
        assert_eq!(counted(2, "run"), "2 runs");
    }

    fn summary() -> (Summary, Vec<EpisodeRow>) {
        let eps = vec![
            EpisodeStats {
                free: 10,
                covered: 10,
                collisions: 1,
                steps: 14,
                complete: true,
            },
            EpisodeStats {
                free: 20,
                covered: 10,
                collisions: 3,
                steps: 1800,
                complete: false,
            },
        ];
        let rows = eps
            .iter()
            .enumerate()
            .map(|(i, &stats)| EpisodeRow {
                room: format!("r{i}"),
                episode: 0,
                stats,
            })
            .collect();
        (Summary::new("frontier", &eps), rows)
    }

    #[test]
    fn json_has_the_documented_keys() {
        let (s, eps) = summary();
        let mut buf = Vec::new();
        write_summary(&mut buf, Format::Json, &[s], &[&eps]).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
        for key in [
            "agent",
            "episodes",
            "coverage_mean",
            "coverage_std",
            "collisions_mean",
            "steps_mean",
            "complete_fraction",
            "steps_per_free_mean",
            "collisions_per_free_mean",
        ] {
            assert!(v.get(key).is_some(), "missing {key}");
        }
        assert_eq!(v["complete_fraction"], 0.5);
        assert_eq!(v["steps_per_free_mean"], 1.4);
        assert_eq!(v["collisions_per_free_mean"], 4.0 / 30.0);
    }

    #[test]
    fn table_and_csv_show_the_numbers() {
        let (s, eps) = summary();
        let mut buf = Vec::new();
        write_summary(&mut buf, Format::Table, std::slice::from_ref(&s), &[&eps]).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(text.lines().next().unwrap().starts_with("agent"));
        assert!(text.contains("75.00 ± 35.36"), "{text}");
        assert!(text.contains("50.0 %"), "{text}");
        let mut buf = Vec::new();
        write_summary(&mut buf, Format::Csv, &[s], &[&eps]).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert_eq!(text.lines().count(), 3);
        assert!(
            text.lines()
                .nth(2)
                .unwrap()
                .ends_with(",20,10,50.0000,3,1800,false"),
            "coverage in percent, as the table and the JSON: {text}"
        );
    }

    #[test]
    fn one_episode_shows_no_spread() {
        assert_eq!(mean_pm(75.0, 0.0, 1, 2), "75.00");
        assert_eq!(mean_pm(75.0, 3.5, 2, 1), "75.0 ± 3.5");
        let (mut s, eps) = summary();
        s.episodes = 1;
        let mut buf = Vec::new();
        write_summary(&mut buf, Format::Table, &[s], &[&eps[..1]]).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(!text.contains('±'), "{text}");
    }
}
