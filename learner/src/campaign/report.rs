//! The campaign's outputs: `results.csv` (one row per episode),
//! `summary.json` and `report.md` (the paper's table with 95 % intervals, a
//! breakdown by room size, paired comparisons), and the plots.

use super::journal::Episode;
use super::spec::Report;
use super::stats::{Better, Mean, Paired, Proportion};
use super::{Finished, RoomSet};
use crate::atomic::write_atomic;
use crate::report::{counted, csv_field};
use serde_json::json;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

/// One agent on one room set: its episodes in job order, and its mean
/// coverage curve.
#[derive(Debug)]
pub struct Cell<'a> {
    pub agent: &'a str,
    pub set: &'a RoomSet,
    pub episodes: Vec<Episode>,
    /// Mean coverage in percent at [`super::spec::Campaign::curve_steps`].
    pub curve: Vec<f64>,
}

/// The cells of a finished campaign, room set by room set, agent by agent.
pub fn cells<'a>(f: &'a Finished<'_>) -> Vec<Cell<'a>> {
    let mut out = Vec::new();
    for set in f.sets {
        for a in f.agents {
            let chunks: Vec<_> = f
                .journal
                .done
                .range(
                    (a.label.clone(), set.spec.clone(), 0)
                        ..=(a.label.clone(), set.spec.clone(), usize::MAX),
                )
                .map(|(_, c)| c)
                .collect();
            let episodes: Vec<Episode> = chunks
                .iter()
                .flat_map(|c| c.episodes.iter().copied())
                .collect();
            let n = episodes.len().max(1) as f64;
            let points = chunks.first().map_or(0, |c| c.curve.len());
            let curve = (0..points)
                .map(|i| 100.0 * chunks.iter().map(|c| c.curve[i]).sum::<f64>() / n)
                .collect();
            out.push(Cell {
                agent: &a.label,
                set,
                episodes,
                curve,
            });
        }
    }
    out
}

fn coverage(e: &Episode) -> f64 {
    100.0 * f64::from(e.covered) / f64::from(e.free)
}

/// The interior side class of a room (the paper's rooms are 10 to 20).
pub fn size_class(set: &RoomSet, room: usize) -> &'static str {
    let r = &set.rooms[room].room;
    match r.rows().max(r.cols()).saturating_sub(2) {
        0..=9 => "< 10",
        10..=13 => "10-13",
        14..=16 => "14-16",
        17..=20 => "17-20",
        _ => "> 20",
    }
}

const SIZES: [&str; 5] = ["< 10", "10-13", "14-16", "17-20", "> 20"];

/// Each room's mean of `f` over its episodes, in room order. These are the
/// samples every interval stands on: episodes in one room are not
/// independent (a deterministic agent repeats itself exactly), so counting
/// them apart would narrow an interval without measuring anything new. With
/// one episode a room they are the episodes' own values, bit for bit.
fn per_room<'e>(
    episodes: impl IntoIterator<Item = &'e Episode>,
    f: impl Fn(&Episode) -> f64,
) -> Vec<f64> {
    let mut sums: BTreeMap<usize, (f64, u32)> = BTreeMap::new();
    for e in episodes {
        let s = sums.entry(e.room).or_default();
        s.0 += f(e);
        s.1 += 1;
    }
    sums.into_values().map(|(s, n)| s / f64::from(n)).collect()
}

fn collisions(e: &Episode) -> f64 {
    f64::from(e.collisions)
}

fn steps(e: &Episode) -> f64 {
    f64::from(e.steps)
}

fn complete(e: &Episode) -> f64 {
    f64::from(u8::from(e.complete))
}

/// Mean of `f` over `episodes`, with its interval over rooms.
fn mean<'e>(episodes: impl IntoIterator<Item = &'e Episode>, f: fn(&Episode) -> f64) -> Mean {
    Mean::of(per_room(episodes, f))
}

