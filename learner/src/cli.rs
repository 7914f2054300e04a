//! The `sweep` command line: parsing, logging, dispatch and exit codes.

use crate::agent_spec::AgentSpecError;
use crate::config::ConfigError;
use crate::eval::{self, EvalArgs};
use crate::render::{self, RenderArgs};
use crate::room_cmd::{self, RoomArgs};
use clap::{Parser, Subcommand};
use shared::room_set::RoomSetError;
use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

/// Train and evaluate robot-vacuum agents that cover rooms they have never seen.
#[derive(Debug, Parser)]
#[command(name = "sweep", version)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train the paper's DQN on generated rooms.
    Train(crate::train::TrainArgs),
    /// Evaluate an agent on a set of rooms and print the paper's metrics.
    Eval(EvalArgs),
    /// Print or write a generated room.
    Room(RoomArgs),
    /// Draw one episode: SVG, PNG, animated GIF, or the terminal.
    Render(RenderArgs),
    /// Draw a training run's figures (coverage, collisions, ε, loss) as SVG.
    Plot(crate::plot::PlotArgs),
    /// Run the learner alone, for actors started elsewhere (`sweep actor`).
    Learner(crate::train::LearnerArgs),
    /// Run one actor process for a learner.
    Actor(actor::ActorArgs),
    /// Print a learner's counters, per actor, live.
    Status(crate::status::StatusArgs),
    /// Answer policy queries (Act, ActBatch, Drive) over gRPC for a checkpoint.
    Serve(crate::serve::command::ServeArgs),
    /// Run a benchmark campaign: agents × room sets (after training, if asked) → tables and plots.
    Campaign(crate::campaign::CampaignArgs),
    /// Measure the project's performance figures on this machine, as one table.
    BenchSuite(crate::perf::SuiteArgs),
    /// Measure a Policy server: calls/s and latency percentiles from concurrent clients.
    LoadTest(crate::load::LoadArgs),
}

/// Exit status for bad configuration or arguments (sysexits' EX_USAGE).
pub const EXIT_USAGE: u8 = 64;
/// Exit status for malformed input data, such as a `.room` file (EX_DATAERR).
pub const EXIT_DATA: u8 = 65;

fn init_logging() {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in log files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

/// Exit status for a file that could not be read or written: a full disk,
/// a run directory that cannot be written (EX_IOERR).
pub const EXIT_IO: u8 = 74;

/// Exit status when another process holds what a command needs, such as a
/// campaign's output directory (EX_TEMPFAIL: try again later).
pub const EXIT_BUSY: u8 = 75;

/// Exit status of a command stopped by SIGINT or SIGTERM (128 + SIGINT).
pub const EXIT_INTERRUPTED: u8 = 130;

fn exit_code(err: &anyhow::Error) -> u8 {
    for cause in err.chain() {
        if cause
            .downcast_ref::<crate::campaign::Interrupted>()
            .is_some()
            || cause.downcast_ref::<crate::signals::Stopped>().is_some()
        {
            return EXIT_INTERRUPTED;
        }
        match cause.downcast_ref::<crate::campaign::journal::JournalError>() {
            Some(crate::campaign::journal::JournalError::Busy { .. }) => return EXIT_BUSY,
            Some(_) => return EXIT_DATA,
            None => {}
        }
        if cause.downcast_ref::<crate::train::RunBusy>().is_some() {
            return EXIT_BUSY;
        }
        if let Some(code) = actor::process::exit_code(cause) {
            return code;
        }
        if cause.downcast_ref::<crate::train::StateError>().is_some()
            || cause.downcast_ref::<crate::plot::BadMetrics>().is_some()
        {
            return EXIT_DATA;
        }
        match cause.downcast_ref::<ConfigError>() {
            // A configuration file that cannot be read is EX_IOERR, like
            // any other file; one that reads but says the wrong thing, usage.
            Some(ConfigError::Read { .. }) => return EXIT_IO,
            Some(_) => return EXIT_USAGE,
            None => {}
        }
        // A room file or checkpoint that cannot be read is EX_IOERR; one
        // that reads but is not what it should be, EX_DATAERR.
        let unreadable = |e: &shared::room_file::RoomFileError| {
            matches!(e.kind, shared::room_file::RoomFileErrorKind::Io(_))
        };
        match cause.downcast_ref::<RoomSetError>() {
            Some(RoomSetError::Spec { .. }) => return EXIT_USAGE,
            Some(RoomSetError::Path { .. }) => return EXIT_IO,
            Some(RoomSetError::File(e)) if unreadable(e) => return EXIT_IO,
            Some(_) => return EXIT_DATA,
            None => {}
        }
        match cause.downcast_ref::<shared::room_file::RoomFileError>() {
            Some(e) if unreadable(e) => return EXIT_IO,
            Some(_) => return EXIT_DATA,
            None => {}
        }
        match cause.downcast_ref::<AgentSpecError>() {
            Some(AgentSpecError::Unknown(_) | AgentSpecError::NoPath) => return EXIT_USAGE,
            Some(AgentSpecError::Read { .. }) => return EXIT_IO,
            Some(_) => return EXIT_DATA,
            None => {}
        }
    }
    // A file that could not be written or read, not any I/O error (a busy
    // port or a refused connection is not EX_IOERR).
    use std::io::ErrorKind as K;
    let file_error = |k: K| {
        matches!(
            k,
            K::StorageFull
                | K::NotFound
                | K::QuotaExceeded
                | K::ReadOnlyFilesystem
                | K::NotADirectory
                | K::IsADirectory
                | K::PermissionDenied
                | K::FileTooLarge
                | K::WriteZero
                | K::DirectoryNotEmpty
                // A run or output directory whose path is a file.
                | K::AlreadyExists
        )
    };
    if err.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|e| file_error(e.kind()))
    }) {
        return EXIT_IO;
    }
    1
}

