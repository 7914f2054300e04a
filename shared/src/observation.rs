//! Observation layouts: what a network is shown of the belief map, packed for
//! the wire and the replay, and laid out flat for the network.
//!
//! The paper's layout is the 9x9 window as numbers plus the time. The options
//! add to it without widening the packed form much (a transition stays a
//! small fixed-size record): one-hot channels and the frontier channel are
//! derived from the window when it is laid out flat; the bump flag and the
//! search hint travel as extra bytes, the coarse maps as a nibble a block.

use crate::agents::probe_model::{self, Model};
use crate::agents::{Agent, Frontier, Percept};
use crate::coarse;
use crate::env::{Belief, View, WINDOW, WINDOW_CELLS};
use crate::geometry::Action;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Extra packed bytes per observation: bump flag, hint action (-1: none),
/// hint distance (steps, at most 127), reserved (0).
pub const EXTRA: usize = 4;
/// The window cell straight ahead of the robot in the egocentric view.
pub const AHEAD: usize = (WINDOW / 2 - 1) * WINDOW + WINDOW / 2;
/// Hint distances are shown divided by this (a typical trip is 1 to 30 steps).
const HINT_SCALE: f32 = 32.0;

/// How the window's cells are shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cells {
    /// One input per cell, its belief as a number (the paper: -1 unknown,
    /// 0 free, 1 obstacle, 2 base).
    #[default]
    Codes,
    /// Three 0/1 channels per cell: unknown, obstacle, known free.
    Split,
}

/// Which search hint the observation carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Hint {
    #[default]
    None,
    /// The first action of the shortest turn-aware path to the nearest
    /// unknown cell next to a known-free one, and its length.
    Nearest,
    /// The same towards the probe the `frontier` planner would take (nearest
    /// weighted by how likely the cell is free).
    Planner,
}

/// The options beyond the paper's window and time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Features {
    pub cells: Cells,
    /// A channel marking the window's frontier cells (unknown, next to a
    /// known-free cell).
    pub frontier: bool,
    /// Whether the last action bumped.
    pub bump: bool,
    pub hint: Hint,
    /// Never drive `forward` into a known obstacle: acting and bootstrapping
    /// both leave it out (egocentric view only, where the cell ahead is in
    /// the window).
    pub mask_blocked: bool,
    /// Coarse maps beside the window (0 to 2, [`crate::coarse`]): 9x9
    /// blocks of 3x3 cells, then 5x5 blocks of 9x9.
    pub coarse_maps: u8,
}

/// How observations are laid out for a network; a network only makes sense
/// with the layout it was trained on, so the layout travels in its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ObsLayout {
    pub view: View,
    pub features: Features,
}

/// One observation, packed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedObs {
    pub window: [i8; WINDOW_CELLS],
    /// The coarse maps, a nibble a block (zero without them).
    pub maps: [u8; coarse::BYTES],
    pub extra: [i8; EXTRA],
    pub time: f32,
}

/// Bytes of a packed window: four cells a byte, two bits each (the belief
/// plus one: 0 unknown, 1 free, 2 obstacle, 3 base), the last byte's six
/// high bits zero.
pub const WINDOW_BYTES: usize = WINDOW_CELLS.div_ceil(4);

/// The window's cells, two bits each.
pub fn pack_window(w: &[i8; WINDOW_CELLS]) -> [u8; WINDOW_BYTES] {
    let mut out = [0u8; WINDOW_BYTES];
    for (k, &c) in w.iter().enumerate() {
        debug_assert!((-1..=2).contains(&c), "cell {k} is {c}");
        out[k / 4] |= (c.wrapping_add(1) as u8 & 3) << (2 * (k % 4));
    }
    out
}

/// The window [`pack_window`] packed.
pub fn unpack_window(b: &[u8; WINDOW_BYTES]) -> [i8; WINDOW_CELLS] {
    std::array::from_fn(|k| ((b[k / 4] >> (2 * (k % 4))) & 3) as i8 - 1)
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    #[error("unknown observation layout {0:#x}")]
    Code(u32),
    #[error("observation layout {name:?}: {why}")]
    Name { name: String, why: String },
}