/// Share of `episodes` that finished their room, with its interval over rooms.
fn done<'e>(episodes: impl IntoIterator<Item = &'e Episode>) -> Proportion {
    Proportion::over_rooms(&per_room(episodes, complete))
}

fn cell_json(c: &Cell<'_>) -> serde_json::Value {
    let e = &c.episodes;
    let by_size: Vec<_> = SIZES
        .iter()
        .filter_map(|&s| {
            let sub: Vec<&Episode> = e
                .iter()
                .filter(|x| size_class(c.set, x.room) == s)
                .collect();
            (!sub.is_empty()).then(|| {
                json!({
                    "size": s,
                    "episodes": sub.len(),
                    "coverage_percent": mean(sub.iter().copied(), coverage),
                    "collisions": mean(sub.iter().copied(), collisions),
                    "complete": done(sub.iter().copied()),
                })
            })
        })
        .collect();
    json!({
        "agent": c.agent,
        "rooms": c.set.spec,
        "episodes": e.len(),
        "coverage_percent": mean(e, coverage),
        "collisions": mean(e, collisions),
        "steps": mean(e, steps),
        "complete": done(e),
        "by_size": by_size,
    })
}

/// Each agent against the first (the baseline) on the same rooms and seeds,
/// room by room.
fn paired(base: &Cell<'_>, c: &Cell<'_>) -> serde_json::Value {
    let get = |cell: &Cell<'_>, f: fn(&Episode) -> f64| per_room(&cell.episodes, f);
    json!({
        "rooms": c.set.spec,
        "baseline": base.agent,
        "agent": c.agent,
        "coverage_pp": Paired::of(&get(base, coverage), &get(c, coverage), Better::Higher),
        "collisions": Paired::of(&get(base, collisions), &get(c, collisions), Better::Lower),
        "steps": Paired::of(&get(base, steps), &get(c, steps), Better::Lower),
    })
}

fn pm(m: &Mean, digits: usize) -> String {
    crate::report::mean_pm(m.mean, m.ci95, m.n, digits)
}

