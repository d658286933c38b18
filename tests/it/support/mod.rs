//! Helpers shared by the integration tests: where the real third-party files (`fixtures/real`)
//! and the Python venv are, and the reference-layout folders made from recorder logs
//! (`reference_layout`).

#![allow(dead_code)]

pub mod franka_sim;
pub mod pace;
pub mod reference_layout;
pub mod scratch;

use std::ops::{Deref, DerefMut};
use std::path::PathBuf;
use std::process::{Child, Command, Output};

/// A child process that is killed and reaped when dropped: a test that fails part-way must
/// not leave an engine or a robot running at full speed to slow every test after it.
pub struct KillOnDrop(pub Child);

impl Deref for KillOnDrop {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // Already exited is fine: kill then fails and wait reaps.
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Holds the machine for one real-time loop (a live engine and robot, a simulated FR3): they
/// want the cores to themselves, and in the one test binary they would otherwise run beside
/// each other. A test that failed while holding it does not poison the others.
pub fn one_realtime_loop() -> std::sync::MutexGuard<'static, ()> {
    static REALTIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    REALTIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Says loudly that `test` did not run because `missing` is absent, and how to get it: straight
/// to the process's stderr, since the harness swallows a passing test's `eprintln!`. Under CI
/// (`CI` set) an absent input is a failure instead: CI installs everything.
pub fn skip_or_fail_in_ci(test: &str, missing: &str, remedy: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{test}: {missing}, and CI is set: {remedy}"
    );
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "\n*** SKIPPED {test}: {missing}; {remedy} ***\n"
    );
}

#[cfg(feature = "gstreamer")]
/// Whether GStreamer starts and has `elements`; a loud skip outside CI when not (`.ci/run`
/// installs it).
pub fn gstreamer_or_skip(test: &str, elements: &[&str]) -> bool {
    let missing: Vec<&str> = match gstreamer::init() {
        Ok(()) => elements
            .iter()
            .copied()
            .filter(|e| gstreamer::ElementFactory::find(e).is_none())
            .collect(),
        Err(_) => vec!["GStreamer itself"],
    };
    if !missing.is_empty() {
        skip_or_fail_in_ci(
            test,
            &format!("GStreamer lacks {missing:?}"),
            "install the packages docs/building.md names",
        );
    }
    missing.is_empty()
}

/// Whether the system's `ffmpeg` runs; a loud skip outside CI when not.
pub fn ffmpeg_or_skip(test: &str) -> bool {
    let found = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output();
    let ok = found.is_ok_and(|o| o.status.success());
    if !ok {
        skip_or_fail_in_ci(
            test,
            "the system's ffmpeg, which encodes the LeRobot videos, is missing",
            "install it (Debian: apt-get install -y ffmpeg)",
        );
    }
    ok
}

/// The real MCAP files from other projects, committed in `fixtures/real` with their
/// licences and sources, so a fresh clone tests with nothing beside it.
/// The dmdflow binary under test.
pub fn dmdflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
}

/// A finished command's stdout then stderr, for assertion messages and output checks.
pub fn output_text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

pub fn real_data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/real")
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

/// Which of `modules` the test venv's Python cannot import, each with what Python said. Each
/// module is tried once per test run, all that are new in one interpreter: importing torch and
/// its companions costs seconds of CPU each time, and many tests ask for the same ones.
pub fn missing_modules(modules: &[&str]) -> Vec<String> {
    static IMPORTS: std::sync::Mutex<std::collections::BTreeMap<String, Result<(), String>>> =
        std::sync::Mutex::new(std::collections::BTreeMap::new());
    // Held while Python runs, so that tests asking at once wait for one answer.
    let mut known = IMPORTS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let new: Vec<&str> = modules
        .iter()
        .copied()
        .filter(|m| !known.contains_key(*m))
        .collect();
    if !new.is_empty() {
        let script = r#"
import importlib, sys
for m in sys.argv[1:]:
    try:
        importlib.import_module(m)
        print("ok", m, flush=True)
    except Exception as e:
        reason = f"{type(e).__name__}: {e}".replace("\n", " ")
        print("missing", m, reason, flush=True)
"#;
        let answers = match Command::new(python())
            .arg("-c")
            .arg(script)
            .args(&new)
            .output()
        {
            Ok(out) => import_answers(&new, &out),
            Err(e) => new
                .iter()
                .map(|m| {
                    (
                        *m,
                        Err(format!("could not run {}: {e}", python().display())),
                    )
                })
                .collect(),
        };
        for (m, answer) in answers {
            known.insert(m.to_owned(), answer);
        }
    }
    modules
        .iter()
        .filter_map(|m| match &known[*m] {
            Ok(()) => None,
            Err(reason) => Some(format!("{m} ({reason})")),
        })
        .collect()
}

