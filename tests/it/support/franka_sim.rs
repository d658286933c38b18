//! The franky-sim FR3 (MuJoCo, speaking FCI) as a child process on its own loopback address,
//! for the Franka bridge tests and benchmark.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

/// A running simulator; killed when dropped.
pub struct SimRobot {
    child: Child,
    /// Where the bridge connects (FCI's port 1337 on this address).
    pub address: String,
}

impl SimRobot {
    /// Kills the simulator now, as a robot that vanishes from the network would.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for SimRobot {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Why no simulator runs.
#[derive(Debug)]
pub enum SimError {
    /// franky-sim (or MuJoCo, pinocchio) is not importable: skip locally, fail in CI.
    Missing(String),
    /// It is installed but did not come up.
    Failed(String),
}

static NEXT: AtomicU32 = AtomicU32::new(0);

/// Starts the simulator with `python` on an address of its own (tests run in parallel and
/// the server always listens on port 1337).
pub fn start(python: &Path) -> Result<SimRobot, SimError> {
    start_with(python, &[])
}

/// `start`, with the runner's own options (`--accept-guiding`: see
/// `tests/python/franky_sim_server.py`).
pub fn start_with(python: &Path, options: &[&str]) -> Result<SimRobot, SimError> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/franky_sim_server.py");
    let n = NEXT.fetch_add(1, Ordering::SeqCst);
    let address = format!(
        "127.{}.{}.{}",
        1 + std::process::id() % 200,
        1 + n / 200,
        1 + n % 200
    );
    let mut child = Command::new(python)
        .arg(&script)
        .arg(&address)
        .args(options)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| SimError::Failed(format!("cannot run {}: {e}", python.display())))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| SimError::Failed("no stdout".into()))?;
    let (tx, rx) = crossbeam_channel::bounded(16);
    std::thread::Builder::new()
        .name("helper".into())
        .spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        })
        .expect("spawn the helper thread");
    let sim = SimRobot { child, address };
    loop {
        match rx.recv_timeout(Duration::from_secs(90)) {
            Ok(line) if line.starts_with("READY") => return Ok(sim),
            Ok(line) if line.starts_with("MISSING") => {
                return Err(SimError::Missing(line["MISSING".len()..].trim().to_owned()));
            }
            Ok(_) => continue,
            Err(_) => {
                return Err(SimError::Failed(
                    "franky-sim did not print READY within 90 s (its stderr is above)".into(),
                ));
            }
        }
    }
}

/// The simulator, or None after printing a SKIPPED line when it is not installed; in CI
/// (`CI` set) a missing simulator fails the test instead.
pub fn start_or_skip(test: &str, python: &Path) -> Option<SimRobot> {
    start_or_skip_with(test, python, &[])
}

/// `start_or_skip`, with the runner's own options.
pub fn start_or_skip_with(test: &str, python: &Path, options: &[&str]) -> Option<SimRobot> {
    match start_with(python, options) {
        Ok(sim) => Some(sim),
        Err(SimError::Missing(reason)) => {
            if std::env::var_os("CI").is_some() {
                panic!(
                    "{test}: franky-sim is required in CI and is not importable ({reason}); \
                     tests/requirements.txt installs it"
                );
            }
            // Straight to the process's stderr: the test harness captures `eprintln!` of a
            // passing test, and a skip must never pass silently.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {test}: franky-sim is not importable with {} ({reason}); \
                 install it with .venv/bin/pip install -r tests/requirements.txt",
                python.display()
            );
            None
        }
        Err(SimError::Failed(e)) => panic!("{test}: {e}"),
    }
}
