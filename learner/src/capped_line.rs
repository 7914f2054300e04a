//! Reading a file a line at a time, with a bound on what one line may take
//! in memory: a wrong or damaged file (one with no newline at all) must not
//! be read whole.

use std::io::{self, BufRead, Read};

/// How the line just read ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Line {
    /// No bytes were left.
    Eof,
    /// A line with its newline, which `buf` holds without it.
    Whole,
    /// The file ended before a newline (a writer still at it, or killed):
    /// `buf` holds what there was.
    Unfinished,
    /// Longer than the bound: it was read to its end but not kept, and
    /// `buf` holds its first `cap` bytes.
    TooLong,
}

/// Reads the next line of `reader` into `buf` (cleared first), keeping at
/// most `cap` bytes of it.
pub fn read(reader: &mut impl BufRead, buf: &mut Vec<u8>, cap: usize) -> io::Result<Line> {
    buf.clear();
    let n = reader
        .by_ref()
        .take(cap as u64 + 1)
        .read_until(b'\n', buf)?;
    if n == 0 {
        return Ok(Line::Eof);
    }
    if buf.last() == Some(&b'\n') {
        buf.pop();
        return Ok(Line::Whole);
    }
    if buf.len() <= cap {
        return Ok(Line::Unfinished);
    }
    buf.truncate(cap);
    loop {
        let rest = reader.fill_buf()?;
        if rest.is_empty() {
            break;
        }
        if let Some(nl) = rest.iter().position(|&b| b == b'\n') {
            reader.consume(nl + 1);
            break;
        }
        let n = rest.len();
        reader.consume(n);
    }
    Ok(Line::TooLong)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(text: &[u8], cap: usize) -> Vec<(Line, Vec<u8>)> {
        // A small buffer, so that long lines span many fills.
        let mut r = io::BufReader::with_capacity(3, text);
        let mut out = Vec::new();
        let mut buf = Vec::new();
        loop {
            let l = read(&mut r, &mut buf, cap).unwrap();
            if l == Line::Eof {
                return out;
            }
            out.push((l, buf.clone()));
        }
    }

    #[test]
    fn long_lines_are_passed_over_and_the_next_one_is_read_whole() {
        let got = lines(b"abcd\nabcde\nabcdefghijk\nab\nabcdef", 5);
        let want: Vec<(Line, Vec<u8>)> = vec![
            (Line::Whole, b"abcd".to_vec()),
            (Line::Whole, b"abcde".to_vec()),
            (Line::TooLong, b"abcde".to_vec()),
            (Line::Whole, b"ab".to_vec()),
            (Line::TooLong, b"abcde".to_vec()),
        ];
        assert_eq!(got, want);
        assert_eq!(lines(b"ab\nabc", 5)[1], (Line::Unfinished, b"abc".to_vec()));
        assert_eq!(lines(b"\n\n", 0), vec![(Line::Whole, vec![]); 2]);
    }
}