impl ObsLayout {
    /// The paper's layout: the window as numbers, then the time.
    pub const fn paper(view: View) -> ObsLayout {
        ObsLayout {
            view,
            features: Features {
                cells: Cells::Codes,
                frontier: false,
                bump: false,
                hint: Hint::None,
                mask_blocked: false,
                coarse_maps: 0,
            },
        }
    }

    pub fn is_paper(&self) -> bool {
        self.features == Features::default()
    }

    /// Whether the options fit together.
    pub fn check(&self) -> Result<(), LayoutError> {
        if self.features.mask_blocked && self.view != View::Egocentric {
            return Err(LayoutError::Name {
                name: self.name(),
                why:
                    "mask_blocked needs the egocentric view (the cell ahead must be in the window)"
                        .into(),
            });
        }
        if usize::from(self.features.coarse_maps) > coarse::SCALES.len() {
            return Err(LayoutError::Name {
                name: self.name(),
                why: format!("at most {} coarse maps", coarse::SCALES.len()),
            });
        }
        Ok(())
    }

    /// The header's number: 1 and 2 are the paper's layouts (egocentric,
    /// allocentric); options set bits 8 and up.
    pub fn code(&self) -> u32 {
        let f = &self.features;
        let view = match self.view {
            View::Egocentric => 1,
            View::Allocentric => 2,
        };
        let hint = match f.hint {
            Hint::None => 0,
            Hint::Nearest => 1,
            Hint::Planner => 2,
        };
        view | u32::from(f.cells == Cells::Split) << 8
            | u32::from(f.frontier) << 9
            | u32::from(f.bump) << 10
            | hint << 11
            | u32::from(f.mask_blocked) << 13
            | u32::from(f.coarse_maps) << 14
    }

    pub fn from_code(code: u32) -> Result<ObsLayout, LayoutError> {
        let view = match code & 0xff {
            1 => View::Egocentric,
            2 => View::Allocentric,
            _ => return Err(LayoutError::Code(code)),
        };
        let hint = match (code >> 11) & 3 {
            0 => Hint::None,
            1 => Hint::Nearest,
            2 => Hint::Planner,
            _ => return Err(LayoutError::Code(code)),
        };
        if code >> 16 != 0 {
            return Err(LayoutError::Code(code));
        }
        let layout = ObsLayout {
            view,
            features: Features {
                cells: if code & 1 << 8 != 0 {
                    Cells::Split
                } else {
                    Cells::Codes
                },
                frontier: code & 1 << 9 != 0,
                bump: code & 1 << 10 != 0,
                hint,
                mask_blocked: code & 1 << 13 != 0,
                coarse_maps: ((code >> 14) & 3) as u8,
            },
        };
        layout.check().map_err(|_| LayoutError::Code(code))?;
        Ok(layout)
    }

    /// Inputs whose values are all in {-1, 0, 1, 2}, laid out first (the
    /// inference kernel may fuse their products exactly).
    pub fn exact_inputs(&self) -> usize {
        let f = &self.features;
        let cells = match f.cells {
            Cells::Codes => WINDOW_CELLS,
            Cells::Split => 3 * WINDOW_CELLS,
        };
        cells
            + if f.frontier { WINDOW_CELLS } else { 0 }
            + coarse::inputs(usize::from(f.coarse_maps))
            + usize::from(f.bump)
            + if f.hint == Hint::None { 0 } else { 3 }
    }

    /// Length of the flat observation: the exact inputs, then the hint
    /// distance (with a hint) and the time.
    pub fn inputs(&self) -> usize {
        self.exact_inputs() + usize::from(self.features.hint != Hint::None) + 1
    }

