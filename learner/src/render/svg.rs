//! SVG still of an episode: cells, coverage, the path, the bumps.

use super::Scene;
use std::fmt::Write;

const CELL: usize = 24;
const CAPTION: usize = 28;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

pub fn draw(scene: &Scene) -> String {
    let room = &scene.room;
    let (w, h) = (room.cols() * CELL, room.rows() * CELL + CAPTION);
    let last = scene.last_step();
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif">"#
    );
    let _ = writeln!(s, "<title>{}</title>", esc(&scene.caption()));
    let _ = writeln!(
        s,
        r##"<defs><pattern id="grid" width="{CELL}" height="{CELL}" patternUnits="userSpaceOnUse"><path d="M {CELL} 0 L 0 0 0 {CELL}" fill="none" stroke="#d0d0d0" stroke-width="1"/></pattern></defs>"##
    );
    let _ = writeln!(s, r##"<rect width="{w}" height="{h}" fill="#ffffff"/>"##);
    // One rectangle a run of like cells in a row, and none for the white
    // ones: a large room's picture grows with its shapes, not its area.
    let fill = |p: shared::Pos| {
        if room.is_obstacle(p) {
            Some("#3b3b3b")
        } else if p == room.base() {
            Some("#f4c542")
        } else if scene.visited_by(p, last) {
            Some("#b9e4c9")
        } else {
            None
        }
    };
    for r in 0..room.rows() {
        let mut c = 0;
        while c < room.cols() {
            let colour = fill(shared::Pos::new(r, c));
            let start = c;
            c += 1;
            while c < room.cols() && fill(shared::Pos::new(r, c)) == colour {
                c += 1;
            }
            if let Some(colour) = colour {
                let _ = writeln!(
                    s,
                    r##"<rect x="{}" y="{}" width="{}" height="{CELL}" fill="{colour}"/>"##,
                    start * CELL,
                    r * CELL,
                    (c - start) * CELL
                );
            }
        }
    }
    let (rw, rh) = (room.cols() * CELL, room.rows() * CELL);
    let _ = writeln!(
        s,
        r##"<rect width="{rw}" height="{rh}" fill="url(#grid)" stroke="#d0d0d0" stroke-width="1"/>"##
    );
    let centre = |p: shared::Pos| (p.col * CELL + CELL / 2, p.row * CELL + CELL / 2);
    let mut points = String::new();
    let mut prev = None;
    for (p, _) in &scene.trace.poses {
        if prev != Some(*p) {
            let (x, y) = centre(*p);
            let _ = write!(points, "{x},{y} ");
            prev = Some(*p);
        }
    }
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#1f6feb" stroke-width="2" stroke-opacity="0.6" stroke-linejoin="round"/>"##,
        points.trim_end()
    );
    for (cell, t) in &scene.trace.bumps {
        let (from, _) = scene.trace.poses[*t as usize];
        let (x0, y0) = centre(from);
        let (x1, y1) = centre(*cell);
        let (x, y) = ((x0 + x1) / 2, (y0 + y1) / 2);
        let _ = writeln!(
            s,
            r##"<circle cx="{x}" cy="{y}" r="3" fill="#d73a49"><title>bump at step {t}</title></circle>"##
        );
    }
    if let Some((p, heading)) = scene.trace.poses.last() {
        let (x, y) = centre(*p);
        let (dr, dc) = heading.delta();
        let (tx, ty) = (x as isize + dc * 8, y as isize + dr * 8);
        let _ = writeln!(
            s,
            r##"<circle cx="{x}" cy="{y}" r="6" fill="#111111"/><line x1="{x}" y1="{y}" x2="{tx}" y2="{ty}" stroke="#ffffff" stroke-width="2"/>"##
        );
    }
    let _ = writeln!(
        s,
        r##"<text x="6" y="{}" font-size="13" fill="#111111">{}</text>"##,
        room.rows() * CELL + 19,
        esc(&scene.caption())
    );
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::agents::ClassicalAgent;
    use shared::episode::{Trace, run_episode};
    use shared::{Env, Heading, Pos, Room};

    /// A `side` x `side` room with one wall across part of it.
    fn scene(side: usize) -> Scene {
        let obstacle = (0..side * side)
            .map(|i| {
                let (r, c) = (i / side, i % side);
                r == 0 || c == 0 || r == side - 1 || c == side - 1 || (r == side / 2 && c > 3)
            })
            .collect();
        let room = Room::new(side, side, obstacle, Pos::new(1, 1), Heading::E).unwrap();
        let mut env = Env::new(&room, 1800);
        let mut trace = Trace::default();
        let mut agent = ClassicalAgent::Frontier.build();
        let stats = run_episode(&mut env, &room, 1800, agent.as_mut(), 0, Some(&mut trace));
        Scene::new("t".into(), room, trace, stats)
    }

    /// The cells each run's rectangle paints, by colour.
    fn painted(svg: &str, cols: usize, rows: usize) -> Vec<Option<String>> {
        let mut cells = vec![None; rows * cols];
        let attr = |tag: &str, name: &str| -> Option<String> {
            let at = tag.find(&format!(" {name}=\""))? + name.len() + 3;
            Some(tag[at..].split('"').next()?.to_string())
        };
        for tag in svg.split("<rect").skip(1) {
            let tag = tag.split('>').next().unwrap();
            let (Some(x), Some(y), Some(w)) = (attr(tag, "x"), attr(tag, "y"), attr(tag, "width"))
            else {
                continue;
            };
            let (x, y, w): (usize, usize, usize) =
                (x.parse().unwrap(), y.parse().unwrap(), w.parse().unwrap());
            let (r, c0) = (y / CELL, x / CELL);
            for c in c0..c0 + w / CELL {
                assert!(cells[r * cols + c].is_none(), "({r},{c}) painted twice");
                cells[r * cols + c] = attr(tag, "fill");
            }
        }
        cells
    }

    #[test]
    fn runs_of_like_cells_are_one_rectangle_and_white_ones_none() {
        let side = 300;
        let s = scene(side);
        let svg = draw(&s);
        let want: Vec<Option<String>> = (0..side * side)
            .map(|i| {
                let p = Pos::new(i / side, i % side);
                if s.room.is_obstacle(p) {
                    Some("#3b3b3b".into())
                } else if p == s.room.base() {
                    Some("#f4c542".into())
                } else if s.visited_by(p, s.last_step()) {
                    Some("#b9e4c9".into())
                } else {
                    None
                }
            })
            .collect();
        assert_eq!(painted(&svg, side, side), want);
        // A rectangle a cell would be 90 000 of them, over 6 MB.
        assert!(svg.len() < 200_000, "{} bytes", svg.len());
    }
}
