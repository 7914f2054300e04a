//! Writing a command's output to stdout without `print!`'s panic.
//!
//! `print!` panics when stdout is full or closed (`> /dev/full`, a closed
//! pipe); a command's output is its result, so a failed write is an error
//! like any other file's, with the exit code of one (EX_IOERR).

use std::io::{ErrorKind, Write};

/// The reader of stdout went away (`| head`): it has all it wanted, so the
/// command stops, and `sweep` exits 0 without a word.
#[derive(Debug, thiserror::Error)]
#[error("stdout's reader went away")]
pub struct ReaderGone;

/// Writes `text` and flushes it.
pub fn write(text: &str) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == ErrorKind::BrokenPipe => Err(ReaderGone.into()),
        Err(e) => Err(anyhow::Error::new(e).context("cannot write to stdout")),
    }
}

/// [`write`] with a newline.
pub fn line(text: &str) -> anyhow::Result<()> {
    write(&format!("{text}\n"))
}