    /// Lays out `obs` flat into `out[..self.inputs()]`.
    pub fn write_flat(&self, obs: &PackedObs, out: &mut [f32]) {
        let f = &self.features;
        let out = &mut out[..self.inputs()];
        let w = &obs.window;
        let mut at = 0;
        match f.cells {
            Cells::Codes => {
                for (o, &c) in out[..WINDOW_CELLS].iter_mut().zip(w) {
                    *o = f32::from(c);
                }
                at += WINDOW_CELLS;
            }
            Cells::Split => {
                let (unknown, rest) = out[..3 * WINDOW_CELLS].split_at_mut(WINDOW_CELLS);
                let (obstacle, free) = rest.split_at_mut(WINDOW_CELLS);
                for (i, &c) in w.iter().enumerate() {
                    unknown[i] = f32::from(u8::from(c == Belief::Unknown as i8));
                    obstacle[i] = f32::from(u8::from(c == Belief::Obstacle as i8));
                    free[i] = f32::from(u8::from(is_free(c)));
                }
                at += 3 * WINDOW_CELLS;
            }
        }
        if f.frontier {
            for (i, o) in out[at..at + WINDOW_CELLS].iter_mut().enumerate() {
                *o = f32::from(u8::from(is_frontier(w, i)));
            }
            at += WINDOW_CELLS;
        }
        at += coarse::write_flat(&obs.maps, usize::from(f.coarse_maps), &mut out[at..]);
        if f.bump {
            out[at] = f32::from(obs.extra[0]);
            at += 1;
        }
        if f.hint != Hint::None {
            let hint = &mut out[at..at + 3];
            hint.fill(0.0);
            if let Ok(a) = usize::try_from(obs.extra[1]) {
                hint[a] = 1.0;
            }
            out[at + 3] = f32::from(obs.extra[2]) / HINT_SCALE;
            at += 4;
        }
        out[at] = obs.time;
    }

    /// The layout's name: the view, then `+option` for each option taken
    /// (`egocentric+split+frontier+bump+hint=planner+mask`).
    pub fn name(&self) -> String {
        let f = &self.features;
        let mut s = self.view.name().to_string();
        if f.cells == Cells::Split {
            s.push_str("+split");
        }
        if f.frontier {
            s.push_str("+frontier");
        }
        if f.bump {
            s.push_str("+bump");
        }
        match f.hint {
            Hint::None => {}
            Hint::Nearest => s.push_str("+hint=nearest"),
            Hint::Planner => s.push_str("+hint=planner"),
        }
        if f.mask_blocked {
            s.push_str("+mask");
        }
        if f.coarse_maps > 0 {
            s.push_str(&format!("+coarse={}", f.coarse_maps));
        }
        s
    }
}

fn is_free(c: i8) -> bool {
    c == Belief::Free as i8 || c == Belief::Base as i8
}

/// An unknown cell of the window with a known-free neighbour in it.
fn is_frontier(w: &[i8; WINDOW_CELLS], i: usize) -> bool {
    if w[i] != Belief::Unknown as i8 {
        return false;
    }
    let (r, c) = (i / WINDOW, i % WINDOW);
    (r > 0 && is_free(w[i - WINDOW]))
        || (r + 1 < WINDOW && is_free(w[i + WINDOW]))
        || (c > 0 && is_free(w[i - 1]))
        || (c + 1 < WINDOW && is_free(w[i + 1]))
}

