//! Error text: an error and its causes as one line, each cause said once;
//! a client's values quoted in part and gRPC messages bounded; and which
//! command-line argument was not UTF-8.

use std::ffi::OsString;

/// `e` and its sources, joined by ": ". Some errors (hyper's) repeat their
/// source's text in their own, which a plain join prints twice ("tcp
/// connect error: tcp connect error: Connection refused"): a cause whose
/// text the one before it already holds is left out.
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut text = String::new();
    let mut last = String::new();
    let mut cur = Some(e);
    while let Some(cause) = cur {
        let said = cause.to_string();
        if !said.is_empty() && !last.contains(&said) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&said);
            last = said;
        }
        cur = cause.source();
    }
    text
}

/// Longest part of a value an error message quotes.
const QUOTED_CHARS: usize = 64;

/// `s` quoted as `{:?}` does, cut to its first 64 characters (and its
/// length said) when longer: a message that echoes what a client sent must
/// not grow with it (gRPC carries it in a header of at most 16 KiB).
pub fn quoted(s: &str) -> String {
    match s.char_indices().nth(QUOTED_CHARS) {
        None => format!("{s:?}"),
        Some((at, _)) => format!("{:?}… ({} bytes)", &s[..at], s.len()),
    }
}

/// Longest error message sent to a gRPC client, in bytes.
pub const MAX_STATUS_MESSAGE: usize = 1024;

/// `message`, cut at a character boundary to [`MAX_STATUS_MESSAGE`] bytes
/// with "…" where it was longer: the last guard of the header's size.
pub fn status_message(mut message: String) -> String {
    if message.len() > MAX_STATUS_MESSAGE {
        let mut at = MAX_STATUS_MESSAGE - '…'.len_utf8();
        while !message.is_char_boundary(at) {
            at -= 1;
        }
        message.truncate(at);
        message.push('…');
    }
    message
}

/// The first of `args` (the program's name first) that is not UTF-8, with
/// the flag it is the value of: clap only says that one of them is not.
pub fn non_utf8_argument(args: impl IntoIterator<Item = OsString>) -> Option<String> {
    let mut before: Option<OsString> = None;
    for (i, arg) in args.into_iter().enumerate() {
        if i > 0 && arg.to_str().is_none() {
            let flag = before
                .filter(|b| b.to_str().is_some_and(|b| b.starts_with('-')))
                .filter(|_| !arg.to_string_lossy().starts_with('-'));
            return Some(match flag {
                Some(flag) => format!("{} {arg:?}", flag.to_string_lossy()),
                None => format!("{arg:?}"),
            });
        }
        before = Some(arg);
    }
    None
}

/// What to say when clap found an argument that is not UTF-8.
pub fn not_utf8(args: impl IntoIterator<Item = OsString>) -> String {
    let which = non_utf8_argument(args).unwrap_or_else(|| "an argument".into());
    format!(
        "error: an argument is not UTF-8 (the first such: {which}); room sets, agents and \
         names are read as text: give a path in UTF-8, or a link to it with a UTF-8 name"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("tcp connect error")]
    struct Connect(#[source] std::io::Error);

    /// hyper's way: its own text, then a cause whose text is the same.
    #[derive(Debug, thiserror::Error)]
    #[error("tcp connect error")]
    struct Repeats(#[source] Connect);

    #[derive(Debug, thiserror::Error)]
    #[error("cannot reach it")]
    struct Outer(#[source] Repeats);

    #[test]
    fn each_cause_is_said_once() {
        let refused = std::io::Error::new(std::io::ErrorKind::ConnectionRefused, "refused");
        assert_eq!(
            chain(&Outer(Repeats(Connect(refused)))),
            "cannot reach it: tcp connect error: refused"
        );
        let alone = std::io::Error::other("a: cannot create the run directory");
        assert_eq!(chain(&alone), "a: cannot create the run directory");
    }

    #[test]
    fn the_argument_not_utf8_is_named_with_its_flag() {
        use std::os::unix::ffi::OsStringExt;
        let os = |s: &[u8]| OsString::from_vec(s.to_vec());
        let args = |v: &[&[u8]]| v.iter().map(|a| os(a)).collect::<Vec<_>>();
        assert_eq!(
            non_utf8_argument(args(&[b"sweep", b"eval", b"--rooms", b"/tmp/\xff.room"])).unwrap(),
            r#"--rooms "/tmp/\xFF.room""#
        );
        assert_eq!(
            non_utf8_argument(args(&[b"sweep", b"eval", b"--rooms=a\xff"])).unwrap(),
            r#""--rooms=a\xFF""#
        );
        assert_eq!(
            non_utf8_argument(args(&[b"sweep", b"x\xff"])).unwrap(),
            r#""x\xFF""#
        );
        // The program's own name is not an argument.
        assert_eq!(non_utf8_argument(args(&[b"\xff", b"eval"])), None);
    }

    #[test]
    fn long_values_are_quoted_in_part_and_messages_bounded() {
        assert_eq!(quoted("grpc"), r#""grpc""#);
        let long = "é".repeat(100);
        assert_eq!(
            quoted(&long),
            format!("{:?}… (200 bytes)", "é".repeat(QUOTED_CHARS))
        );
        assert_eq!(
            quoted(&"x".repeat(QUOTED_CHARS)),
            format!("{:?}", "x".repeat(64))
        );
        let m = status_message("é".repeat(2000));
        assert!(
            m.len() <= MAX_STATUS_MESSAGE && m.ends_with("é…"),
            "{}",
            m.len()
        );
        assert_eq!(status_message("short".into()), "short");
    }
}
