//! The campaign's outputs: `results.csv` (one row per episode),
//! `summary.json` and `report.md` (the paper's table with 95 % intervals, a
//! breakdown by room size, paired comparisons), and the plots.

use super::journal::Episode;
use super::spec::Report;
use super::stats::{Mean, Paired, Proportion};
use super::{Finished, RoomSet};
use crate::atomic::write_atomic;
use crate::report::csv_field;
use serde_json::json;
use std::fmt::Write;
use std::path::Path;

/// One agent on one room set: its episodes in job order, and its mean
/// coverage curve.
#[derive(Debug)]
pub struct Cell<'a> {
    pub agent: &'a str,
    pub set: &'a RoomSet,
    pub episodes: Vec<Episode>,
    /// Mean coverage in percent at steps 0, every, 2 every, …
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

fn cell_json(c: &Cell<'_>) -> serde_json::Value {
    let e = &c.episodes;
    let by_size: Vec<_> = SIZES
        .iter()
        .filter_map(|&s| {
            let sub: Vec<&Episode> = e.iter().filter(|x| size_class(c.set, x.room) == s).collect();
            (!sub.is_empty()).then(|| {
                json!({
                    "size": s,
                    "episodes": sub.len(),
                    "coverage_percent": Mean::of(sub.iter().map(|x| coverage(x))),
                    "collisions": Mean::of(sub.iter().map(|x| f64::from(x.collisions))),
                    "complete": Proportion::of(sub.iter().filter(|x| x.complete).count(), sub.len()),
                })
            })
        })
        .collect();
    json!({
        "agent": c.agent,
        "rooms": c.set.spec,
        "episodes": e.len(),
        "coverage_percent": Mean::of(e.iter().map(coverage)),
        "collisions": Mean::of(e.iter().map(|x| f64::from(x.collisions))),
        "steps": Mean::of(e.iter().map(|x| f64::from(x.steps))),
        "complete": Proportion::of(e.iter().filter(|x| x.complete).count(), e.len()),
        "by_size": by_size,
    })
}

/// Each agent against the first (the baseline) on the same episodes.
fn paired(base: &Cell<'_>, c: &Cell<'_>) -> serde_json::Value {
    let get =
        |cell: &Cell<'_>, f: fn(&Episode) -> f64| cell.episodes.iter().map(f).collect::<Vec<_>>();
    json!({
        "rooms": c.set.spec,
        "baseline": base.agent,
        "agent": c.agent,
        "coverage_pp": Paired::of(&get(base, coverage), &get(c, coverage)),
        "collisions": Paired::of(&get(base, |e| f64::from(e.collisions)), &get(c, |e| f64::from(e.collisions))),
        "steps": Paired::of(&get(base, |e| f64::from(e.steps)), &get(c, |e| f64::from(e.steps))),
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
        "{} agents × {} room sets, {} episodes per room, at most {} steps; agent seed {}. \
         Every agent ran on the same rooms with the same seeds. ± is the half-width of the 95 % \
         confidence interval (Student's t; Wilson for % complete).\n",
        f.agents.len(),
        f.sets.len(),
        f.campaign.episodes_per_room,
        f.campaign.max_steps,
        f.campaign.seed
    );
    let _ = writeln!(
        md,
        "- git commit `{}`, sweep {}\n- machine: {}, {} cores ({} threads used)\n- wall time {:.1} s over {} run(s)\n",
        m["git_commit"].as_str().unwrap_or("unknown"),
        m["sweep_version"].as_str().unwrap_or(""),
        m["cpu"].as_str().unwrap_or(""),
        m["cores"],
        m["threads"],
        m["wall_s"].as_f64().unwrap_or(0.0),
        m["runs"]
    );
    for set in f.sets {
        let here: Vec<&Cell<'_>> = cells.iter().filter(|c| std::ptr::eq(c.set, set)).collect();
        let _ = writeln!(md, "## Rooms `{}` ({} rooms)\n", set.spec, set.rooms.len());
        let _ = writeln!(
            md,
            "| agent | episodes | coverage % | collisions | steps | % complete |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for c in &here {
            let e = &c.episodes;
            let done = Proportion::of(e.iter().filter(|x| x.complete).count(), e.len());
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {:.1} ({:.1}–{:.1}) |",
                c.agent,
                e.len(),
                pm(&Mean::of(e.iter().map(coverage)), 2),
                pm(&Mean::of(e.iter().map(|x| f64::from(x.collisions))), 1),
                pm(&Mean::of(e.iter().map(|x| f64::from(x.steps))), 0),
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
                    let m = Mean::of(sub.map(coverage));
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
                "\nPaired against `{}` (the same episodes; Δ = agent − baseline; \
                 coverage wins / ties / losses):\n",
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
            "meta": f.meta,
            "cells": cells.iter().map(cell_json).collect::<Vec<_>>(),
            "paired": paired_rows,
            "curves": cells.iter().map(|c| json!({
                "agent": c.agent,
                "rooms": c.set.spec,
                "every": f.campaign.curve_every,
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