/// Each module's line of the import script: `ok M`, or `missing M REASON`; a module with no
/// line (the interpreter died before it) gets the exit status and the end of stderr.
fn import_answers<'a>(modules: &[&'a str], out: &Output) -> Vec<(&'a str, Result<(), String>)> {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let tail: String = stderr.lines().rev().take(3).collect::<Vec<_>>().join(" | ");
    modules
        .iter()
        .map(|m| {
            let answer = stdout.lines().find_map(|line| {
                if line == format!("ok {m}") {
                    Some(Ok(()))
                } else {
                    line.strip_prefix(&format!("missing {m} "))
                        .map(|reason| Err(reason.to_owned()))
                }
            });
            let answer = answer.unwrap_or_else(|| {
                Err(format!(
                    "no answer from the interpreter ({}; stderr: {tail})",
                    out.status
                ))
            });
            (*m, answer)
        })
        .collect()
}

/// The test venv's Python when it imports `modules`; None (after a SKIPPED line, a failure
/// under CI) otherwise.
pub fn python_with(test: &str, modules: &[&str], remedy: &str) -> Option<PathBuf> {
    let missing = missing_modules(modules);
    if missing.is_empty() {
        return Some(python());
    }
    skip_or_fail_in_ci(
        test,
        &format!("the test venv cannot import {missing:?}"),
        remedy,
    );
    None
}

/// The test venv's Python when it has what `tools/train_policy.py` needs
/// (tests/requirements-torch.txt); None (after a SKIPPED line, a failure under CI) otherwise.
pub fn torch_python(test: &str) -> Option<PathBuf> {
    python_with(
        test,
        &["torch", "torchvision", "onnx", "onnxruntime", "onnxscript"],
        "run .venv/bin/pip install -r tests/requirements-torch.txt",
    )
}

/// The test models made by `fixtures/models/make_models.py` (run once per build tree with the
/// test venv's Python; the files are not committed). The folder is keyed by the script's
/// contents, so an edited script makes fresh models.
pub fn models_dir() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(make_models).clone()
}

fn make_models() -> PathBuf {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/make_models.py");
    let text = std::fs::read(&script).expect("read make_models.py");
    let key = text.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let out = tmp.join(format!("test-models-{key:016x}"));
    if out.join("models.json").is_file() {
        return out;
    }
    // Other test binaries may make the same folder at the same time: each writes its own
    // staging folder and the first rename wins (the bytes are the same).
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let staging = tmp.join(format!(
        "test-models-staging-{}-{nanos}",
        std::process::id()
    ));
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
    if std::fs::rename(&staging, &out).is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    assert!(
        out.join("models.json").is_file(),
        "no models in {}",
        out.display()
    );
    out
}

/// Records a small synthetic log (64 x 48 pixels, `play_steps` frames of random play) with the
/// `dmdflow` binary, for tests that need many quick inputs.
pub fn record_small(path: &std::path::Path, seed: u64, play_steps: usize) {
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args([
            "--quiet", "sim", "record", "--width", "64", "--height", "48",
        ])
        .arg("--play-steps")
        .arg(play_steps.to_string())
        .arg("--seed")
        .arg(seed.to_string())
        .arg("--out")
        .arg(path)
        .status()
        .expect("run dmdflow sim record");
    assert!(status.success(), "sim record --seed {seed} failed");
}

/// The reference checkout `DMD_REFERENCE` names (relative to the repository), or None, said
/// loudly (a failure under CI), when it is unset or is not one. `purpose` ends the sentence
/// "... and {purpose} need a checkout of the DMD diffusion code".
pub fn reference_checkout(test: &str, purpose: &str) -> Option<PathBuf> {
    let Some(path) = std::env::var_os("DMD_REFERENCE").map(PathBuf::from) else {
        skip_or_fail_in_ci(
            test,
            &format!(
                "DMD_REFERENCE is not set, and {purpose} need a checkout of the DMD diffusion code"
            ),
            "set DMD_REFERENCE to one (.ci/run: ../shared/third_party/dmd_diffusion) and install \
             tests/requirements-torch.txt into .venv",
        );
        return None;
    };
    let path = if path.is_relative() {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path)
    } else {
        path
    };
    // The README's command names ../shared/third_party/dmd_diffusion, which only machines that
    // bring the checkout have: elsewhere this is a loud skip, under CI a failure. The files
    // checked are the ones the tests build from (the score network, the dataset classes).
    let markers = [
        "src/models/score_sde/ncsnpp_dual.py",
        "src/datasets/colmap_dataset.py",
    ];
    if let Some(missing) = markers.iter().find(|m| !path.join(m).is_file()) {
        skip_or_fail_in_ci(
            test,
            &format!(
                "DMD_REFERENCE={} is not a checkout of the DMD diffusion code (no {missing})",
                path.display()
            ),
            &format!("point DMD_REFERENCE at one to run {purpose}"),
        );
        return None;
    }
    Some(path)
}
