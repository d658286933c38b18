//! `dmdflow run GRAPH --inputs`: a real process killed at seeded random points and rerun
//! gives the bytes of an uninterrupted run; 1, 2 and 3 shards merged give the same; a half
//! done output folder moved elsewhere resumes and merges to the same bytes; a bad input
//! fails alone with its reason; a changed input is redone; a graph without its bulk
//! settings is rejected where the settings belong.

use crate::support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

fn dmdflow() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dmdflow"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn record(path: &Path, seed: u64) {
    support::record_small(path, seed, 12);
}

/// `n` small recorder logs in two folders.
fn logs(dir: &Path, n: u64) -> PathBuf {
    let logs = dir.join("logs");
    for seed in 0..n {
        let folder = if seed % 2 == 0 { "even" } else { "odd" };
        std::fs::create_dir_all(logs.join(folder)).unwrap();
        record(&logs.join(format!("{folder}/demo{seed}.mcap")), seed);
    }
    logs
}

fn bulk(logs: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = dmdflow();
    c.args([
        "--quiet",
        "run",
        "graphs/augment.toml",
        "--set",
        "shards.samples_per_shard=7",
    ])
    .arg("--inputs")
    .arg(format!("{}/**/*.mcap", logs.display()))
    .arg("--out")
    .arg(out)
    .args(extra);
    c
}

fn run(mut c: Command) -> Output {
    c.output().unwrap()
}

/// Every file below `dir` by relative path, without the run reports (they record what each
/// run did, which differs by design between a first run and a resumed one).
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                let rel = p.strip_prefix(base).unwrap().to_string_lossy().into_owned();
                if !rel.starts_with("bulk-report-") {
                    out.insert(rel, std::fs::read(&p).unwrap());
                }
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn assert_same(a: &BTreeMap<String, Vec<u8>>, b: &BTreeMap<String, Vec<u8>>, what: &str) {
    let names = |t: &BTreeMap<String, Vec<u8>>| t.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: the files differ");
    for (name, bytes) in a {
        assert!(bytes == &b[name], "{what}: {name} differs");
    }
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn killed_runs_resume_to_the_bytes_of_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = logs(tmp.path(), 5);
    let out = tmp.path().join("out");
    let first = run(bulk(&logs, &out, &["--jobs", "2"]));
    assert_eq!(first.status.code(), Some(0), "{}", stderr(&first));
    let want = tree(&out);
    assert!(want.contains_key("manifest.json") && want.contains_key("even/demo4/shard-000000.tar"));
    let uninterrupted_secs = {
        std::fs::remove_dir_all(&out).unwrap();
        let t = std::time::Instant::now();
        assert!(run(bulk(&logs, &out, &["--jobs", "2"])).status.success());
        t.elapsed().as_secs_f64()
    };
    assert_same(&want, &tree(&out), "a second uninterrupted run");
    std::fs::remove_dir_all(&out).unwrap();

    // Seeded kill points spread over the run's length (a split-mix sequence).
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut kills = 0;
    // Each killed run leaves less to do, so the next kill comes sooner (halving); a run that
    // finished before its kill leaves nothing to resume, so the sequence starts over. Up to 16
    // tries for 4 kills in a row, so a slow or fast machine does not decide the outcome.
    for _ in 0..16 {
        if kills == 4 {
            break;
        }
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let fraction = (state >> 33) as f64 / (1u64 << 31) as f64;
        let delay = Duration::from_secs_f64(
            uninterrupted_secs * (0.1 + 0.8 * fraction) * 0.5f64.powi(kills),
        );
        let mut child = bulk(&logs, &out, &["--jobs", "2"]).spawn().unwrap();
        std::thread::sleep(delay);
        if child.try_wait().unwrap().is_none() {
            // SIGKILL: nothing gets to clean up.
            child.kill().unwrap();
            kills += 1;
        } else {
            std::fs::remove_dir_all(&out).unwrap();
            kills = 0;
        }
        child.wait().unwrap();
    }
    assert!(
        kills >= 2,
        "only {kills} of the runs were still going when killed"
    );
    let last = run(bulk(&logs, &out, &["--jobs", "2"]));
    assert_eq!(last.status.code(), Some(0), "{}", stderr(&last));
    assert_same(&want, &tree(&out), "after kills and a rerun");
    // And a rerun with nothing left to do skips everything.
    let again = run(bulk(&logs, &out, &[]));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("bulk-report-shard-0-of-1.json")).unwrap())
            .unwrap();
    assert!(again.status.success());
    for input in report["inputs"].as_array().unwrap() {
        assert_eq!(input["status"], "skipped", "{input}");
    }
}

#[test]
fn one_two_and_three_shards_merge_to_the_samples_of_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = logs(tmp.path(), 5);
    let out = tmp.path().join("out");
    let whole = run(bulk(&logs, &out, &[]));
    assert_eq!(whole.status.code(), Some(0), "{}", stderr(&whole));
    let want = tree(&out);
    let manifest: serde_json::Value = serde_json::from_slice(&want["manifest.json"]).unwrap();
    let names: Vec<&str> = manifest["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["input"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "even/demo0.mcap",
            "even/demo2.mcap",
            "even/demo4.mcap",
            "odd/demo1.mcap",
            "odd/demo3.mcap"
        ]
    );
    assert!(manifest["samples"].as_u64().unwrap() > 0);
    for n in [1, 2, 3] {
        std::fs::remove_dir_all(&out).unwrap();
        // Shards in reverse order, as a scheduler may well run them.
        for i in (0..n).rev() {
            let shard = format!("{i}/{n}");
            let o = run(bulk(&logs, &out, &["--shard", &shard]));
            assert_eq!(o.status.code(), Some(0), "shard {shard}: {}", stderr(&o));
        }
        if n > 1 {
            assert!(
                !out.join("manifest.json").exists(),
                "shards leave the merge to merge"
            );
            let merge = run({
                let mut c = dmdflow();
                c.arg("merge").arg(&out);
                c
            });
            assert_eq!(merge.status.code(), Some(0), "{}", stderr(&merge));
        }
        assert_same(&want, &tree(&out), &format!("{n} shards"));
    }
}

