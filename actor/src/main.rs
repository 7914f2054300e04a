//! `sweep-actor`: one actor process, for learners started elsewhere.

use clap::Parser;
use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

/// An actor for a sweep learner: steps environments with the learner's
/// latest weights and streams the transitions back.
#[derive(Debug, Parser)]
#[command(name = "sweep-actor", version)]
struct Cli {
    #[command(flatten)]
    args: actor::ActorArgs,
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.kind() == clap::error::ErrorKind::InvalidUtf8 => {
            actor::say!("{}", shared::error_text::not_utf8(std::env::args_os()));
            return ExitCode::from(64);
        }
        Err(e) => {
            let _ = e.print();
            // Bad arguments are EX_USAGE, as `sweep`'s are (clap's own is 2).
            return ExitCode::from(if e.use_stderr() { 64 } else { 0 });
        }
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    let stop = actor::process::stop_signals(&cli.args);
    match actor::process::run(&cli.args, &stop) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            actor::say!("error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