impl fmt::Display for ObsLayout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for ObsLayout {
    type Err = LayoutError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |why: String| LayoutError::Name {
            name: s.to_string(),
            why,
        };
        let mut parts = s.split('+');
        let view = parts
            .next()
            .unwrap_or_default()
            .parse::<View>()
            .map_err(|e| bad(e.to_string()))?;
        let mut layout = ObsLayout::paper(view);
        let f = &mut layout.features;
        // Each option once: `hint=nearest+hint=planner` would otherwise
        // mean whichever came last, and one layout would have many names.
        let mut seen: Vec<&str> = Vec::new();
        for part in parts {
            let option = part.split('=').next().unwrap_or(part);
            if seen.contains(&option) {
                return Err(bad(format!("{option:?} is given twice")));
            }
            seen.push(option);
            match part {
                "split" => f.cells = Cells::Split,
                "frontier" => f.frontier = true,
                "bump" => f.bump = true,
                "hint=nearest" => f.hint = Hint::Nearest,
                "hint=planner" => f.hint = Hint::Planner,
                "mask" => f.mask_blocked = true,
                "coarse=1" => f.coarse_maps = 1,
                "coarse=2" => f.coarse_maps = 2,
                other => {
                    return Err(bad(format!(
                        "unknown option {other:?}: expected split, frontier, bump, \
                         hint=nearest, hint=planner, mask, coarse=1 or coarse=2"
                    )));
                }
            }
        }
        layout.check()?;
        Ok(layout)
    }
}

/// Builds a layout's observations along an episode: the search hint needs a
/// planner that follows the robot, so an observer is per episode, like an
/// agent. The paper's layout needs no state at all.
#[derive(Debug, Clone)]
pub struct Observer {
    layout: ObsLayout,
    planner: Option<Box<Frontier>>,
    scratch: coarse::Scratch,
}

impl Observer {
    pub fn new(layout: ObsLayout) -> Observer {
        let planner = match layout.features.hint {
            Hint::None => None,
            Hint::Planner => Some(Box::default()),
            // All probes equally likely free: the score is the distance.
            Hint::Nearest => Some(Box::new(Frontier::with_model(Model::new(
                &[0.0; probe_model::PARAMS],
            )))),
        };
        Observer {
            layout,
            planner,
            scratch: coarse::Scratch::default(),
        }
    }

    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }

    /// Starts an episode.
    pub fn begin(&mut self, p: &Percept<'_>) {
        if let Some(planner) = self.planner.as_mut() {
            planner.begin(p, 0);
        }
    }

    /// The observation now.
    pub fn observe(&mut self, p: &Percept<'_>) -> PackedObs {
        let mut window = [0i8; WINDOW_CELLS];
        p.window(self.layout.view, &mut window);
        let mut extra = [0i8; EXTRA];
        if self.layout.features.bump {
            extra[0] = i8::from(p.bumped());
        }
        if let Some(planner) = self.planner.as_mut() {
            match planner.peek(p) {
                Some((a, steps)) => {
                    extra[1] = a.index() as i8;
                    extra[2] = steps.min(127) as i8;
                }
                None => extra[1] = -1,
            }
        }
        let mut maps = [0u8; coarse::BYTES];
        coarse::build(
            p,
            self.layout.view,
            usize::from(self.layout.features.coarse_maps),
            &mut self.scratch,
            &mut maps,
        );
        PackedObs {
            window,
            maps,
            extra,
            time: p.time_input(),
        }
    }

    /// Tells the observer which action was taken (the hint's plan holds
    /// only while the robot follows it).
    pub fn taken(&mut self, a: Action) {
        if let Some(planner) = self.planner.as_mut() {
            planner.follow(a);
        }
    }
}

/// Whether `forward` is masked in `obs` under `layout`: the cell ahead is a
/// known obstacle.
pub fn forward_blocked(layout: &ObsLayout, obs: &PackedObs) -> bool {
    layout.features.mask_blocked && obs.window[AHEAD] == Belief::Obstacle as i8
}

