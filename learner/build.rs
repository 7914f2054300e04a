//! Records the git commit the `sweep` binary is built from, for the
//! `meta.json` of campaigns (where the results came from).

use std::path::Path;
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=SWEEP_GIT_COMMIT");
    // A build without the repository (the container image) can be told.
    let commit = std::env::var("SWEEP_GIT_COMMIT")
        .ok()
        .filter(|c| !c.is_empty())
        .or_else(|| git(&["rev-parse", "HEAD"]))
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=SWEEP_GIT_COMMIT={commit}");
    // A new commit or checkout changes HEAD, the ref it points at, or HEAD's
    // log. Only files that exist: cargo takes a missing one as changed, and
    // would run this (and rebuild the crate) on every build.
    let mut watch = vec!["HEAD".to_string(), "logs/HEAD".to_string()];
    watch.extend(git(&["symbolic-ref", "-q", "HEAD"]));
    for name in watch {
        // `--git-path` knows linked worktrees, whose refs live elsewhere.
        if let Some(path) = git(&["rev-parse", "--path-format=absolute", "--git-path", &name])
            && Path::new(&path).is_file()
        {
            println!("cargo:rerun-if-changed={path}");
        }
    }
}

fn git(args: &[&str]) -> Option<String> {
    Command::new("git")
        .args(args)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}
