//! Loading typed configuration from TOML files, with located errors.

use serde::de::DeserializeOwned;
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    /// A file that cannot be read; `what` says what it is to be.
    #[error("{path}: cannot read {what}: {reason}")]
    Read {
        path: String,
        what: &'static str,
        reason: String,
    },
    #[error("{path}:{line}:{col}: {message}")]
    Parse {
        path: String,
        line: usize,
        col: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    /// A value given on the command line or in a file is not acceptable.
    #[error("{0}")]
    Value(String),
}

/// Reads a TOML file into `T`, naming the file, line and column of any error.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let name = path.display().to_string();
    let bytes = shared::bounded_read::read(path, MAX_TOML_BYTES).map_err(|e| {
        if e.kind() == std::io::ErrorKind::FileTooLarge {
            ConfigError::Invalid {
                path: name.clone(),
                message: format!("{e}: not a TOML file of this project"),
            }
        } else {
            ConfigError::Read {
                path: name.clone(),
                what: "the configuration",
                reason: e.to_string(),
            }
        }
    })?;
    let text = String::from_utf8(bytes).map_err(|e| {
        let good = &e.as_bytes()[..e.utf8_error().valid_up_to()];
        let (line, col) = line_col(&String::from_utf8_lossy(good), good.len());
        ConfigError::Parse {
            path: name.clone(),
            line,
            col,
            message: "not UTF-8 text: TOML is UTF-8".into(),
        }
    })?;
    parse_toml(&text, &name)
}

/// The largest TOML file read (a configuration, a campaign).
pub const MAX_TOML_BYTES: u64 = 16 << 20;

/// Parses TOML text into `T`; `name` names it in errors.
pub fn parse_toml<T: DeserializeOwned>(text: &str, name: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let message = e.message().to_string();
        match e.span() {
            Some(span) => {
                let (line, col) = line_col(text, span.start);
                ConfigError::Parse {
                    path: name.to_string(),
                    line,
                    col,
                    message,
                }
            }
            None => ConfigError::Invalid {
                path: name.to_string(),
                message,
            },
        }
    })
}

/// 1-based line and column of byte offset `at` in `text`.
fn line_col(text: &str, at: usize) -> (usize, usize) {
    let before = &text[..at.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Example {
        seed: u64,
    }

    #[test]
    fn errors_name_the_line_and_column() {
        let e = parse_toml::<Example>("# c\nseed = \"x\"\n", "e.toml").unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("e.toml:2:8: "), "{msg}");
        let e = parse_toml::<Example>("seed = 1\nspeed = 2\n", "e.toml").unwrap_err();
        assert!(
            e.to_string()
                .starts_with("e.toml:2:1: unknown field `speed`"),
            "{e}"
        );
    }

    #[test]
    fn a_file_that_is_not_text_or_too_large_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, b"seed = 1\n# caf\xe9\n").unwrap();
        let e = load_toml::<Example>(&path).unwrap_err().to_string();
        assert!(
            e.ends_with("c.toml:2:6: not UTF-8 text: TOML is UTF-8"),
            "{e}"
        );
        // Before, /dev/zero was read until memory ran out.
        let e = load_toml::<Example>(Path::new("/dev/zero")).unwrap_err();
        assert!(matches!(e, ConfigError::Invalid { .. }), "{e}");
        assert!(
            e.to_string()
                .ends_with("larger than 16 MiB: not a TOML file of this project"),
            "{e}"
        );
        let e = load_toml::<Example>(Path::new("/")).unwrap_err();
        assert!(matches!(e, ConfigError::Read { .. }), "{e}");
    }

    use proptest::prelude::*;

    /// A valid saved configuration, to mutate.
    fn saved() -> String {
        toml::to_string(&crate::train::TrainConfig::paper()).unwrap()
    }

    proptest! {
        /// Whatever a config file holds, loading it answers; an error that
        /// has a place names a line and column inside the text.
        #[test]
        fn any_config_text_loads_or_is_located(
            cut in any::<prop::sample::Index>(),
            junk in "\\PC{0,12}",
            arbitrary in "\\PC{0,120}",
        ) {
            let good = saved();
            let mut at = cut.index(good.len());
            while !good.is_char_boundary(at) {
                at -= 1;
            }
            let spliced = format!("{}{junk}{}", &good[..at], &good[at..]);
            for text in [spliced, arbitrary, good[..at].to_string()] {
                match parse_toml::<crate::train::TrainConfig>(&text, "c.toml") {
                    Ok(_) => {}
                    Err(ConfigError::Parse { line, col, path, .. }) => {
                        prop_assert_eq!(path, "c.toml");
                        prop_assert!(line >= 1 && line <= text.lines().count().max(1) + 1);
                        prop_assert!(col >= 1);
                    }
                    Err(e) => prop_assert!(e.to_string().contains("c.toml"), "{}", e),
                }
            }
        }
    }
}