/// The best action by `q` among those allowed (`forward` left out when
/// `blocked`); ties to the lowest index.
pub fn choose(q: &[f32], blocked: bool) -> usize {
    if blocked {
        if q[2] > q[1] { 2 } else { 1 }
    } else {
        crate::model::argmax(q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::generator::generate;

    fn all_layouts() -> Vec<ObsLayout> {
        let mut out = Vec::new();
        for view in [View::Egocentric, View::Allocentric] {
            for cells in [Cells::Codes, Cells::Split] {
                for bits in 0..24u32 {
                    for hint in [Hint::None, Hint::Nearest, Hint::Planner] {
                        let l = ObsLayout {
                            view,
                            features: Features {
                                cells,
                                frontier: bits & 1 != 0,
                                bump: bits & 2 != 0,
                                hint,
                                mask_blocked: bits & 4 != 0,
                                coarse_maps: (bits / 8) as u8,
                            },
                        };
                        if l.check().is_ok() {
                            out.push(l);
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn codes_and_names_round_trip() {
        let layouts = all_layouts();
        assert_eq!(layouts.len(), 3 * (2 * 2 * 8 * 3 - 2 * 4 * 3));
        for l in &layouts {
            assert_eq!(ObsLayout::from_code(l.code()), Ok(*l));
            assert_eq!(l.name().parse::<ObsLayout>(), Ok(*l));
        }
        assert_eq!(ObsLayout::paper(View::Egocentric).code(), 1);
        assert_eq!(ObsLayout::paper(View::Allocentric).code(), 2);
        assert!(ObsLayout::from_code(3).is_err());
        assert!(ObsLayout::from_code(3 << 14 | 1).is_err());
        assert!(ObsLayout::from_code(1 << 16 | 1).is_err());
        assert!("allocentric+mask".parse::<ObsLayout>().is_err());
        let e = "egocentric+wide".parse::<ObsLayout>().unwrap_err();
        assert!(e.to_string().contains("\"wide\""), "{e}");
        for (name, option) in [
            ("egocentric+hint=nearest+hint=planner", "hint"),
            ("egocentric+split+coarse=1+coarse=2", "coarse"),
            ("egocentric+split+split", "split"),
        ] {
            let e = name.parse::<ObsLayout>().unwrap_err().to_string();
            assert!(e.contains(&format!("{option:?} is given twice")), "{e}");
        }
    }

    #[test]
    fn the_paper_layout_is_the_envs_observation() {
        let room = generate(3, 1).room;
        let mut env = Env::new(&room, 1800);
        let layout = ObsLayout::paper(View::Egocentric);
        let mut o = Observer::new(layout);
        o.begin(&Percept::new(&env));
        for a in [Action::Forward, Action::Left, Action::Forward] {
            env.step(a).unwrap();
            let packed = o.observe(&Percept::new(&env));
            let mut flat = vec![0f32; layout.inputs()];
            layout.write_flat(&packed, &mut flat);
            let mut want = vec![0f32; crate::env::OBS_LEN];
            env.observe(View::Egocentric, &mut want);
            assert_eq!(flat, want);
            assert_eq!(packed.extra, [0; EXTRA]);
        }
    }

    #[test]
    fn following_the_planner_hint_is_the_frontier_planner() {
        let layout: ObsLayout = "egocentric+split+frontier+bump+hint=planner+mask"
            .parse()
            .unwrap();
        for i in 0..20 {
            let room = generate(5, i).room;
            let (mut a, mut b) = (Env::new(&room, 1800), Env::new(&room, 1800));
            let mut planner = Frontier::default();
            planner.begin(&Percept::new(&a), 0);
            let mut o = Observer::new(layout);
            o.begin(&Percept::new(&b));
            let mut flat = vec![0f32; layout.inputs()];
            while !a.is_done() {
                a.step(planner.act(&Percept::new(&a))).unwrap();
                let packed = o.observe(&Percept::new(&b));
                layout.write_flat(&packed, &mut flat);
                let hint = &flat[layout.exact_inputs() - 3..layout.exact_inputs()];
                let act = Action::from_index(crate::model::argmax(hint)).unwrap();
                assert!(!forward_blocked(&layout, &packed) || act != Action::Forward);
                o.taken(act);
                b.step(act).unwrap();
            }
            assert!(b.is_done());
            assert_eq!(
                (a.t(), a.collisions(), a.status()),
                (b.t(), b.collisions(), b.status()),
                "room {i}"
            );
        }
    }

    /// A real robot's observations (a `Drive` session) are rebuilt from its
    /// reports alone: for layouts with a hint and coarse maps, at every
    /// step, exactly the simulator's, while the tracker's frame grows and
    /// moves under the planner.
    #[test]
    fn a_tracked_robot_observes_what_the_simulator_shows() {
        use crate::tracker::{Outcome, Tracker};
        let mut rng = crate::SweepRng::new(3);
        for (k, layout) in [
            "egocentric+split+frontier+bump+hint=planner+mask+coarse=2",
            "allocentric+bump+hint=nearest+coarse=2",
        ]
        .iter()
        .enumerate()
        {
            let layout: ObsLayout = layout.parse().unwrap();
            for i in 0..25 {
                let room = generate(7 + k as u64, i).room;
                let mut env = Env::new(&room, 1800);
                let mut tracker =
                    Tracker::new(room.heading(), 1800, Some(room.free_cells() as u32));
                let (mut sim, mut robot) = (Observer::new(layout), Observer::new(layout));
                sim.begin(&Percept::new(&env));
                robot.begin(&Percept::tracked(&tracker));
                let mut flat = vec![0f32; layout.inputs()];
                while !env.is_done() {
                    let want = sim.observe(&Percept::new(&env));
                    let got = robot.observe(&Percept::tracked(&tracker));
                    assert_eq!(got, want, "room {i}, t = {}", env.t());
                    layout.write_flat(&got, &mut flat);
                    // The hint, mostly; now and then something else, so
                    // that the plan is dropped and made again.
                    let hint = &flat[layout.exact_inputs() - 3..layout.exact_inputs()];
                    let a = if rng.index(8) == 0 {
                        Action::from_index(rng.index(3)).unwrap()
                    } else {
                        Action::from_index(crate::model::argmax(hint)).unwrap()
                    };
                    sim.taken(a);
                    robot.taken(a);
                    let r = env.step(a).unwrap();
                    tracker.apply(a, Outcome::of(a, &r)).unwrap();
                }
                assert_eq!(tracker.status(), env.status(), "room {i}");
            }
        }
    }

    #[test]
    fn split_and_frontier_channels_mark_the_right_cells() {
        let layout: ObsLayout = "egocentric+split+frontier".parse().unwrap();
        let mut window = [Belief::Unknown as i8; WINDOW_CELLS];
        let centre = WINDOW_CELLS / 2;
        window[centre] = Belief::Base as i8;
        window[AHEAD] = Belief::Obstacle as i8;
        let obs = PackedObs {
            window,
            maps: [0; coarse::BYTES],
            extra: [0; EXTRA],
            time: 0.5,
        };
        let mut flat = vec![0f32; layout.inputs()];
        layout.write_flat(&obs, &mut flat);
        assert_eq!(flat.len(), 4 * WINDOW_CELLS + 1);
        let channel = |k: usize| &flat[k * WINDOW_CELLS..(k + 1) * WINDOW_CELLS];
        assert_eq!(channel(0).iter().sum::<f32>(), 79.0);
        assert_eq!(channel(1)[AHEAD], 1.0);
        assert_eq!(channel(2)[centre], 1.0);
        // The base's unknown neighbours: left, right and behind.
        let frontier: Vec<usize> = (0..WINDOW_CELLS)
            .filter(|&i| channel(3)[i] == 1.0)
            .collect();
        assert_eq!(frontier, vec![centre - 1, centre + 1, centre + WINDOW]);
        assert_eq!(flat[4 * WINDOW_CELLS], 0.5);
    }

    #[test]
    fn masked_choice_never_picks_forward() {
        assert_eq!(choose(&[5.0, 1.0, 2.0], true), 2);
        assert_eq!(choose(&[5.0, 1.0, 1.0], true), 1);
        assert_eq!(choose(&[5.0, 1.0, 2.0], false), 0);
    }
}
