//! Records, at build time, the commit the program is built from and whether `src/`, `graphs/`
//! or `Cargo.*` differ from it (`program::built_from`), so what it writes (the experiment's
//! results) names the code that made it, wherever the executable is run from and whatever
//! the checkout did since. A build outside a git checkout records why there is no commit.

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        // Asking for the status must not refresh the index: that would change what this
        // script watches and make every build run it again.
        .env("GIT_OPTIONAL_LOCKS", "0")
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

/// Run again when `path` changes; a path that does not exist is left out (cargo would run
/// the script on every build).
fn watch(path: &str) {
    if Path::new(path).exists() {
        println!("cargo:rerun-if-changed={path}");
    }
}

fn main() {
    for path in ["src", "graphs", "Cargo.toml", "Cargo.lock"] {
        watch(path);
    }
    let Some(commit) = git(&["rev-parse", "HEAD"]) else {
        println!(
            "cargo:rustc-env=DMDFLOW_SOURCE_UNKNOWN=built outside a git checkout (`git rev-parse HEAD` failed in the build folder)"
        );
        return;
    };
    // A commit moves HEAD or the branch it names (a loose ref, or packed-refs).
    let branch = git(&["symbolic-ref", "-q", "HEAD"]);
    for name in ["HEAD", "packed-refs"].into_iter().chain(branch.as_deref()) {
        if let Some(path) = git(&["rev-parse", "--git-path", name]) {
            watch(&path);
        }
    }
    let changes = git(&[
        "status",
        "--porcelain",
        "--",
        "src",
        "graphs",
        "Cargo.toml",
        "Cargo.lock",
    ]);
    // A status that cannot be read is not taken for clean.
    let dirty = changes.is_none_or(|c| !c.is_empty());
    println!("cargo:rustc-env=DMDFLOW_SOURCE_COMMIT={commit}");
    println!("cargo:rustc-env=DMDFLOW_SOURCE_DIRTY={dirty}");
}
