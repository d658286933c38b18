//! `dmdflow sim experiment`: its stages on their own (record, augment with warp and render),
//! its refusals, and a reduced run end to end (few demos, few training steps, few episodes)
//! that checks the pipeline, not the numbers. The end-to-end test needs `dmdflow train`; where
//! the build has none it fails, naming the missing command.

use crate::support;

use sha2::Digest;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn experiment(out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .current_dir(root())
        .args(["sim", "experiment", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Shard folder -> (real, synthesized) counts from its manifest.
fn counts(dir: &Path) -> (u64, u64) {
    let manifest = json(&dir.join("manifest.json"));
    let c = &manifest["extra"]["counts"];
    (
        c["real"].as_u64().unwrap_or(0),
        c["synthesized"].as_u64().unwrap_or(0),
    )
}

/// The real samples' JSON records of a shard folder's index, by key.
fn real_keys(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("index.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "real")
        .map(|v| v["key"].as_str().unwrap().to_owned())
        .collect()
}

#[test]
fn record_and_augment_stages_make_demos_and_shards_of_both_synthesizers() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let run = experiment(&out, &["--demos", "2", "--until", "augment", "--jobs", "2"]);
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("[augment] "),
        "commands are printed: {stderr}"
    );
    for i in 0..2 {
        let demo = out.join(format!("demos/demo-{i:03}.mcap"));
        let scene = dmdflow::sim::record::RecordedScene::read(&demo).unwrap();
        assert!(scene.is_some(), "{} carries its scene", demo.display());
        let warp = out.join(format!("augment-warp/demo-{i:03}"));
        let render = out.join(format!("augment-render/demo-{i:03}"));
        let (real_w, synth_w) = counts(&warp);
        let (real_r, synth_r) = counts(&render);
        println!(
            "demo {i}: warp {real_w} real + {synth_w} synthesized; render {real_r} + {synth_r}"
        );
        assert!(real_w > 10 && synth_w > 10);
        // The same views are made by both; only the synthesized pixels differ.
        assert_eq!((real_w, synth_w), (real_r, synth_r));
        assert_eq!(real_keys(&warp), real_keys(&render));
    }
    // Demos start where the task is observable, not anywhere over the table.
    let metadata = dmdflow::mcapio::read_metadata(out.join("demos/demo-000.mcap"), "dmdflow.scene")
        .unwrap()
        .unwrap();
    assert!(
        metadata["options"].contains("\"observable\""),
        "{}",
        metadata["options"]
    );
    // A second run finds everything done and changes nothing.
    let before = std::fs::read(out.join("augment-render/manifest.json")).unwrap();
    ok(&experiment(&out, &["--demos", "2", "--until", "augment"]));
    assert_eq!(
        before,
        std::fs::read(out.join("augment-render/manifest.json")).unwrap()
    );
}

#[test]
fn evaluation_seeds_overlapping_the_demos_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = experiment(
        &dir.path().join("exp"),
        &[
            "--demos",
            "8",
            "--demo-seed",
            "1",
            "--eval-seed",
            "5",
            "--until",
            "record",
        ],
    );
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("overlap"), "{stderr}");
    assert!(!dir.path().join("exp/demos").exists(), "nothing ran");
}