fn markdown(f: &Finished<'_>, cells: &[Cell<'_>], paired_rows: &[serde_json::Value]) -> String {
    let mut md = String::new();
    let m = &f.meta;
    let _ = writeln!(md, "# Campaign `{}`\n", f.campaign.name);
    let _ = writeln!(
        md,
        "{} × {}, {} per room, at most {} steps; agent seed {}. \
         Every agent ran on the same rooms with the same seeds. ± is the half-width of the 95 % \
         confidence interval (Student's t; Wilson for % complete), over rooms: each room's mean \
         over its episodes is one sample, and n counts rooms.\n",
        counted(f.agents.len(), "agent"),
        counted(f.sets.len(), "room set"),
        counted(f.campaign.episodes_per_room as usize, "episode"),
        f.campaign.max_steps,
        f.campaign.seed
    );
    let _ = writeln!(
        md,
        "- git commit `{}`, sweep {}\n- machine: {}, {} ({} used)\n- wall time {:.1} s over {}\n",
        m["git_commit"].as_str().unwrap_or("unknown"),
        m["sweep_version"].as_str().unwrap_or(""),
        m["cpu"].as_str().unwrap_or(""),
        counted(m["cores"].as_u64().unwrap_or(0) as usize, "core"),
        counted(m["threads"].as_u64().unwrap_or(0) as usize, "thread"),
        m["wall_s"].as_f64().unwrap_or(0.0),
        counted(m["runs"].as_u64().unwrap_or(0) as usize, "run")
    );
    for set in f.sets {
        let here: Vec<&Cell<'_>> = cells.iter().filter(|c| std::ptr::eq(c.set, set)).collect();
        let _ = writeln!(
            md,
            "## Rooms `{}` ({})\n",
            set.spec,
            counted(set.rooms.len(), "room")
        );
        let _ = writeln!(
            md,
            "| agent | episodes | coverage % | collisions | steps | % complete |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for c in &here {
            let e = &c.episodes;
            let done = done(e);
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {:.1} ({:.1}–{:.1}) |",
                c.agent,
                e.len(),
                pm(&mean(e, coverage), 2),
                pm(&mean(e, collisions), 1),
                pm(&mean(e, steps), 0),
                100.0 * done.p,
                100.0 * done.low,
                100.0 * done.high
            );
        }
        let sizes: Vec<&str> = SIZES
            .iter()
            .copied()
            .filter(|s| (0..set.rooms.len()).any(|r| size_class(set, r) == *s))
            .collect();
        let _ = writeln!(md, "\nCoverage % by room size (interior side, cells):\n");
        let _ = writeln!(md, "| agent | {} |", sizes.join(" | "));
        let _ = writeln!(md, "|---|{}", "---|".repeat(sizes.len()));
        for c in &here {
            let row: Vec<String> = sizes
                .iter()
                .map(|s| {
                    let sub = c.episodes.iter().filter(|x| size_class(set, x.room) == *s);
                    let m = mean(sub, coverage);
                    format!("{} (n {})", pm(&m, 1), m.n)
                })
                .collect();
            let _ = writeln!(md, "| {} | {} |", c.agent, row.join(" | "));
        }
        let rows: Vec<_> = paired_rows
            .iter()
            .filter(|p| p["rooms"] == set.spec)
            .collect();
        if let Some(first) = rows.first() {
            let _ = writeln!(
                md,
                "\nPaired against `{}` (the same rooms and seeds; Δ = agent − baseline, \
                 room by room; coverage wins / ties / losses, rooms):\n",
                first["baseline"].as_str().unwrap_or("")
            );
            let _ = writeln!(
                md,
                "| agent | Δ coverage (pp) | Δ collisions | Δ steps | coverage W / T / L |"
            );
            let _ = writeln!(md, "|---|---|---|---|---|");
            for p in rows {
                let d = |k: &str| -> String {
                    let v = &p[k]["diff"];
                    let mean = v["mean"].as_f64().unwrap_or(f64::NAN);
                    crate::report::with_spread(
                        format!("{mean:+.2}"),
                        v["ci95"].as_f64().unwrap_or(f64::NAN),
                        v["n"].as_u64().unwrap_or(0) as usize,
                        2,
                    )
                };
                let c = &p["coverage_pp"];
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} / {} / {} |",
                    p["agent"].as_str().unwrap_or(""),
                    d("coverage_pp"),
                    d("collisions"),
                    d("steps"),
                    c["wins"],
                    c["ties"],
                    c["losses"]
                );
            }
        }
        let _ = writeln!(md);
    }
    if f.campaign.reports.contains(&Report::Plots) {
        let _ = writeln!(
            md,
            "Figures: `plots/` (coverage and collision distributions, coverage over time{}).",
            if f.trained.is_some() {
                ", training curves"
            } else {
                ""
            }
        );
    }
    md
}

