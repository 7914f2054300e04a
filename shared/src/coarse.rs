//! Coarse maps: the belief map around the robot pooled at larger scales, so
//! that a network sees where the unknown is beyond its 9x9 window.
//!
//! As in Jonnarth et al. (ICML 2024), each scale is a grid of blocks centred
//! on the robot and turned with the view: the first is 9x9 blocks of 3x3
//! cells (27 cells a side), the second 5x5 blocks of 9x9 (45 a side, a whole
//! generated room from anywhere in it). A block is packed in four bits:
//! how much of it is unknown (none, part, all), whether it holds a known
//! obstacle, and whether it holds a frontier cell (unknown, next to a known
//! free one). The paper's window stays the finest scale.

use crate::agents::Percept;
use crate::env::{Belief, View};
use crate::geometry::Heading;

/// The coarse maps a layout may take, finest first: (block side in cells,
/// blocks a side).
pub const SCALES: [(usize, usize); 2] = [(3, 9), (9, 5)];
/// Blocks over all scales.
pub const BLOCKS: usize = 9 * 9 + 5 * 5;
// A block is centred on a cell, and a grid on the robot's block.
const _: () = assert!(SCALES[0].0 % 2 == 1 && SCALES[1].0 % 2 == 1);
const _: () = assert!(SCALES[0].1 % 2 == 1 && SCALES[1].1 % 2 == 1);
/// Packed bytes per observation: a nibble per block, then a zero byte.
pub const BYTES: usize = BLOCKS / 2 + 1;
/// Inputs per block laid out flat: unknown level, obstacle, frontier.
pub const CHANNELS: usize = 3;

/// How far from the robot the first `maps` maps reach, in cells.
fn reach(maps: usize) -> usize {
    SCALES[..maps]
        .iter()
        .map(|&(block, side)| side / 2 * block + block / 2)
        .max()
        .unwrap_or(0)
}

/// The unknown level of a block: none of it, part, all.
const PART: u8 = 1;
const ALL: u8 = 2;
const OBSTACLE: u8 = 4;
const FRONTIER: u8 = 8;

/// Scratch space for building maps, reused across steps: the patch of the
/// belief map the maps cover, and its summed-area tables.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    cells: Vec<i8>,
    /// Unknown, obstacle and frontier cells, summed over the rectangle from
    /// the patch's corner: `(side + 1)²` each, row-major.
    sums: [Vec<u16>; 3],
}

