//! Peak memory of a bulk run as the number of inputs grows: the `dmdflow` process's peak
//! RSS (from `wait4`) over 10 and over 100 recorder logs, and their ratio. A flat ratio
//! (about 1) shows memory bounded by `--jobs`, not by the number of inputs.
//!
//! `cargo bench --bench bulk_memory`

use std::path::Path;
use std::process::Command;
use std::time::Instant;

fn dmdflow() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Runs the command to its end; its exit code and peak resident set (KiB) come back.
fn peak_rss_kib(mut command: Command) -> (i32, i64) {
    // Reaped by wait4 below, which also gives its resource usage (Child::wait would not).
    #[allow(clippy::zombie_processes)]
    let child = command.spawn().expect("start dmdflow");
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value for wait4 to fill in.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: pid is our own child, not yet waited for; both pointers are to live locals.
    let waited = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(waited, pid, "wait4 failed");
    (libc::WEXITSTATUS(status), usage.ru_maxrss)
}

fn bulk(inputs: &Path, out: &Path) -> Command {
    let mut c = dmdflow();
    c.args([
        "--quiet",
        "run",
        "graphs/augment.toml",
        "--jobs",
        "2",
        "--inputs",
    ])
    .arg(format!("{}/*.mcap", inputs.display()))
    .arg("--out")
    .arg(out);
    c
}

fn main() {
    let tmp = tempfile::tempdir().expect("temp dir");
    let originals = tmp.path().join("originals");
    std::fs::create_dir_all(&originals).expect("mkdir");
    // Ten distinct episodes at the recorder's default 320x240, each used ten times over
    // under other names for the 100-input run.
    for seed in 0..10u64 {
        let status = dmdflow()
            .args(["--quiet", "sim", "record", "--play-steps", "20", "--seed"])
            .arg(seed.to_string())
            .arg("--out")
            .arg(originals.join(format!("{seed}.mcap")))
            .status()
            .expect("record");
        assert!(status.success());
    }
    let mut results = Vec::new();
    for n in [10usize, 100] {
        let inputs = tmp.path().join(format!("in-{n}"));
        std::fs::create_dir_all(&inputs).expect("mkdir");
        for k in 0..n {
            std::fs::copy(
                originals.join(format!("{}.mcap", k % 10)),
                inputs.join(format!("demo{k:04}.mcap")),
            )
            .expect("copy");
        }
        let out = tmp.path().join(format!("out-{n}"));
        let started = Instant::now();
        let (code, kib) = peak_rss_kib(bulk(&inputs, &out));
        let secs = started.elapsed().as_secs_f64();
        assert_eq!(code, 0, "bulk run over {n} inputs exited {code}");
        println!(
            "bulk_memory: {n:>3} inputs, --jobs 2: peak RSS {:.1} MiB, {secs:.1} s",
            kib as f64 / 1024.0
        );
        results.push(kib as f64);
    }
    println!(
        "bulk_memory: peak RSS 100 inputs / 10 inputs = {:.2}",
        results[1] / results[0]
    );
}
