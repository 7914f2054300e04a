//! Raster pictures of an episode: a PNG still and an animated GIF.

use super::Scene;
use shared::Pos;

const WHITE: u8 = 0;
const WALL: u8 = 1;
const COVERED: u8 = 2;
const BASE: u8 = 3;
const ROBOT: u8 = 4;
const BUMP: u8 = 5;
const PATH: u8 = 6;
const GRID: u8 = 7;

const PALETTE: [[u8; 3]; 8] = [
    [0xff, 0xff, 0xff],
    [0x3b, 0x3b, 0x3b],
    [0xb9, 0xe4, 0xc9],
    [0xf4, 0xc5, 0x42],
    [0x11, 0x11, 0x11],
    [0xd7, 0x3a, 0x49],
    [0x1f, 0x6f, 0xeb],
    [0xd8, 0xd8, 0xd8],
];

/// An indexed-colour canvas.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![WHITE; w * h],
        }
    }

    fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, colour: u8) {
        for yy in y..(y + h).min(self.h) {
            let row = yy * self.w;
            for xx in x..(x + w).min(self.w) {
                self.px[row + xx] = colour;
            }
        }
    }

    /// A line `thick` pixels wide, by stepping along its longer axis.
    fn line(
        &mut self,
        (x0, y0): (usize, usize),
        (x1, y1): (usize, usize),
        thick: usize,
        colour: u8,
    ) {
        let (dx, dy) = (x1 as isize - x0 as isize, y1 as isize - y0 as isize);
        let n = dx.abs().max(dy.abs()).max(1);
        for i in 0..=n {
            let x = x0 as isize + dx * i / n;
            let y = y0 as isize + dy * i / n;
            let half = thick as isize / 2;
            self.rect(
                (x - half).max(0) as usize,
                (y - half).max(0) as usize,
                thick,
                thick,
                colour,
            );
        }
    }

    fn rgb(&self) -> Vec<u8> {
        self.px.iter().flat_map(|&i| PALETTE[i as usize]).collect()
    }
}

fn cell_size(scene: &Scene, target: usize) -> usize {
    let side = scene.room.rows().max(scene.room.cols());
    (target / side).clamp(4, 32)
}

/// Draws the episode as it stood after step `t`.
fn frame(scene: &Scene, t: u32, cell: usize, with_path: bool) -> Canvas {
    let room = &scene.room;
    let mut c = Canvas::new(room.cols() * cell, room.rows() * cell);
    for r in 0..room.rows() {
        for col in 0..room.cols() {
            let p = Pos::new(r, col);
            let colour = if room.is_obstacle(p) {
                WALL
            } else if p == room.base() {
                BASE
            } else if scene.visited_by(p, t) {
                COVERED
            } else {
                WHITE
            };
            c.rect(col * cell, r * cell, cell, cell, colour);
            if cell >= 8 && !room.is_obstacle(p) {
                c.rect(col * cell, r * cell, cell, 1, GRID);
                c.rect(col * cell, r * cell, 1, cell, GRID);
            }
        }
    }
    let centre = |p: Pos| (p.col * cell + cell / 2, p.row * cell + cell / 2);
    let poses = &scene.trace.poses[..=(t as usize).min(scene.trace.poses.len() - 1)];
    if with_path {
        for w in poses.windows(2) {
            if w[0].0 != w[1].0 {
                c.line(centre(w[0].0), centre(w[1].0), (cell / 8).max(1), PATH);
            }
        }
    }
    let mark = (cell / 4).max(2);
    for (bumped, at) in scene.trace.bumps.iter().filter(|(_, at)| *at <= t) {
        let (from, _) = scene.trace.poses[*at as usize];
        let (x0, y0) = centre(from);
        let (x1, y1) = centre(*bumped);
        let (x, y) = ((x0 + x1) / 2, (y0 + y1) / 2);
        c.rect(
            x.saturating_sub(mark / 2),
            y.saturating_sub(mark / 2),
            mark,
            mark,
            BUMP,
        );
    }
    if let Some((p, h)) = poses.last() {
        let (x, y) = centre(*p);
        let r = (cell / 3).max(2);
        c.rect(x - r, y - r, 2 * r, 2 * r, ROBOT);
        let (dr, dc) = h.delta();
        let tip = (
            (x as isize + dc * r as isize) as usize,
            (y as isize + dr * r as isize) as usize,
        );
        c.line((x, y), tip, (cell / 8).max(1), WHITE);
    }
    c
}

