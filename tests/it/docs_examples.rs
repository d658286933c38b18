//! The docs stay true: every `sh` block of README.md and docs/*.md runs as written, in a
//! scratch copy of the checkout, or says why a test cannot run it (a robot, a GPU, a system
//! package, hours of compute) with a `<!-- docs-test: skip: REASON -->` line just above it.
//! A new block with neither fails here, so an example cannot go stale unseen. A block that
//! needs what CI installs beside the Rust toolchain says so with `<!-- docs-test: needs:
//! torch, ffmpeg -->`: it runs where they are, and is a loud skip (a failure under CI) where
//! they are not. A block whose outcome honestly depends on the machine's speed (the live
//! guard holds late frames on a slow or busy CPU, exit 3) says `<!-- docs-test: exit 3
//! allowed: REASON -->`; any other failure still fails.
//!
//! The binary under test stands in for the one the docs build: `cargo run --release --` and
//! `target/release/dmdflow` run it, and a `cargo build --release` line is left out (this
//! test's own build is that step).

use crate::support;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The marker that exempts the block below it; the reason follows it.
const SKIP_MARKER: &str = "<!-- docs-test: skip:";
/// The marker that names what the block below needs (`torch`, `ffmpeg`).
const NEEDS_MARKER: &str = "<!-- docs-test: needs:";
/// The marker that lets the block below end with exit 3 (data lost) as well as 0.
const EXIT_3_MARKER: &str = "<!-- docs-test: exit 3 allowed:";
/// A block that runs longer than this has stopped being an example.
const BLOCK_LIMIT: Duration = Duration::from_secs(600);