/// The first `maps` coarse maps of what `p` knows, turned for `view`, packed
/// into `out` (zero beyond them).
pub fn build(
    p: &Percept<'_>,
    view: View,
    maps: usize,
    scratch: &mut Scratch,
    out: &mut [u8; BYTES],
) {
    out.fill(0);
    if maps == 0 {
        return;
    }
    // The square around the robot, north up, one cell wider than the maps
    // each way for the frontier test; a cell outside the map is unknown, as
    // in the window.
    let reach = reach(maps) as i64;
    let side = (2 * reach + 3) as usize;
    let pos = p.pos();
    let (r0, c0) = (pos.row as i64 - reach - 1, pos.col as i64 - reach - 1);
    scratch.cells.resize(side * side, 0);
    for (i, row) in scratch.cells.chunks_exact_mut(side).enumerate() {
        p.belief_span(r0 + i as i64, c0, row);
    }
    let cells = &scratch.cells;
    let (unknown, obstacle, free) = (Belief::Unknown as i8, Belief::Obstacle as i8, |c: i8| {
        c == Belief::Free as i8 || c == Belief::Base as i8
    });
    let w = side + 1;
    for t in &mut scratch.sums {
        t.clear();
        t.resize(w * w, 0);
    }
    let [su, so, sf] = &mut scratch.sums;
    for i in 0..side {
        for j in 0..side {
            let k = i * side + j;
            let c = cells[k];
            // Only cells inside the patch's rim are ever summed: their four
            // neighbours are all in it.
            let inner = i > 0 && j > 0 && i + 1 < side && j + 1 < side;
            let f = c == unknown
                && inner
                && (free(cells[k - side])
                    || free(cells[k + side])
                    || free(cells[k - 1])
                    || free(cells[k + 1]));
            let at = (i + 1) * w + j + 1;
            for (t, v) in [
                (&mut *su, c == unknown),
                (&mut *so, c == obstacle),
                (&mut *sf, f),
            ] {
                t[at] = u16::from(v) + t[at - 1] + t[at - w] - t[at - w - 1];
            }
        }
    }
    // Cells of the patch's rectangle [r, r + n) x [c, c + n) in table `t`.
    let rect = |t: &[u16], r: usize, c: usize, n: usize| {
        t[(r + n) * w + c + n] + t[r * w + c] - t[r * w + c + n] - t[(r + n) * w + c]
    };
    let h = match view {
        View::Egocentric => p.heading(),
        View::Allocentric => Heading::N,
    };
    let (ar, ac) = h.delta();
    let (rr, rc) = h.right().delta();
    let centre = reach + 1;
    let mut k = 0;
    for &(block, grid) in &SCALES[..maps] {
        let half_grid = (grid / 2) as i64;
        let half_block = (block / 2) as i64;
        for bi in 0..grid {
            for bj in 0..grid {
                // The block's centre, ahead-up in the view, then north-up.
                let (du, dv) = (
                    (bi as i64 - half_grid) * block as i64,
                    (bj as i64 - half_grid) * block as i64,
                );
                let r = (centre - du * (ar as i64) + dv * (rr as i64) - half_block) as usize;
                let c = (centre - du * (ac as i64) + dv * (rc as i64) - half_block) as usize;
                let n_unknown = rect(su, r, c, block);
                let mut bits = match usize::from(n_unknown) {
                    0 => 0,
                    u if u == block * block => ALL,
                    _ => PART,
                };
                if rect(so, r, c, block) > 0 {
                    bits |= OBSTACLE;
                }
                if rect(sf, r, c, block) > 0 {
                    bits |= FRONTIER;
                }
                out[k / 2] |= bits << (4 * (k % 2));
                k += 1;
            }
        }
    }
}

/// Checks packed maps: what is wrong and what was expected, if anything.
pub fn check(maps: &[u8; BYTES]) -> Result<(), (String, &'static str)> {
    if maps[BYTES - 1] != 0 {
        return Err((
            format!("{:#04x} in its last byte", maps[BYTES - 1]),
            "expected 0 there",
        ));
    }
    // A level of 3 sets bits 0 and 1 of a nibble: a branch-free scan first
    // (it vectorises; records arrive by the million), the culprit only
    // when there is one.
    let bad = maps[..BYTES - 1]
        .iter()
        .fold(0u8, |acc, &b| acc | (b & (b >> 1) & 0x11));
    if bad == 0 {
        return Ok(());
    }
    if let Some(k) = (0..BLOCKS).find(|&k| nibble(maps, k) & 3 == 3) {
        return Err((
            format!("{:#x} in block {k}", nibble(maps, k)),
            "expected an unknown level (bits 0-1) of 0, 1 or 2",
        ));
    }
    Ok(())
}

fn nibble(maps: &[u8; BYTES], k: usize) -> u8 {
    (maps[k / 2] >> (4 * (k % 2))) & 15
}

/// Lays the first `maps` maps out flat: per scale, the unknown levels (0, 1,
/// 2) of its blocks, then their obstacle flags, then their frontier flags.
/// Returns the inputs written.
pub fn write_flat(packed: &[u8; BYTES], maps: usize, out: &mut [f32]) -> usize {
    let (mut at, mut k0) = (0, 0);
    for &(_, side) in &SCALES[..maps] {
        let n = side * side;
        for j in 0..n {
            let b = nibble(packed, k0 + j);
            out[at + j] = f32::from(b & 3);
            out[at + n + j] = f32::from((b >> 2) & 1);
            out[at + 2 * n + j] = f32::from(b >> 3);
        }
        at += CHANNELS * n;
        k0 += n;
    }
    at
}

