//! LeRobot's own loader (`lerobot` 0.4.4, `LeRobotDataset`) reads what `lerobot-write`
//! writes: demonstrations as AV1 video (torchcodec) and as PNG images, and DMD samples,
//! every item checked against the frames parquet (`tests/python/load_with_lerobot.py`).
//!
//! LeRobot needs PyTorch (`tests/requirements-torch.txt`): where the test venv has no `torch`
//! these tests print a SKIPPED line, and fail when `CI` is set; where it has torch but not
//! LeRobot they fail with the install command (`tests/requirements-lerobot.txt`).

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The test venv's Python when it can import LeRobot; None (after a SKIPPED line) without torch.
fn lerobot_python(test: &str) -> Option<PathBuf> {
    if !support::missing_modules(&["torch"]).is_empty() {
        support::skip_or_fail_in_ci(
            test,
            "the test venv has no torch, which LeRobot's loader needs",
            "run .venv/bin/pip install -r tests/requirements-torch.txt",
        );
        return None;
    }
    let missing = support::missing_modules(&["lerobot.datasets.lerobot_dataset", "torchcodec"]);
    assert!(
        missing.is_empty(),
        "the test venv has torch but cannot import {missing:?}, LeRobot's loader: run\n  \
         .venv/bin/pip install --no-deps -r tests/requirements-lerobot.txt"
    );
    Some(support::python())
}

fn write(graph: &str, out: &Path, sets: &[&str]) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    c.current_dir(repo())
        .args(["--quiet", "run", graph, "--set"])
        .arg(format!("dataset.path={}", out.display()));
    for s in sets {
        c.args(["--set", s]);
    }
    let o = c.output().expect("run dmdflow");
    assert!(
        o.status.success(),
        "{graph}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn load(python: &Path, dataset: &Path, backend: &str) -> serde_json::Value {
    let o = Command::new(python)
        .arg(repo().join("tests/python/load_with_lerobot.py"))
        .arg(dataset)
        .arg(backend)
        .output()
        .expect("run load_with_lerobot.py");
    assert!(
        o.status.success(),
        "LeRobotDataset could not read {}:\n{}",
        dataset.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("the loader's JSON")
}

#[test]
fn lerobots_loader_reads_demonstrations_as_video_and_as_images() {
    let Some(python) =
        lerobot_python("lerobots_loader_reads_demonstrations_as_video_and_as_images")
    else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (video, png) = (tmp.path().join("video"), tmp.path().join("png"));
    write("graphs/to-lerobot.toml", &video, &[]);
    write("graphs/to-lerobot.toml", &png, &["dataset.images=image"]);
    assert_eq!(load(&python, &video, "torchcodec")["items"], 147);
    assert_eq!(load(&python, &png, "pyav")["items"], 147);
}

#[test]
fn lerobots_loader_reads_dmd_samples() {
    let Some(python) = lerobot_python("lerobots_loader_reads_dmd_samples") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("dmd");
    write("graphs/dmd-lerobot.toml", &out, &[]);
    let report = load(&python, &out, "pyav");
    assert!(report["items"].as_u64().unwrap() > 147, "{report}");
}