/// Runs `sweep` with the process's arguments.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.kind() == clap::error::ErrorKind::InvalidUtf8 => {
            actor::say!("{}", shared::error_text::not_utf8(std::env::args_os()));
            return ExitCode::from(EXIT_USAGE);
        }
        Err(e) => {
            let _ = e.print();
            // Help and version go to stdout and are a success; bad arguments
            // are EX_USAGE, as bad configuration is (clap's own is 2).
            return if e.use_stderr() {
                ExitCode::from(EXIT_USAGE)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    init_logging();
    // The long commands catch their stop signals from the start: one that
    // comes while they set up is then theirs to handle (they stop at their
    // first look at the flag), not fatal.
    if matches!(
        cli.command,
        Command::Train(_)
            | Command::Learner(_)
            | Command::Eval(_)
            | Command::Campaign(_)
            | Command::BenchSuite(_)
    ) {
        crate::signals::stop_flag();
    }
    let result = match &cli.command {
        Command::Train(args) => {
            crate::train::check_resume_args(args).and_then(|()| crate::train::run(args))
        }
        Command::Eval(args) => eval::run(args),
        Command::Room(args) => room_cmd::run(args),
        Command::Render(args) => render::run(args),
        Command::Plot(args) => crate::plot::run(args),
        Command::Learner(args) => crate::train::run_learner(args),
        Command::Actor(args) => {
            let stop = actor::process::stop_signals(args);
            actor::process::run(args, &stop).map_err(anyhow::Error::from)
        }
        Command::Status(args) => crate::status::run(args),
        Command::Serve(args) => crate::serve::command::run(args),
        Command::LoadTest(args) => crate::load::run(args),
        Command::Campaign(args) => crate::campaign::run(args),
        Command::BenchSuite(args) => crate::perf::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) if err.downcast_ref::<crate::stdout::ReaderGone>().is_some() => ExitCode::SUCCESS,
        Err(err) => {
            // Each cause once: hyper repeats its source in its own text.
            actor::say!("error: {}", shared::error_text::chain(err.as_ref()));
            ExitCode::from(exit_code(&err))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_path_that_is_a_file_is_an_io_error() {
        let dir = std::env::temp_dir().join(format!("sweep-cli-{}", std::process::id()));
        std::fs::write(&dir, b"").expect("writes");
        let err = std::fs::create_dir_all(&dir)
            .map_err(anyhow::Error::from)
            .expect_err("a file is in the way");
        std::fs::remove_file(&dir).expect("removes");
        assert_eq!(exit_code(&err.context("x: cannot create")), EXIT_IO);
    }
}