/// Inputs the first `maps` maps take laid out flat.
pub fn inputs(maps: usize) -> usize {
    SCALES[..maps].iter().map(|&(_, s)| CHANNELS * s * s).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::geometry::Action;

    /// A random action, `forward` in all but two of `n` draws, so that
    /// the robot gets around and bumps.
    fn wander(rng: &mut crate::SweepRng, n: usize) -> Action {
        match rng.index(n) {
            0 => Action::Left,
            1 => Action::Right,
            _ => Action::Forward,
        }
    }

    fn unpack(packed: &[u8; BYTES]) -> Vec<u8> {
        (0..BLOCKS).map(|k| nibble(packed, k)).collect()
    }

    #[test]
    fn a_fresh_robot_sees_unknown_all_round_and_its_own_block() {
        let room = crate::generator::generate(3, 0).room;
        let env = Env::new(&room, 100);
        let mut out = [0u8; BYTES];
        build(
            &Percept::new(&env),
            View::Egocentric,
            2,
            &mut Scratch::default(),
            &mut out,
        );
        check(&out).unwrap();
        let b = unpack(&out);
        // The centre block of each scale holds the base (known) and its
        // unknown neighbours (frontier): part unknown.
        assert_eq!(b[40], PART | FRONTIER);
        assert_eq!(b[81 + 12], PART | FRONTIER);
        // Every other block is wholly unknown.
        let whole = b.iter().filter(|&&x| x == ALL).count();
        assert_eq!(whole, BLOCKS - 2);
        let mut flat = vec![0f32; inputs(2)];
        assert_eq!(write_flat(&out, 2, &mut flat), inputs(2));
        assert_eq!(flat[40], 1.0);
        assert_eq!(flat[2 * 81 + 40], 1.0);
        assert_eq!(flat[0], 2.0);
        assert_eq!(flat[3 * 81], 2.0);
        // One map only: the second stays out, and zero.
        build(
            &Percept::new(&env),
            View::Egocentric,
            1,
            &mut Scratch::default(),
            &mut out,
        );
        assert!(out[81 / 2 + 1..].iter().all(|&x| x == 0));
    }

    /// The finest map's middle 3x3 blocks are the 9x9 window: their
    /// unknown and obstacle bits follow from `Env::window`'s cells, in
    /// either view, as the robot moves and turns.
    #[test]
    fn the_finest_middle_blocks_are_the_window() {
        let mut rng = crate::SweepRng::new(2);
        let room = crate::generator::generate(6, 1).room;
        let mut env = Env::new(&room, 500);
        let mut s = Scratch::default();
        let mut seen_obstacle = false;
        while !env.is_done() {
            for view in [View::Egocentric, View::Allocentric] {
                let mut w = [0i8; crate::env::WINDOW_CELLS];
                env.window(view, &mut w);
                let mut out = [0u8; BYTES];
                build(&Percept::new(&env), view, 1, &mut s, &mut out);
                for bi in 0..3 {
                    for bj in 0..3 {
                        let cells: Vec<i8> = (0..9)
                            .map(|k| w[(bi * 3 + k / 3) * 9 + bj * 3 + k % 3])
                            .collect();
                        let unknown = cells
                            .iter()
                            .filter(|&&c| c == Belief::Unknown as i8)
                            .count();
                        let obstacle = cells.contains(&(Belief::Obstacle as i8));
                        seen_obstacle |= obstacle;
                        let b = nibble(&out, (bi + 3) * 9 + bj + 3);
                        let level = match unknown {
                            0 => 0,
                            9 => ALL,
                            _ => PART,
                        };
                        assert_eq!(
                            (b & 3, b & OBSTACLE != 0),
                            (level, obstacle),
                            "{view:?}, t {}, block ({bi}, {bj})",
                            env.t()
                        );
                    }
                }
            }
            env.step(wander(&mut rng, 4)).unwrap();
        }
        assert!(seen_obstacle);
    }

    #[test]
    fn maps_turn_with_the_egocentric_view() {
        let room = crate::generator::generate(4, 2).room;
        let mut env = Env::new(&room, 1800);
        // Get around a little, then compare the maps facing two ways.
        for a in
            [Action::Forward; 6]
                .into_iter()
                .chain([Action::Left, Action::Forward, Action::Forward])
        {
            env.step(a).unwrap();
        }
        let (mut ego, mut allo) = ([0u8; BYTES], [0u8; BYTES]);
        let mut s = Scratch::default();
        build(&Percept::new(&env), View::Egocentric, 2, &mut s, &mut ego);
        build(&Percept::new(&env), View::Allocentric, 2, &mut s, &mut allo);
        let (ego, allo) = (unpack(&ego), unpack(&allo));
        // The egocentric map is the north-up one turned so that the heading
        // is up: block (i, j) ahead-up is the block at the same offset
        // turned by the heading.
        let h = env.heading();
        let (ar, ac) = h.delta();
        let (rr, rc) = h.right().delta();
        for (k0, side) in [(0usize, 9i64), (81, 5)] {
            let half = side / 2;
            for bi in 0..side {
                for bj in 0..side {
                    let (du, dv) = (bi - half, bj - half);
                    let r = half - du * (ar as i64) + dv * (rr as i64);
                    let c = half - du * (ac as i64) + dv * (rc as i64);
                    assert_eq!(
                        ego[k0 + (bi * side + bj) as usize],
                        allo[k0 + (r * side + c) as usize],
                        "scale at {k0}, block ({bi}, {bj}), heading {h:?}"
                    );
                }
            }
        }
    }

    /// The maps by definition, cell by cell through `Percept::belief`.
    fn naive(p: &Percept<'_>, view: View, maps: usize) -> Vec<u8> {
        let at = |r: i64, c: i64| {
            if r < 0 || c < 0 {
                Belief::Unknown
            } else {
                p.belief(crate::geometry::Pos::new(r as usize, c as usize))
            }
        };
        let h = if view == View::Egocentric {
            p.heading()
        } else {
            Heading::N
        };
        let (ar, ac) = h.delta();
        let (rr, rc) = h.right().delta();
        let (pr, pc) = (p.pos().row as i64, p.pos().col as i64);
        let mut out = Vec::new();
        for &(block, grid) in &SCALES[..maps] {
            let (hg, hb) = ((grid / 2) as i64, (block / 2) as i64);
            for bi in 0..grid as i64 {
                for bj in 0..grid as i64 {
                    let (du, dv) = ((bi - hg) * block as i64, (bj - hg) * block as i64);
                    let r = pr - du * ar as i64 + dv * rr as i64;
                    let c = pc - du * ac as i64 + dv * rc as i64;
                    let (mut unknown, mut bits) = (0, 0);
                    for dr in -hb..=hb {
                        for dc in -hb..=hb {
                            let (y, x) = (r + dr, c + dc);
                            match at(y, x) {
                                Belief::Unknown => {
                                    unknown += 1;
                                    let n = [(y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)];
                                    if n.iter().any(|&(y, x)| at(y, x).is_free()) {
                                        bits |= FRONTIER;
                                    }
                                }
                                Belief::Obstacle => bits |= OBSTACLE,
                                _ => {}
                            }
                        }
                    }
                    bits |= if unknown == 0 {
                        0
                    } else if unknown == block * block {
                        ALL
                    } else {
                        PART
                    };
                    out.push(bits);
                }
            }
        }
        out
    }

    #[test]
    fn summed_tables_give_the_maps_by_definition() {
        let mut rng = crate::SweepRng::new(9);
        let mut scratch = Scratch::default();
        for i in 0..6 {
            let room = crate::generator::generate(12, i).room;
            let mut env = Env::new(&room, 600);
            while !env.is_done() {
                for (view, maps) in [(View::Egocentric, 2), (View::Allocentric, 1)] {
                    let mut out = [0u8; BYTES];
                    build(&Percept::new(&env), view, maps, &mut scratch, &mut out);
                    let want = naive(&Percept::new(&env), view, maps);
                    assert_eq!(unpack(&out)[..want.len()], want, "room {i}, t {}", env.t());
                }
                env.step(wander(&mut rng, 5)).unwrap();
            }
        }
    }

    #[test]
    fn bad_packed_maps_are_refused() {
        let mut m = [0u8; BYTES];
        assert!(check(&m).is_ok());
        m[3] = 0x30;
        assert_eq!(check(&m).unwrap_err().0, "0x3 in block 7");
        m[3] = 0;
        m[BYTES - 1] = 1;
        assert!(check(&m).unwrap_err().0.contains("last byte"));
    }
}
