//! An error and its causes as one line, each cause said once.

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
}
