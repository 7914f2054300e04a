//! `sweep render` end to end.

use crate::{path_str, sweep_ok};

#[test]
fn render_writes_svg_png_and_gif() {
    let dir = tempfile::tempdir().unwrap();
    for ext in ["svg", "png", "gif"] {
        let out = dir.path().join(format!("episode.{ext}"));
        let caption = sweep_ok(&[
            "render",
            "--agent",
            "frontier",
            "--seed",
            "4",
            "--out",
            path_str(&out),
        ]);
        assert!(caption.contains("coverage 100.0 %"), "{caption}");
        let bytes = std::fs::read(&out).unwrap();
        match ext {
            "svg" => {
                let text = String::from_utf8(bytes).unwrap();
                assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
                assert!(text.contains("<polyline"));
            }
            "png" => assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n"),
            _ => assert_eq!(&bytes[..6], b"GIF89a"),
        }
    }
}

#[test]
fn render_draws_in_the_terminal_and_refuses_unknown_formats() {
    let text = sweep_ok(&[
        "render",
        "--agent",
        "roomba",
        "--seed",
        "4",
        "--out",
        "-",
        "--max-steps",
        "50",
    ]);
    assert!(text.contains("50 steps"), "{text}");
    assert!(text.lines().any(|l| l.starts_with("##")));
    // Bad flags are usage errors, as the README's exit statuses say.
    let err = crate::sweep_fails(
        &[
            "render", "--agent", "roomba", "--seed", "4", "--out", "x.bmp",
        ],
        64,
    );
    assert!(err.contains("x.bmp: unknown picture format"), "{err}");
    let err = crate::sweep_fails(
        &["render", "--agent", "romba", "--seed", "4", "--out", "-"],
        64,
    );
    assert!(err.contains("--agent: "), "{err}");
    // `--index` picks a generated room; with a file it used to be ignored.
    let room = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(room.path(), sweep_ok(&["room", "--seed", "4"])).unwrap();
    let err = crate::sweep_fails(
        &[
            "render",
            "--agent",
            "roomba",
            "--room",
            path_str(room.path()),
            "--index",
            "3",
            "--out",
            "-",
        ],
        64,
    );
    assert!(err.contains("--index 3"), "{err}");
    // Neither a room nor a seed: clap names the choice.
    let err = crate::sweep_fails(&["render", "--agent", "roomba", "--out", "-"], 64);
    assert!(err.contains("<--room <ROOM>|--seed <SEED>>"), "{err}");
}
