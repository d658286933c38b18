//! Helpers shared by the integration tests: where the shared data and the Python venv are.

#![allow(dead_code)]

use std::path::PathBuf;

/// The real MCAP files from other projects, in `../shared/data/real` beside the checkout.
pub fn shared_data() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/real");
    assert!(
        dir.is_dir(),
        "the real MCAP files are missing: expected them at {} (the shared/ folder beside the checkout)",
        dir.display()
    );
    dir
}

/// The Python of the test venv (`.venv`, made by the README's test command), or
/// `DMDFLOW_PYTHON`. Missing is a failure with the command that makes it, not a skip.
pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("DMDFLOW_PYTHON") {
        return PathBuf::from(p);
    }
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        python.exists(),
        "this test reads our output with Python's official readers, and {} is missing: run\n  \
         python3 -m venv .venv && .venv/bin/pip install -r tests/requirements.txt",
        python.display()
    );
    python
}

/// The test models made by `fixtures/models/make_models.py` (run once per build tree with the
/// test venv's Python; the files are not committed).
pub fn models_dir() -> PathBuf {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/make_models.py");
    // Keyed by the script's contents, so an edited script makes fresh models.
    let text = std::fs::read(&script).expect("read make_models.py");
    let key = text.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("test-models-{key:016x}"));
    if out.join("models.json").is_file() {
        return out;
    }
    let staging = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("test-models-{}", std::process::id()));
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/make_models.py");
    let status = std::process::Command::new(python())
        .arg(&script)
        .arg(&staging)
        .output()
        .expect("run make_models.py");
    assert!(
        status.status.success(),
        "make_models.py failed:\n{}",
        String::from_utf8_lossy(&status.stderr)
    );
    // Another test binary may have won the race: either copy is the same bytes.
    if std::fs::rename(&staging, &out).is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    out
}