/// Writes every report the campaign asks for into `out`.
pub fn write_all(f: &Finished<'_>, out: &Path) -> anyhow::Result<()> {
    let cells = cells(f);
    let mut paired_rows = Vec::new();
    for set in f.sets {
        let here: Vec<&Cell<'_>> = cells.iter().filter(|c| std::ptr::eq(c.set, set)).collect();
        if let Some((base, rest)) = here.split_first() {
            for c in rest {
                paired_rows.push(paired(base, c));
            }
        }
    }
    let wants = |r: Report| f.campaign.reports.contains(&r);
    if wants(Report::Csv) {
        let mut csv = String::from(
            "agent,rooms,room,room_index,episode,rows,cols,free_cells,coverage_percent,collisions,steps,complete\n",
        );
        for c in &cells {
            for e in &c.episodes {
                let named = &c.set.rooms[e.room];
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},{},{},{},{:.4},{},{},{}",
                    csv_field(c.agent),
                    csv_field(&c.set.spec),
                    csv_field(&named.name),
                    e.room,
                    e.episode,
                    named.room.rows(),
                    named.room.cols(),
                    e.free,
                    coverage(e),
                    e.collisions,
                    e.steps,
                    e.complete
                );
            }
        }
        write_atomic(&out.join("results.csv"), csv.as_bytes())?;
    }
    if wants(Report::Json) {
        let summary = json!({
            "campaign": f.campaign.name,
            "cells": cells.iter().map(cell_json).collect::<Vec<_>>(),
            "paired": paired_rows,
            "curves": cells.iter().map(|c| json!({
                "agent": c.agent,
                "rooms": c.set.spec,
                "every": f.campaign.curve_every,
                "steps": f.campaign.curve_steps().collect::<Vec<_>>(),
                "mean_coverage_percent": c.curve,
            })).collect::<Vec<_>>(),
        });
        write_atomic(
            &out.join("summary.json"),
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
    }
    if wants(Report::Markdown) {
        write_atomic(
            &out.join("report.md"),
            markdown(f, &cells, &paired_rows).as_bytes(),
        )?;
    }
    if wants(Report::Plots) {
        super::plots::write(f, &cells, &out.join("plots"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(room: usize, episode: u32, covered: u32, complete: bool) -> Episode {
        Episode {
            room,
            episode,
            free: 10,
            covered,
            collisions: room as u32,
            steps: 100,
            complete,
        }
    }

    #[test]
    fn intervals_count_rooms_not_the_episodes_in_them() {
        let once: Vec<Episode> = (0..6)
            .map(|r| episode(r, 0, 4 + r as u32, r % 2 == 0))
            .collect();
        // A deterministic agent: each room's second episode repeats its first.
        let twice: Vec<Episode> = once
            .iter()
            .flat_map(|e| [*e, Episode { episode: 1, ..*e }])
            .collect();
        for f in [coverage, collisions] {
            assert_eq!(mean(&twice, f), mean(&once, f));
        }
        assert_eq!(mean(&twice, coverage).n, 6);
        assert_eq!(done(&twice), done(&once));
        assert_eq!(done(&once), Proportion::of(3, 6));
        // Episodes apart, the interval would be narrower for nothing new.
        assert!(Mean::of(twice.iter().map(coverage)).ci95 < mean(&twice, coverage).ci95);
        // With one episode a room, the episodes themselves, bit for bit.
        assert_eq!(mean(&once, coverage), Mean::of(once.iter().map(coverage)));
    }

    #[test]
    fn a_room_whose_episodes_differ_counts_once_at_their_mean() {
        let e = [
            episode(0, 0, 2, false),
            episode(0, 1, 6, true),
            episode(1, 0, 5, true),
        ];
        let m = mean(&e, coverage);
        assert_eq!((m.n, m.mean), (2, 45.0));
        let d = done(&e);
        assert_eq!((d.n, d.p), (2, 0.75));
    }

    #[test]
    fn fewer_collisions_and_steps_are_wins() {
        let set = RoomSet {
            spec: "two".into(),
            rooms: Vec::new(),
            jobs: Vec::new(),
        };
        let cell = |agent, collisions, steps| Cell {
            agent,
            set: &set,
            episodes: (0..2)
                .map(|r| Episode {
                    collisions,
                    steps,
                    ..episode(r, 0, 5, false)
                })
                .collect(),
            curve: Vec::new(),
        };
        let p = paired(&cell("roomba", 180, 1800), &cell("frontier", 15, 300));
        // Before, fewer counted as losses.
        for metric in ["collisions", "steps"] {
            assert_eq!(p[metric]["wins"], 2, "{metric}: {p}");
            assert_eq!(p[metric]["losses"], 0, "{metric}: {p}");
        }
        assert_eq!(p["coverage_pp"]["ties"], 2, "{p}");
    }
}
