//! Test output folders under the build tree's `CARGO_TARGET_TMPDIR` that do not pile up: each
//! test run used to leave its `NAME-PID` folders behind (about 330 MB a run, the PyTorch
//! tests' models and datasets), so the target folder grew with every `cargo test`.

use std::path::{Path, PathBuf};
use std::sync::Once;

fn tmp() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
}

/// A folder for one test, removed when it is dropped (also when the test fails). The path
/// inside it, `NAME`, does not exist yet: commands that refuse an existing output folder
/// write it themselves.
pub struct Scratch {
    _parent: tempfile::TempDir,
    path: PathBuf,
}

impl std::ops::Deref for Scratch {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

/// `NAME` inside a fresh folder of its own in the build tree's temporary folder.
pub fn scratch(name: &str) -> Scratch {
    let parent = tempfile::Builder::new()
        .prefix(&format!("{name}-"))
        .tempdir_in(tmp())
        .expect("make a folder in CARGO_TARGET_TMPDIR");
    let path = parent.path().join(name);
    Scratch {
        _parent: parent,
        path,
    }
}

/// `NAME-PID` for a fixture made once per test process (held in a static, so never dropped);
/// the first call also removes the `torch-*-PID` and `train-*-PID` folders of test processes
/// that are gone.
pub fn per_process(name: &str) -> PathBuf {
    static SWEEP: Once = Once::new();
    SWEEP.call_once(sweep_dead_processes);
    tmp().join(format!("{name}-{}", std::process::id()))
}

/// Whether a `NAME-PID` folder is one the PyTorch and training tests leave (their own
/// `per_process` fixtures, and the per-test folders of earlier versions of these tests).
fn ours(prefix: &str) -> bool {
    prefix.starts_with("torch-") || prefix.starts_with("train-")
}

fn sweep_dead_processes() {
    let Ok(entries) = std::fs::read_dir(tmp()) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some((prefix, pid)) = name.rsplit_once('-') else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let gone = !Path::new(&format!("/proc/{pid}")).exists();
        if ours(prefix)
            && gone
            && let Err(e) = std::fs::remove_dir_all(entry.path())
        {
            eprintln!("could not remove {}: {e}", entry.path().display());
        }
    }
}