/// One fenced `sh` block.
struct ShellBlock {
    /// `docs/bulk.md:11`, the line of its opening fence.
    place: String,
    script: String,
    skip: Option<String>,
    needs: Vec<String>,
    exit_3_allowed: bool,
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// README.md and every page of docs/, in name order.
fn doc_pages() -> Vec<PathBuf> {
    let mut pages = vec![repo().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(repo().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    pages.extend(docs);
    pages
}

fn shell_blocks(page: &Path) -> Vec<ShellBlock> {
    let text = std::fs::read_to_string(page).unwrap();
    let name = page.strip_prefix(repo()).unwrap().display().to_string();
    let lines: Vec<&str> = text.lines().collect();
    let mut blocks = Vec::new();
    let mut k = 0;
    while k < lines.len() {
        let fence = lines[k].trim_start();
        if !fence.starts_with("```") {
            k += 1;
            continue;
        }
        let lang = fence.trim_start_matches('`').trim();
        let start = k;
        k += 1;
        let mut body = Vec::new();
        while k < lines.len() && !lines[k].trim_start().starts_with("```") {
            body.push(lines[k]);
            k += 1;
        }
        k += 1;
        if lang != "sh" {
            continue;
        }
        let above = start.checked_sub(1).map_or("", |a| lines[a].trim());
        let marker = |prefix: &str| {
            above
                .strip_prefix(prefix)
                .map(|rest| rest.trim_end_matches("-->").trim().to_owned())
        };
        blocks.push(ShellBlock {
            place: format!("{name}:{}", start + 1),
            script: body.join("\n"),
            skip: marker(SKIP_MARKER),
            needs: marker(NEEDS_MARKER).map_or_else(Vec::new, |list| {
                list.split(',').map(|n| n.trim().to_owned()).collect()
            }),
            exit_3_allowed: marker(EXIT_3_MARKER).is_some_and(|why| !why.is_empty()),
        });
    }
    blocks
}

/// The block as this test runs it: the binary under test for the release build.
fn as_run(script: &str) -> String {
    script
        .lines()
        .filter(|line| line.trim() != "cargo build --release")
        .map(|line| line.replace("cargo run --release --", "dmdflow"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// A scratch checkout: the folders the examples read, the test venv linked, the binary under
/// test on PATH and at target/release/dmdflow.
fn scratch_checkout(dir: &Path) -> PathBuf {
    for folder in ["graphs", "fixtures", "tools", "schemas", "tests/python"] {
        copy_tree(&repo().join(folder), &dir.join(folder));
    }
    let venv = repo().join(".venv");
    if venv.exists() {
        std::os::unix::fs::symlink(&venv, dir.join(".venv")).unwrap();
    }
    let bin = dir.join("bin");
    std::fs::create_dir_all(dir.join("target/release")).unwrap();
    std::fs::create_dir_all(&bin).unwrap();
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_dmdflow"));
    std::os::unix::fs::symlink(&exe, bin.join("dmdflow")).unwrap();
    std::os::unix::fs::symlink(&exe, dir.join("target/release/dmdflow")).unwrap();
    bin
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Whether what a block needs is here; a loud skip (a failure under CI) where it is not.
fn available(need: &str, place: &str) -> bool {
    let test = format!("docs_examples {place}");
    match need {
        "torch" => support::torch_python(&test).is_some(),
        "ffmpeg" => support::ffmpeg_or_skip(&test),
        other => panic!("{place}: unknown need `{other}` (known: torch, ffmpeg)"),
    }
}

/// Runs one block under `bash -e -o pipefail`; the failure message has its output.
fn run_block(block: &ShellBlock, dir: &Path, bin: &Path) -> Result<Duration, String> {
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let log = dir.join("block.log");
    let started = Instant::now();
    // Its own process group, so a block stopped at the limit takes its children with it.
    let mut child = Command::new("bash")
        .process_group(0)
        .args(["-e", "-o", "pipefail", "-c", &as_run(&block.script)])
        .current_dir(dir)
        .env("PATH", path)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::fs::File::options().append(true).open(&log).unwrap())
        .spawn()
        .unwrap();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > BLOCK_LIMIT {
            let _ = Command::new("kill")
                .args(["-KILL", "--", &format!("-{}", child.id())])
                .status();
            let _ = child.wait();
            return Err(format!(
                "{}: still running after {BLOCK_LIMIT:?}",
                block.place
            ));
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    if status.success() || (block.exit_3_allowed && status.code() == Some(3)) {
        Ok(started.elapsed())
    } else {
        let output = std::fs::read_to_string(&log).unwrap_or_default();
        Err(format!(
            "{} failed ({status}):\n{}\n--- output ---\n{output}",
            block.place, block.script
        ))
    }
}

#[test]
fn every_shell_block_in_the_docs_runs_as_written_or_says_why_not() {
    let blocks: Vec<ShellBlock> = doc_pages().iter().flat_map(|p| shell_blocks(p)).collect();
    assert!(blocks.len() > 10, "found only {} sh blocks", blocks.len());
    let unmarked_skips: Vec<&str> = blocks
        .iter()
        .filter(|b| b.skip.as_deref().is_some_and(str::is_empty))
        .map(|b| b.place.as_str())
        .collect();
    assert!(
        unmarked_skips.is_empty(),
        "a skip marker must say why: {unmarked_skips:?}"
    );
    let runnable: Vec<&ShellBlock> = blocks.iter().filter(|b| b.skip.is_none()).collect();
    let needs_venv = runnable.iter().any(|b| b.script.contains(".venv/"));
    if needs_venv && !repo().join(".venv/bin/python").exists() {
        support::skip_or_fail_in_ci(
            "docs_examples",
            "some examples run the test venv's Python and .venv is missing",
            "python3 -m venv .venv && .venv/bin/pip install -r tests/requirements.txt",
        );
        return;
    }
    // One scratch checkout for all: examples build on each other as a reader's do (the
    // models the live page makes, the logs the bulk page records).
    let tmp = tempfile::tempdir().unwrap();
    let bin = scratch_checkout(tmp.path());
    let mut failures = Vec::new();
    for block in &runnable {
        if !block.needs.iter().all(|need| available(need, &block.place)) {
            continue;
        }
        match run_block(block, tmp.path(), &bin) {
            Ok(took) => eprintln!(
                "docs_examples: {} ran in {:.1} s",
                block.place,
                took.as_secs_f64()
            ),
            Err(why) => failures.push(why),
        }
    }
    for block in blocks.iter().filter(|b| b.skip.is_some()) {
        eprintln!(
            "docs_examples: {} not run: {}",
            block.place,
            block.skip.as_deref().unwrap_or_default()
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