#[test]
fn eval_and_report_stages_run_on_policies_already_in_place() {
    // Each policy folder holds a policy with the stamp of the very train command the
    // experiment would run, so the train stage keeps it (no trainer is called) and the
    // evaluation and the report run for real. The untrained test ResNet-18 (the contract of
    // schemas/models.md) stands in for the trained policies; the numbers mean nothing.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    ok(&experiment(&out, &["--demos", "1", "--until", "augment"]));
    let out = out.canonicalize().unwrap();
    let model = support::models_dir().join("policy_resnet18.onnx");
    let exe = env!("CARGO_BIN_EXE_dmdflow");
    for (method, synthesizer, real_only) in [
        ("bc", "warp", " --real-only"),
        ("dmd-warp", "warp", ""),
        ("dmd-render", "render", ""),
    ] {
        let policy = out.join(format!("policies/01-demos-{method}"));
        std::fs::create_dir_all(&policy).unwrap();
        std::fs::copy(&model, policy.join("policy.onnx")).unwrap();
        let shards = out.join(format!("augment-{synthesizer}/demo-000"));
        // The stamp: the command, then the SHA-256 of every shard folder's manifest.
        let manifest = shards.join("manifest.json");
        let hash: String = sha2::Sha256::digest(std::fs::read(&manifest).unwrap())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        std::fs::write(
            policy.join("train-command.txt"),
            format!(
                "{exe} train {} --out {}{real_only} --steps 3000 --seed 0 --threads 2\n{hash} {}\n",
                shards.display(),
                policy.display(),
                manifest.display()
            ),
        )
        .unwrap();
    }
    let run = experiment(
        &out,
        &["--demos", "1", "--episodes", "2", "--max-steps", "8"],
    );
    ok(&run);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(
        stderr.matches("[train] done before, kept").count(),
        3,
        "{stderr}"
    );
    assert_eq!(stderr.matches("[eval] ").count(), 3, "{stderr}");
    let results = json(&out.join("results.json"));
    let rows = results["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    for row in rows {
        assert_eq!(row["episodes"], 2, "{row}");
        assert!(row["frames"].as_u64().unwrap() >= 2, "{row}");
    }
    assert!(
        results["eval_seeds"][0].as_u64().unwrap() >= results["demo_seeds"][1].as_u64().unwrap()
    );
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    for label in ["| 1 | BC |", "| 1 | DMD (warp) |", "| 1 | DMD (render) |"] {
        assert!(md.contains(label), "{md}");
    }
    image::open(out.join("results.png")).unwrap();
    // Run again: every stage is kept, the results are the same.
    let again = experiment(
        &out,
        &["--demos", "1", "--episodes", "2", "--max-steps", "8"],
    );
    ok(&again);
    assert_eq!(
        String::from_utf8_lossy(&again.stderr)
            .matches("done before, kept")
            .count(),
        6
    );
    assert_eq!(json(&out.join("results.json"))["rows"], results["rows"]);
}

/// The whole loop, reduced: 1 and 2 demos, 3 methods, a few training steps, 2 episodes.
/// Needs `dmdflow train` (issue #12's trainer): without it the train stage fails and so does
/// this test, loudly.
#[test]
fn a_reduced_experiment_runs_end_to_end_and_writes_the_results() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let run = experiment(
        &out,
        &[
            "--demos",
            "1,2",
            "--episodes",
            "2",
            "--max-steps",
            "10",
            "--train-steps",
            "4",
            "--batch",
            "4",
            "--input-size",
            "64",
            "--threads",
            "2",
        ],
    );
    ok(&run);
    let results = json(&out.join("results.json"));
    let rows = results["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6, "2 demo counts x 3 methods");
    for row in rows {
        assert_eq!(row["episodes"], 2, "{row}");
        let rate = row["success_rate"].as_f64().unwrap();
        let [lo, hi] = [
            row["success_rate_95"][0].as_f64().unwrap(),
            row["success_rate_95"][1].as_f64().unwrap(),
        ];
        assert!(lo <= rate && rate <= hi, "{row}");
        assert!(row["mean_final_distance_m"].as_f64().unwrap() > 0.0);
        let policy: PathBuf = out.join(row["policy"].as_str().unwrap());
        assert!(policy.exists(), "{}", policy.display());
        let eval = json(&policy.with_file_name("eval.json"));
        assert_eq!(eval["pacing"], "lockstep");
        assert!(eval["first_seed"].as_u64().unwrap() >= 1_000_000);
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| 2 | DMD (render) |"), "{md}");
    let png = image::open(out.join("results.png")).unwrap();
    assert!(png.width() > 300 && png.height() > 200);
    // BC trained on the real samples only.
    let train =
        std::fs::read_to_string(out.join("policies/01-demos-bc/train-command.txt")).unwrap();
    assert!(train.contains("--real-only"), "{train}");
}