/// The bounding box `(x0, y0, x1, y1)` of the pixels that differ, if any.
fn changed_box(a: &Canvas, b: &Canvas) -> Option<(usize, usize, usize, usize)> {
    let mut found: Option<(usize, usize, usize, usize)> = None;
    for y in 0..a.h {
        for x in 0..a.w {
            if a.px[y * a.w + x] != b.px[y * b.w + x] {
                let (x0, y0, x1, y1) = found.unwrap_or((x, y, x + 1, y + 1));
                found = Some((x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1)));
            }
        }
    }
    found
}

/// The final state as a PNG.
/// Most pixels a picture may have: every frame is held in memory whole.
const MAX_PIXELS: usize = 64 << 20;

/// Refuses a room too large to draw in this format at `cell` pixels a cell.
fn fits(scene: &Scene, cell: usize, format: &str, max_side: usize) -> anyhow::Result<()> {
    let (rows, cols) = (scene.room.rows(), scene.room.cols());
    let (w, h) = (cols * cell, rows * cell);
    if w > max_side || h > max_side || w * h > MAX_PIXELS {
        anyhow::bail!(
            "the room ({cols}x{rows} cells) is too large for a {format}: {w}x{h} pixels, \
             where a {format} may have at most {max_side} a side and {MAX_PIXELS} in all; \
             an .svg has no such limit"
        );
    }
    Ok(())
}

pub fn png(scene: &Scene) -> anyhow::Result<Vec<u8>> {
    let cell = cell_size(scene, 640);
    fits(scene, cell, "PNG", u32::MAX as usize)?;
    let canvas = frame(scene, scene.last_step(), cell, true);
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, canvas.w as u32, canvas.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(&canvas.rgb())?;
    }
    Ok(out)
}

/// The episode as an animated GIF: at most `FRAMES` frames, then a pause on the end.
pub fn gif(scene: &Scene) -> anyhow::Result<Vec<u8>> {
    const FRAMES: u32 = 150;
    let cell = cell_size(scene, 360);
    fits(scene, cell, "GIF", u16::MAX.into())?;
    let last = scene.last_step();
    let stride = last.div_ceil(FRAMES).max(1);
    let first = frame(scene, 0, cell, false);
    let palette: Vec<u8> = PALETTE.iter().flatten().copied().collect();
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, first.w as u16, first.h as u16, &palette)?;
        enc.set_repeat(gif::Repeat::Infinite)?;
        let mut t = 0;
        let mut prev: Option<Canvas> = None;
        loop {
            let canvas = frame(scene, t, cell, false);
            // Only the rectangle that changed since the last frame is stored.
            let (x0, y0, x1, y1) = match &prev {
                None => (0, 0, canvas.w, canvas.h),
                Some(p) => changed_box(p, &canvas).unwrap_or((0, 0, 1, 1)),
            };
            let mut px = Vec::with_capacity((x1 - x0) * (y1 - y0));
            for y in y0..y1 {
                px.extend_from_slice(&canvas.px[y * canvas.w + x0..y * canvas.w + x1]);
            }
            let mut f =
                gif::Frame::from_indexed_pixels((x1 - x0) as u16, (y1 - y0) as u16, px, None);
            f.left = x0 as u16;
            f.top = y0 as u16;
            f.delay = if t == last { 300 } else { 6 };
            enc.write_frame(&f)?;
            if t == last {
                break;
            }
            prev = Some(canvas);
            t = (t + stride).min(last);
        }
    }
    Ok(out)
}
