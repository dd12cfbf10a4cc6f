//! The build scripts' commit stamp (rewire-learner's and rewire's): the git commit a binary is
//! built from, `-dirty` when the tracked files under its scope differ from it, so that what a
//! binary writes names the code that actually ran, not whatever HEAD is later.

use std::path::Path;
use std::process::Command;

/// Sets the compile-time variable `var` to the stamp of the sources under `scope` (paths from
/// the repository root, which is `manifest_dir/../..`), and reruns the build script when HEAD,
/// the index or any file under `scope` changes.
pub fn stamp(manifest_dir: &str, var: &str, scope: &[&str]) {
    let root = Path::new(manifest_dir).join("../..");
    let git = |args: &[&str]| {
        Command::new("git")
            .arg("-C")
            .arg(&root)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(head) => {
            let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
            status.extend_from_slice(scope);
            match git(&status) {
                Some(changes) if !changes.is_empty() => format!("{head}-dirty"),
                _ => head,
            }
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env={var}={commit}");
    // `--git-path`: in a worktree, .git is a file and HEAD lives elsewhere.
    for name in ["HEAD", "index"] {
        if let Some(path) = git(&["rev-parse", "--path-format=absolute", "--git-path", name]) {
            println!("cargo:rerun-if-changed={path}");
        }
    }
    for path in scope {
        println!("cargo:rerun-if-changed={}", root.join(path).display());
    }
}