#[test]
fn a_moved_output_folder_resumes_and_merges_to_the_bytes_of_a_direct_run() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = logs(tmp.path(), 4);
    let direct = tmp.path().join("direct");
    let o = run(bulk(&logs, &direct, &[]));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let want = tree(&direct);
    // Half the work in one place, then the folder moves (another mount, another machine).
    let first = tmp.path().join("first");
    let o = run(bulk(&logs, &first, &["--shard", "0/2"]));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let moved = tmp.path().join("elsewhere/moved");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    std::fs::rename(&first, &moved).unwrap();
    for shard in ["1/2", "0/2"] {
        let o = run(bulk(&logs, &moved, &["--shard", shard]));
        assert_eq!(o.status.code(), Some(0), "shard {shard}: {}", stderr(&o));
    }
    // The moved shard's inputs were done where it was: its markers still vouch for them.
    let report: serde_json::Value = serde_json::from_slice(
        &std::fs::read(moved.join("bulk-report-shard-0-of-2.json")).unwrap(),
    )
    .unwrap();
    for input in report["inputs"].as_array().unwrap() {
        assert_eq!(input["status"], "skipped", "{input}");
    }
    let merge = run({
        let mut c = dmdflow();
        c.arg("merge").arg(&moved);
        c
    });
    assert_eq!(merge.status.code(), Some(0), "{}", stderr(&merge));
    assert_same(&want, &tree(&moved), "a moved folder, resumed and merged");
    // Nothing written names a folder of this machine.
    for (name, bytes) in &want {
        let text = String::from_utf8_lossy(bytes);
        assert!(
            !text.contains(&*tmp.path().to_string_lossy()),
            "{name} names the folder it was written in"
        );
    }
}

#[test]
fn a_bad_input_fails_alone_with_its_reason_and_a_changed_input_is_redone() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = logs(tmp.path(), 2);
    std::fs::write(logs.join("odd/broken.mcap"), b"this is not an MCAP file").unwrap();
    let out = tmp.path().join("out");
    let o = run(bulk(&logs, &out, &[]));
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(
        err.contains("2 done, 0 skipped (done before), 1 failed"),
        "{err}"
    );
    assert!(
        err.contains("failed: odd/broken.mcap: param-invalid") && err.contains("not an MCAP file"),
        "{err}"
    );
    assert!(
        err.contains("missing from the merge: odd/broken.mcap"),
        "{err}"
    );
    assert!(!out.join("odd/broken").exists() && !out.join("odd/broken.done").exists());
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["missing"], serde_json::json!(["odd/broken.mcap"]));

    // A changed input (other bytes under the same name) is redone; the others are skipped.
    std::fs::remove_file(logs.join("odd/broken.mcap")).unwrap();
    record(&logs.join("odd/demo1.mcap"), 7);
    let o = run(bulk(&logs, &out, &[]));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("bulk-report-shard-0-of-1.json")).unwrap())
            .unwrap();
    let status: Vec<(&str, &str)> = report["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| (i["input"].as_str().unwrap(), i["status"].as_str().unwrap()))
        .collect();
    assert_eq!(
        status,
        [("even/demo0.mcap", "skipped"), ("odd/demo1.mcap", "done")]
    );
    // A changed graph parameter redoes everything.
    let o = run({
        let mut c = bulk(&logs, &out, &[]);
        c.args(["--set", "perturb.samples=1"]);
        c
    });
    assert!(o.status.success(), "{}", stderr(&o));
    let report = std::fs::read_to_string(out.join("bulk-report-shard-0-of-1.json")).unwrap();
    assert!(!report.contains("\"skipped\""), "{report}");
}

#[test]
fn a_graph_without_bulk_settings_is_rejected_where_they_belong() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = tmp.path().join("g.toml");
    std::fs::write(
        &graph,
        "[graph]\nname = \"g\"\n\n[nodes.src]\nop = \"test-pattern\"\n\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
    )
    .unwrap();
    let check = run({
        let mut c = dmdflow();
        c.args(["check", "--bulk"]).arg(&graph);
        c
    });
    let err = stderr(&check);
    assert_eq!(check.status.code(), Some(2), "{err}");
    assert!(
        err.contains("g.toml:1:2") && err.contains("bulk-setting"),
        "{err}"
    );
    assert!(
        err.contains("needs the graph to name its input parameter"),
        "{err}"
    );
    assert!(
        err.contains("needs the graph to name its output parameter"),
        "{err}"
    );
    // A plain check of the same graph is fine; a wrong reference is located at its value.
    let plain = run({
        let mut c = dmdflow();
        c.arg("check").arg(&graph);
        c
    });
    assert!(plain.status.success(), "{}", stderr(&plain));
    std::fs::write(
        &graph,
        "[graph]\ninput = \"src.pathz\"\noutput = \"nowhere.path\"\n\n[nodes.src]\nop = \"test-pattern\"\n\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
    )
    .unwrap();
    let o = run({
        let mut c = dmdflow();
        c.args(["run"])
            .arg(&graph)
            .args(["--inputs", "*.nothing", "--out", "x"]);
        c
    });
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("g.toml:2:9") && err.contains("has no parameter `pathz`"),
        "{err}"
    );
    assert!(
        err.contains("g.toml:3:10") && err.contains("no node `nowhere`"),
        "{err}"
    );
}
