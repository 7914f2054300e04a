//! `sweep render`: a picture of one episode (SVG, PNG, animated GIF or the terminal).

mod raster;
mod svg;
mod terminal;

use crate::atomic::write_atomic;
use clap::Args;
use shared::agents::ClassicalAgent;
use shared::env::{DEFAULT_MAX_STEPS, Env};
use shared::episode::{EpisodeStats, Trace, run_episode};
use shared::generator::generate;
use shared::{Pos, Room, room_file};
use std::path::PathBuf;

#[derive(Debug, Clone, Args)]
// One room: a file or a generated one (clap says "one of" when neither is given).
#[command(group(clap::ArgGroup::new("where").required(true).args(["room", "seed"])))]
pub struct RenderArgs {
    /// The agent: random, roomba, roomba-wall or frontier.
    #[arg(long)]
    pub agent: String,
    /// A `.room` file to run in.
    #[arg(long)]
    pub room: Option<PathBuf>,
    /// Or a generated room: room `--index` of `generated:N@SEED`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Which room of `--seed`'s [default: 0].
    // No default value, so that `--index` with `--room` can be refused
    // (clap's `requires = "seed"` lets it through: tried).
    #[arg(long)]
    pub index: Option<u64>,
    /// Output file: `.svg`, `.png` or `.gif` (animated); `-` draws in the terminal.
    #[arg(long)]
    pub out: String,
    /// Step limit of the episode.
    #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
    pub max_steps: u32,
    /// Seed of the agent's randomness.
    #[arg(long, default_value_t = 0)]
    pub agent_seed: u64,
}

/// Everything a picture shows: the room, where the robot went, what it hit.
#[derive(Debug, Clone)]
pub struct Scene {
    pub title: String,
    pub room: Room,
    pub trace: Trace,
    pub stats: EpisodeStats,
    /// For each cell (row-major), the step at which it was first visited.
    pub first_visit: Vec<Option<u32>>,
}

impl Scene {
    pub fn new(title: String, room: Room, trace: Trace, stats: EpisodeStats) -> Scene {
        let mut first_visit = vec![None; room.rows() * room.cols()];
        for (t, (p, _)) in trace.poses.iter().enumerate() {
            first_visit[p.row * room.cols() + p.col].get_or_insert(t as u32);
        }
        Scene {
            title,
            room,
            trace,
            stats,
            first_visit,
        }
    }

    /// Whether `p` had been visited by step `t`.
    pub fn visited_by(&self, p: Pos, t: u32) -> bool {
        self.first_visit[p.row * self.room.cols() + p.col].is_some_and(|v| v <= t)
    }

    pub fn last_step(&self) -> u32 {
        self.trace.poses.len().saturating_sub(1) as u32
    }

    pub fn caption(&self) -> String {
        format!(
            "{}: coverage {:.1} % ({}/{}), {} collisions, {} steps{}",
            self.title,
            100.0 * self.stats.coverage(),
            self.stats.covered,
            self.stats.free,
            self.stats.collisions,
            self.stats.steps,
            if self.stats.complete {
                ", complete"
            } else {
                ""
            }
        )
    }
}

pub fn run(args: &RenderArgs) -> anyhow::Result<()> {
    // Bad flags are usage errors (exit 64), found before the episode runs.
    let usage = |why: String| anyhow::Error::from(crate::config::ConfigError::Value(why));
    let agent: ClassicalAgent = args
        .agent
        .parse()
        .map_err(|e: String| usage(format!("--agent: {e}")))?;
    if !(1..=shared::env::MAX_STEPS).contains(&args.max_steps) {
        return Err(usage(format!(
            "--max-steps: {}, not in 1..={}",
            args.max_steps,
            shared::env::MAX_STEPS
        )));
    }
    if let (Some(index), None) = (args.index, args.seed) {
        return Err(usage(format!(
            "--index {index}: picks a room of --seed, and means nothing with --room"
        )));
    }
    let path = PathBuf::from(&args.out);
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if args.out != "-" && !matches!(ext.as_deref(), Some("svg" | "png" | "gif")) {
        return Err(usage(format!(
            "{}: unknown picture format: the name must end in .svg, .png or .gif (or use --out -)",
            args.out
        )));
    }
    let index = args.index.unwrap_or(0);
    let (room, where_) = match (&args.room, args.seed) {
        (Some(path), _) => (room_file::read(path)?, path.display().to_string()),
        (None, Some(seed)) => (
            generate(seed, index).room,
            format!("generated:{seed}/{index}"),
        ),
        (None, None) => return Err(usage("give --room FILE or --seed S".into())),
    };
    let mut env = Env::new(&room, args.max_steps);
    let mut trace = Trace::default();
    let mut a = agent.build();
    let stats = run_episode(
        &mut env,
        &room,
        args.max_steps,
        a.as_mut(),
        args.agent_seed,
        Some(&mut trace),
    );
    let scene = Scene::new(format!("{agent} in {where_}"), room, trace, stats);
    if args.out == "-" {
        let drawn = terminal::draw(&scene, terminal::colour_wanted());
        // A reader that went away (`| head`) is not an error.
        return crate::stdout::write(&drawn);
    }
    let bytes = match ext.as_deref() {
        Some("svg") => svg::draw(&scene).into_bytes(),
        Some("png") => raster::png(&scene)?,
        _ => raster::gif(&scene)?,
    };
    // The error names the file.
    write_atomic(&path, &bytes)?;
    crate::stdout::line(&scene.caption())?;
    Ok(())
}
