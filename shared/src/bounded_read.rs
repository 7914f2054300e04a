//! Reading a whole file the user named, with a bound on its size.
//!
//! A path can name a device (`/dev/zero`) or a runaway file: read whole
//! without a bound, it takes memory until the kernel kills the process.

use std::io::{ErrorKind, Read};
use std::path::Path;

/// The bytes of `path`, or an error of kind `FileTooLarge` if it holds more
/// than `max` bytes. Pipes and devices are read too (`--config <(…)`), up to
/// the bound.
pub fn read(path: &Path, max: u64) -> std::io::Result<Vec<u8>> {
    let file = std::fs::File::open(path)?;
    let hint = file.metadata().map_or(0, |m| m.len().min(max));
    let mut bytes = Vec::with_capacity(hint as usize);
    file.take(max + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max {
        return Err(std::io::Error::new(
            ErrorKind::FileTooLarge,
            format!("larger than {}", size(max)),
        ));
    }
    Ok(bytes)
}

/// `bytes` as people say it: "64 MiB", "1 GiB", or bytes.
fn size(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 30 && b.is_multiple_of(1 << 30) => format!("{} GiB", b >> 30),
        b if b >= 1 << 20 && b.is_multiple_of(1 << 20) => format!("{} MiB", b >> 20),
        b => format!("{b} bytes"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_or_a_large_file_is_read_up_to_the_bound() {
        let e = read(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::FileTooLarge);
        assert_eq!(e.to_string(), "larger than 1 MiB");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, b"12345").unwrap();
        assert_eq!(read(&p, 5).unwrap(), b"12345");
        assert_eq!(read(&p, 4).unwrap_err().to_string(), "larger than 4 bytes");
        assert_eq!(
            read(dir.path(), 5).unwrap_err().kind(),
            ErrorKind::IsADirectory
        );
    }
}
